"""The Label pipeline on a real collected Door dataset: action-free copies, IDM training on a
dataset, labeling on the shard executor, scoring against true actions and in simulation."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from demoforge.labelers.idm import IDMLoadError, TrainSettings, load_idm
from demoforge.pipelines.cli import app
from demoforge.pipelines.idm import IDMTrainConfig, train_on_dataset
from demoforge.pipelines.label import (
    GROUND_TRUTH,
    LabelConfig,
    LabelError,
    ScoreConfig,
    label,
    make_action_free,
    read_ground_truth,
    score_labels,
)
from demoforge.pipelines.label.downstream import label_usefulness
from demoforge.pipelines.machinery.dataset_io import load_lerobot, open_dataset
from demoforge.pipelines.machinery.shards import ShardError

runner = CliRunner()
# a floor well under what this tiny model reaches on its own training episodes, far above
# what an untrained or constant predictor gets (R² <= 0)
IN_DISTRIBUTION_R2_FLOOR = 0.3


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def idm_model(door_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("idm") / "model"
    settings = TrainSettings(
        steps=400, batch=32, lr=1e-3, warmup_steps=20, val_every=200, ensemble=2, device="cpu"
    )
    cfg = IDMTrainConfig(
        dataset=door_dataset,
        out=out,
        val_episodes=[2],
        image_size=24,
        channels=16,
        settings=settings,
    )
    return out, train_on_dataset(cfg)


@pytest.fixture(scope="module")
def action_free(door_dataset, tmp_path_factory):
    return make_action_free(door_dataset, tmp_path_factory.mktemp("af") / "door_af")


@pytest.fixture(scope="module")
def labeled(action_free, idm_model, tmp_path_factory):
    out = tmp_path_factory.mktemp("labeled") / "door_labeled"
    label(LabelConfig(source=action_free, out=out, idm=idm_model[0], shard_size=2))
    return out


def test_training_beats_constant_mean_and_writes_a_model_folder(idm_model):
    folder, metrics = idm_model
    assert {p.name for p in folder.iterdir()} >= {
        "model.safetensors",
        "config.json",
        "metrics.json",
        "train_log.jsonl",
    }
    assert metrics["val_episodes"] == [2] and metrics["train_episodes"] == [0, 1]
    assert metrics["ensemble"]["mse_mean"] < metrics["constant_mean"]["mse_mean"]
    assert len(metrics["members"]) == 2
    log = [json.loads(line) for line in (folder / "train_log.jsonl").read_text().splitlines()]
    assert [(r["seed"], r["step"]) for r in log] == [(0, 200), (0, 400), (1, 200), (1, 400)]
    cfg = load_idm(folder).cfg
    assert cfg.camera == "agentview" and cfg.ensemble == 2


def test_an_action_free_dataset_cannot_be_scored_or_replayed_offline(
    door_dataset, action_free, tmp_path
):
    from demoforge.pipelines.evaluate import OfflineEvalConfig, eval_offline

    for policy, dataset in (("zero", action_free), (f"replay:{action_free}", door_dataset)):
        with pytest.raises(ValueError, match=f"{action_free}: no action column"):
            eval_offline(OfflineEvalConfig(policy=policy, dataset=dataset, out=tmp_path / "o"))
    assert not (tmp_path / "o").exists()


def test_action_free_copy_has_no_action_and_keeps_the_truth(door_dataset, action_free):
    info = json.loads((action_free / "meta" / "info.json").read_text())
    assert "action" not in info["features"]
    for path in (action_free / "data").rglob("*.parquet"):
        assert "action" not in pq.read_schema(path).names
    dataset = load_lerobot(action_free)
    assert "action" not in dataset[0] and "observation.images.agentview" in dataset[0]
    source = open_dataset(door_dataset)
    truth, names = read_ground_truth(action_free / GROUND_TRUTH)
    assert names == source.features["action"]["names"]
    for ep in source.episodes:
        np.testing.assert_array_equal(truth[ep.index], source.column(ep.index, "action"))
    for video in (door_dataset / "videos").rglob("*.mp4"):  # copied, not re-encoded
        assert (action_free / video.relative_to(door_dataset)).read_bytes() == video.read_bytes()
    assert (action_free / "extras" / "episode_000000" / "states.npz").exists()


def test_labeled_dataset_loads_with_training_action_names(door_dataset, labeled, idm_model):
    dataset = load_lerobot(labeled)
    names = open_dataset(door_dataset).features["action"]["names"]
    assert dataset.meta.features["action"]["names"] == names
    assert dataset.meta.features["action.std"]["shape"] == (len(names),)
    assert tuple(dataset[0]["action"].shape) == (len(names),)
    assert dataset.meta.stats["action"]["mean"].shape == (len(names),)
    view = open_dataset(labeled)
    std = view.column(1, "action.std")
    assert (std >= 0).all() and std.max() > 0  # two members disagree somewhere
    card = (labeled / "README.md").read_text()
    assert "idm validation r2" in card and str(idm_model[0]) in card


def test_labels_of_known_episodes_reach_the_r2_floor(labeled, action_free, tmp_path):
    summary = score_labels(ScoreConfig(labeled, action_free, tmp_path / "score"))
    rows = pq.read_table(tmp_path / "score" / "score.parquet").to_pylist()
    assert [r["episode"] for r in rows] == [0, 1, 2]
    train_rows = [r for r in rows if r["episode"] in (0, 1)]
    assert min(r["r2_mean"] for r in train_rows) >= IN_DISTRIBUTION_R2_FLOOR
    assert summary["gripper_accuracy"] > 0.8
    assert set(summary["r2"]) == set(read_ground_truth(action_free)[1])
    assert (tmp_path / "score" / "episodes.parquet").exists()


def test_sim_reexecution_true_actions_reproduce_the_episode(labeled, action_free, tmp_path):
    summary = score_labels(ScoreConfig(labeled, action_free, tmp_path / "score", sim=True))
    sim = summary["sim"]
    original = [
        json.loads((action_free / "extras" / f"episode_{e:06d}" / "ep_meta.json").read_text())
        for e in range(3)
    ]
    assert sim["true"]["successes"] == sum(m["success"] for m in original) == 3
    assert sim["true"]["eef_error_mean_m"] < 1e-3  # the upper bound really reproduces
    assert sim["zero"]["successes"] == 0  # and the lower bound really fails
    rows = pq.read_table(tmp_path / "score" / "score.parquet").to_pylist()
    assert all(r["sim_eef_error_final_m/zero"] > 0.05 for r in rows)


def test_label_refuses_a_model_for_another_camera(action_free, idm_model, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(idm_model[0], model)
    raw = json.loads((model / "config.json").read_text())
    raw["camera"] = "robot0_eye_in_hand"
    (model / "config.json").write_text(json.dumps(raw))
    out = tmp_path / "out"
    with pytest.raises(LabelError, match="no camera 'robot0_eye_in_hand'"):
        label(LabelConfig(source=action_free, out=out, idm=model))
    assert not out.exists()


def test_label_refuses_a_corrupt_model(action_free, idm_model, tmp_path):
    model = tmp_path / "model"
    shutil.copytree(idm_model[0], model)
    (model / "model.safetensors").write_bytes(b"\x00" * 64)
    out = tmp_path / "out"
    with pytest.raises(IDMLoadError, match="cannot read safetensors"):
        label(LabelConfig(source=action_free, out=out, idm=model))
    assert not out.exists()


def _write_mp4(path, frames: np.ndarray, fps: int = 20) -> None:
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=fps)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def test_mp4_folder_is_labeled_and_a_short_video_is_an_error(door_dataset, idm_model, tmp_path):
    from demoforge.pipelines.idm import episode_frames

    frames = episode_frames(open_dataset(door_dataset), 2, "agentview", 48)
    videos = tmp_path / "videos"
    videos.mkdir()
    _write_mp4(videos / "clip_a.mp4", frames[:30])
    out = tmp_path / "labeled"
    label(LabelConfig(source=videos, out=out, idm=idm_model[0]))
    dataset = load_lerobot(out)
    assert dataset.meta.total_episodes == 1 and dataset.meta.total_frames == 30
    assert dataset.meta.features["action"]["names"] == load_idm(idm_model[0]).cfg.action_names
    _write_mp4(videos / "clip_b.mp4", frames[:1])
    with pytest.raises(ShardError, match="clip_b.mp4.*1 frames; frame gap 1 needs at least 2"):
        label(LabelConfig(source=videos, out=tmp_path / "labeled2", idm=idm_model[0]))
    assert not (tmp_path / "labeled2").exists()


def test_cli_label_and_score(action_free, idm_model, tmp_path):
    out = tmp_path / "cli_labeled"
    result = runner.invoke(
        app, ["label", str(action_free), str(out), "--idm", str(idm_model[0]), "--device", "cpu"]
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["label", "score", str(out), "--ground-truth", str(action_free)])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "cli_labeled_score" / "summary.json").read_text())
    assert summary["episodes"] == 3 and summary["policy"] == "idm labels"
    again = runner.invoke(
        app, ["label", str(action_free), str(out), "--idm", str(idm_model[0]), "--resume"]
    )
    assert again.exit_code == 0, again.output


def test_view_overlays_true_and_predicted_actions(labeled, action_free, tmp_path):
    from demoforge.pipelines.view import Sink, view_labeled
    from tests.test_view import _column, read_blueprint, read_rrd

    rrd = tmp_path / "labels.rrd"
    view_labeled(labeled, 1, action_free, Sink(rrd=rrd))
    chunks = read_rrd(rrd)
    truth, names = read_ground_truth(action_free)
    predicted = open_dataset(labeled).column(1, "action")
    for i, name in enumerate(names):
        true_series = _column(chunks[f"/actions/{name}/true"], "Scalars:scalars")
        pred_series = _column(chunks[f"/actions/{name}/predicted"], "Scalars:scalars")
        np.testing.assert_allclose(true_series.ravel(), truth[1][:, i], atol=1e-6)
        np.testing.assert_allclose(pred_series.ravel(), predicted[:, i], atol=1e-6)
    assert "/observation.images.agentview" in chunks
    # laid out: the camera beside one plot per action dimension, true over predicted
    views = read_blueprint(rrd)["views"]
    assert views[0][2:] == ("observation.images.agentview", ("observation.images.agentview",))
    assert views[1:] == sorted(
        ("TimeSeries", n, f"actions/{n}", (f"actions/{n}/true", f"actions/{n}/predicted"))
        for n in names
    )


SMALL_TRAIN = ["--steps", "20", "--val-every", "10", "--image-size", "16", "--channels", "8"]


def _cli_train(dataset, out, *extra: str):
    args = ["idm", "train", str(dataset), str(out), "--val-episodes", "2", *extra]
    return runner.invoke(app, args)


def test_cli_idm_train_and_its_bad_input(door_dataset, tmp_path):
    out = tmp_path / "m"
    bad = _cli_train(door_dataset, out, "--camera", "nope", "--steps", "5")
    assert bad.exit_code == 2 and "no camera 'nope'" in bad.output and not out.exists()
    result = _cli_train(door_dataset, out, *SMALL_TRAIN, "--device", "cpu", "--threads", "1")
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["settings"]["steps"] == 20 and metrics["val_episodes"] == [2]
    assert "validation R²" in result.output
    # not a terminal: progress lines at each tenth, for a log (rich draws nothing live there)
    assert "idm train: 2/20, " in result.output and "idm train: 20/20, " in result.output


def test_a_with_state_model_labels_from_the_source_state(action_free, door_dataset, tmp_path):
    model = tmp_path / "ms"
    result = _cli_train(door_dataset, model, *SMALL_TRAIN, "--with-state", "--device", "cpu")
    assert result.exit_code == 0, result.output
    state_names = open_dataset(door_dataset).features["observation.state"]["names"]
    assert load_idm(model).cfg.state_names == state_names
    out = tmp_path / "labeled_state"
    label(LabelConfig(source=action_free, out=out, idm=model))
    assert load_lerobot(out).meta.total_frames == open_dataset(action_free).info["total_frames"]


def test_label_refuses_a_dataset_with_actions(door_dataset, idm_model, tmp_path):
    with pytest.raises(LabelError, match="has an action column already"):
        label(LabelConfig(source=door_dataset, out=tmp_path / "out", idm=idm_model[0]))
    assert not (tmp_path / "out").exists()


def test_score_refuses_ground_truth_of_another_action_dimension(labeled, action_free, tmp_path):
    import pyarrow as pa

    table = pq.read_table(action_free / GROUND_TRUTH)
    short = pa.array([row[:3] for row in table["action"].to_pylist()])
    table = table.set_column(table.column_names.index("action"), "action", short)
    path = tmp_path / "actions.parquet"
    pq.write_table(table.replace_schema_metadata({"action_names": '["a", "b", "c"]'}), path)
    with pytest.raises(LabelError, match=r"action names .* differ from the ground truth's"):
        score_labels(ScoreConfig(labeled, path, tmp_path / "score"))
    assert not (tmp_path / "score").exists()


def test_two_workers_label_exactly_as_one(labeled, action_free, idm_model, tmp_path):
    from demoforge.pipelines.machinery.shards import ExecutorConfig

    out = tmp_path / "w2"
    executor = ExecutorConfig(workers=2)
    label(LabelConfig(action_free, out, idm_model[0], shard_size=2, executor=executor, threads=1))
    one, two = open_dataset(labeled), open_dataset(out)
    for ep in one.episodes:  # same shards, same model; threads may reorder float sums
        for key in ("action", "action.std"):
            np.testing.assert_allclose(
                one.column(ep.index, key), two.column(ep.index, key), rtol=1e-5, atol=1e-6
            )


def test_annotated_episodes_keep_their_true_actions(action_free, idm_model, tmp_path):
    """label --annotated: the listed episodes carry the recorded actions, the rest labels."""
    out = tmp_path / "mixed"
    label(LabelConfig(action_free, out, idm_model[0], shard_size=2, annotated=[0, 2]))
    truth, _ = read_ground_truth(action_free)
    view = open_dataset(out)
    for episode in (0, 2):
        np.testing.assert_allclose(view.column(episode, "action"), truth[episode], atol=1e-6)
    assert np.abs(view.column(1, "action") - truth[1]).max() > 1e-3  # a label, not the truth
    assert "Episodes 0,2 are annotated" in (out / "README.md").read_text()
    with pytest.raises(LabelError, match="annotated episodes 7 do not exist"):
        label(LabelConfig(action_free, tmp_path / "bad", idm_model[0], annotated=[7]))


def test_idm_learns_only_from_the_chosen_episodes(door_dataset, tmp_path):
    settings = TrainSettings(steps=2, batch=4, val_every=1, device="cpu")
    cfg = IDMTrainConfig(
        door_dataset, tmp_path / "m", image_size=16, channels=4, settings=settings, episodes=[1, 2]
    )
    metrics = train_on_dataset(cfg)
    assert metrics["train_episodes"] == [1] and metrics["val_episodes"] == [2]
    bad = IDMTrainConfig(door_dataset, tmp_path / "n", settings=settings, episodes=[0, 9])
    with pytest.raises(ValueError, match="episodes 9 do not exist"):
        train_on_dataset(bad)


def test_score_leaves_episodes_out_and_reports_where_labels_go_wrong(
    labeled, action_free, tmp_path
):
    summary = score_labels(ScoreConfig(labeled, action_free, tmp_path / "s", episodes=[1, 2]))
    assert summary["episodes"] == 2
    rows = pq.read_table(tmp_path / "s" / "score.parquet").to_pylist()
    assert [r["episode"] for r in rows] == [1, 2]
    for row in rows:  # every expert episode closes the gripper: both phases exist
        assert row["approach/frames"] + row["grasp/frames"] == row["frames"]
        assert row["gripper_switch/true"] == row["approach/frames"]
    assert summary["diagnostics"]["approach/arm_mse"] is not None


def test_label_usefulness_is_undefined_when_more_true_data_does_not_help():
    assert label_usefulness(0.2, 0.5, 0.6) == pytest.approx(0.75)
    assert label_usefulness(0.4, 0.2, 0.6) == pytest.approx(-1.0)
    assert label_usefulness(0.5, 0.7, 0.5) is None


def test_follow_executes_the_video_closed_loop_from_the_matching_view(
    labeled, action_free, idm_model, tmp_path
):
    """--follow: the IDM's live frame at the saved initial state is the video's first frame
    (same camera, size and orientation), and the followed run is scored beside the bounds."""
    from demoforge.evaluators.rollout import run_episode
    from demoforge.evaluators.sim_env import make_door_env
    from demoforge.pipelines.label import _follow_env_config, _sim_env_config
    from demoforge.pipelines.label.follow import FollowPolicy, follow_jobs

    view = open_dataset(labeled)
    env_cfg = _follow_env_config(view, _sim_env_config(view), idm_model[0])
    ((_, idm, camera, video, xml, state),) = follow_jobs(view, [0], idm_model[0], env_cfg)
    seen = []

    class Recording(FollowPolicy):
        def act(self, observation):
            seen.append(observation[f"observation.images.{camera}"])
            return super().act(observation)

    env = make_door_env(env_cfg)
    policy = Recording(load_idm(idm_model[0]), camera, video, xml, state)
    run_episode(env, env_cfg, policy, 0, 1, settle_steps=2, keep_images=False)
    env.close()
    assert seen[0].shape == video[0].shape
    assert np.abs(seen[0].astype(float) - video[0]).mean() < 20  # codec noise only

    summary = score_labels(
        ScoreConfig(labeled, action_free, tmp_path / "s", sim=True, episodes=[0], follow_idm=idm)
    )
    assert set(summary["sim"]) >= {"labeled", "true", "zero", "follow", "follow_over_true"}
    row = pq.read_table(tmp_path / "s" / "score.parquet").to_pylist()[0]
    assert np.isfinite(row["sim_eef_error_mean_m/follow"])
    result = runner.invoke(
        app, ["label", "score", str(labeled), "--ground-truth", str(action_free), "--follow"]
    )
    assert result.exit_code == 2 and "add --sim" in result.output
