"""The UniPi inverse-dynamics model: architecture, save/load without pickle, window
combination, training on arrays (real torch on the CPU)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
from torch import nn

from demoforge.errors import InputError, OptionError
from demoforge.labelers.idm import (
    Episode,
    IDMConfig,
    IDMLoadError,
    InverseDynamicsModel,
    TrainSettings,
    VideoTooShortError,
    action_metrics,
    build_model,
    combine_windows,
    label_video,
    load_idm,
    save_idm,
    train_idm,
)
from demoforge.labelers.idm.model import Normalisation

NAMES = ["dx", "dy", "gripper"]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cfg(**kw) -> IDMConfig:
    norm = Normalisation([0.0] * 3, [1.0] * 3)
    return IDMConfig(
        action_names=NAMES, camera="agentview", image_size=16, normalisation=norm, **kw
    )


def test_architecture_matches_unipi():
    cfg = _cfg(channels=32)
    model = InverseDynamicsModel(cfg)
    assert isinstance(model.stem, nn.Conv2d)
    assert (model.stem.in_channels, model.stem.out_channels) == (6, 32)
    assert model.stem.kernel_size == (3, 3) and model.stem.padding == (1, 1)
    assert len(model.blocks) == 3
    for block in model.blocks:
        convs = [m for m in block.modules() if isinstance(m, nn.Conv2d)]
        assert [(c.in_channels, c.out_channels, c.kernel_size) for c in convs] == [
            (32, 32, (3, 3)),
            (32, 32, (3, 3)),
        ]
    linears = [m for m in model.head if isinstance(m, nn.Linear)]
    assert [(lin.in_features, lin.out_features) for lin in linears] == [(32, 128), (128, 3)]
    # mean-pooling over pixels: a constant image gives the same output at any resolution
    frames = torch.full((2, 6, 8, 8), 0.3)
    out_small = model(frames)
    out_big = model(torch.full((2, 6, 24, 24), 0.3))
    assert out_small.shape == (2, 3)
    # borders (zero padding) differ, so compare only that both are finite and shaped alike
    assert torch.isfinite(out_big).all() and out_big.shape == out_small.shape


@pytest.mark.parametrize("action_dim,gap", [(2, 1), (7, 1), (7, 3)])
def test_output_shape_follows_action_dim(action_dim, gap):
    cfg = IDMConfig(action_names=[f"a{i}" for i in range(action_dim)], camera="c", frame_gap=gap)
    out = build_model(cfg, seed=0)(torch.rand(4, 6, 16, 16))
    assert out.shape == (4, gap * action_dim)


def test_state_input_widens_the_mlp():
    cfg = _cfg(state_names=["s0", "s1"])
    cfg.normalisation = Normalisation([0.0] * 3, [1.0] * 3, [0.0, 0.0], [1.0, 1.0])
    model = build_model(cfg, seed=0)
    assert model.head[0].in_features == 32 + 4
    assert model(torch.rand(5, 6, 16, 16), torch.rand(5, 4)).shape == (5, 3)


def test_save_load_is_bit_identical_and_pickle_free(tmp_path):
    cfg = dataclass_copy(_cfg(), ensemble=2)
    states = [build_model(cfg, seed=s).state_dict() for s in (1, 2)]
    save_idm(tmp_path / "m", cfg, states, {"ensemble": {"r2_mean": 0.5}}, [{"step": 1}])
    raw = (tmp_path / "m" / "model.safetensors").read_bytes()
    assert not raw.startswith(b"\x80")  # not a pickle stream
    loaded = load_idm(tmp_path / "m")
    assert loaded.cfg == cfg
    assert len(loaded.models) == 2
    for model, state in zip(loaded.models, states, strict=True):
        for name, tensor in model.state_dict().items():
            assert torch.equal(tensor, state[name]), name
    frames = torch.rand(3, 6, 16, 16)
    ref = build_model(cfg, seed=1).eval()
    assert torch.equal(loaded.models[0](frames), ref(frames))
    assert loaded.metrics["ensemble"]["r2_mean"] == 0.5


def dataclass_copy(cfg, **kw):
    import dataclasses

    return dataclasses.replace(cfg, **kw)


def test_corrupt_safetensors_is_a_clear_error(tmp_path):
    cfg = _cfg()
    save_idm(tmp_path / "m", cfg, [build_model(cfg, seed=0).state_dict()], {}, [])
    path = tmp_path / "m" / "model.safetensors"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(IDMLoadError, match="model.safetensors: cannot read safetensors"):
        load_idm(tmp_path / "m")


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        ({"normalisation.action_mean": [float("nan"), 0.0, 0.0]}, "means finite"),
        ({"normalisation.action_std": [1.0, float("inf"), 1.0]}, "stds finite"),
        ({"normalisation.action_std": [0.0, 0.0, 0.0]}, "> 0"),
        ({"normalisation.action_mean": [0.0]}, "action_mean/std: 3 values"),
        ({"discrete_actions": {"gripper": []}}, "discrete_actions 'gripper'"),
        ({"discrete_actions": {"elbow": [1.0]}}, "discrete_actions 'elbow'"),
        ({"channels": 10_000_000}, "stem.weight"),  # checked on shapes: nothing allocated
    ],
)
def test_a_tampered_config_is_refused_before_labeling(tmp_path, edit, needle):
    cfg = _cfg()
    save_idm(tmp_path / "m", cfg, [build_model(cfg, seed=0).state_dict()], {}, [])
    raw = json.loads((tmp_path / "m" / "config.json").read_text())
    for key, value in edit.items():
        *parents, name = key.split(".")
        target = raw
        for parent in parents:
            target = target[parent]
        target[name] = value
    (tmp_path / "m" / "config.json").write_text(json.dumps(raw))
    with pytest.raises(IDMLoadError, match=re.escape(needle)):
        load_idm(tmp_path / "m")


def test_config_for_another_action_dimension_is_a_clear_error(tmp_path):
    cfg = _cfg()
    save_idm(tmp_path / "m", cfg, [build_model(cfg, seed=0).state_dict()], {}, [])
    raw = json.loads((tmp_path / "m" / "config.json").read_text())
    raw["action_names"] = ["a", "b", "c", "d", "e", "f", "g"]
    raw["normalisation"]["action_mean"] = [0.0] * 7
    raw["normalisation"]["action_std"] = [1.0] * 7
    (tmp_path / "m" / "config.json").write_text(json.dumps(raw))
    with pytest.raises(IDMLoadError, match=r"head\.2\.weight.*7 actions"):
        load_idm(tmp_path / "m")


def test_combine_windows_averages_every_covering_prediction():
    # 5 frames, gap 2: windows t = 0, 1, 2 cover transitions (t, t+1)
    preds = np.array([[[1.0], [2.0]], [[3.0], [4.0]], [[5.0], [6.0]]])
    combined = combine_windows(preds, num_frames=5)
    np.testing.assert_allclose(combined[:, 0], [1.0, (2 + 3) / 2, (4 + 5) / 2, 6.0])
    np.testing.assert_array_equal(combine_windows(preds[:, :1], num_frames=4), preds[:, 0])


def test_video_shorter_than_frame_gap_is_an_error():
    cfg = _cfg(frame_gap=3)
    model = build_model(cfg, seed=0)
    frames = np.zeros((3, 16, 16, 3), dtype=np.uint8)
    with pytest.raises(VideoTooShortError, match="3 frames; frame gap 3 needs at least 4"):
        label_video([model], cfg, frames)


def test_action_metrics_r2_mse_and_gripper():
    true = np.array([[0.0, 1.0, -1.0], [1.0, 2.0, 1.0], [2.0, 3.0, 1.0]])
    pred = true.copy()
    pred[:, 1] = 2.0  # the mean: R² 0
    pred[0, 2] = 0.5  # gripper sign wrong on one row
    m = action_metrics(pred, true, NAMES)
    assert m["r2"]["dx"] == pytest.approx(1.0)
    assert m["r2"]["dy"] == pytest.approx(0.0)
    assert m["mse"]["dy"] == pytest.approx(2 / 3)
    assert m["gripper_accuracy"] == pytest.approx(2 / 3)


def _moving_square_episode(index: int, rng: np.random.Generator, steps: int = 40) -> Episode:
    """A bright square moving by the (dx, dy) action each frame; gripper = sign of dx."""
    size = 16
    pos = np.array([8.0, 8.0])
    frames, actions = [], []
    for _ in range(steps):
        frame = np.zeros((size, size, 3), dtype=np.uint8)
        x, y = np.clip(pos.round().astype(int), 2, size - 3)
        frame[y - 2 : y + 2, x - 2 : x + 2] = 255
        frames.append(frame)
        action = rng.integers(-1, 2, size=2).astype(np.float32)
        new = np.clip(pos + action, 2, size - 3)
        action = (new - pos).astype(np.float32)
        pos = new
        actions.append([action[0], action[1], 1.0 if action[0] > 0 else -1.0])
    return Episode(index, np.stack(frames), np.asarray(actions, dtype=np.float32))


def test_training_beats_the_constant_mean_predictor():
    rng = np.random.default_rng(0)
    train = [_moving_square_episode(i, rng) for i in range(6)]
    val = [_moving_square_episode(10 + i, rng) for i in range(2)]
    cfg = IDMConfig(action_names=NAMES, camera="synthetic", image_size=16, channels=16)
    settings = TrainSettings(steps=200, batch=32, lr=3e-3, warmup_steps=20, val_every=100)
    cfg, result = train_idm(cfg, train, val, settings)
    ens, const = result.metrics["ensemble"], result.metrics["constant_mean"]
    assert ens["mse_mean"] < 0.2 * const["mse_mean"]  # seen: 0.01 vs 0.67
    assert ens["r2"]["dx"] > 0.8 and ens["r2"]["dy"] > 0.8  # seen: 0.99, 0.97
    assert [row["step"] for row in result.log] == [100, 200]


def test_label_video_with_a_frame_gap_covers_every_frame():
    cfg = _cfg(frame_gap=3)
    cfg.ensemble = 2
    models = [build_model(cfg, seed=s).eval() for s in (0, 1)]
    frames = np.random.default_rng(0).integers(0, 256, size=(10, 20, 20, 3), dtype=np.uint8)
    mean, std = label_video(models, cfg, frames)
    assert mean.shape == std.shape == (10, 3) and mean.dtype == np.float32
    np.testing.assert_array_equal(mean[-1], mean[-2])  # the last frame repeats
    assert (std > 0).all()  # two differently initialised members disagree
    # the mean over members of each member's window average
    singles = [label_video([m], cfg, frames)[0] for m in models]
    np.testing.assert_allclose(mean, np.mean(singles, axis=0), rtol=1e-5, atol=1e-6)


def test_label_diagnostics_split_phases_at_the_true_grasp():
    from demoforge.labelers.idm.metrics import label_diagnostics

    names = ["dx", "dy", "gripper"]
    true = np.zeros((10, 3))
    true[6:, 2] = 1.0  # closes at frame 6
    predicted = true.copy()
    predicted[:6, 0] = 0.5  # approach: dx biased by +0.5
    predicted[:, 2] = -1.0
    predicted[8:, 2] = 1.0  # the labels close 2 frames late
    d = label_diagnostics(predicted, true, names)
    assert d["gripper_switch"] == {"true": 6, "labeled": 8, "offset_frames": 2}
    assert d["phases"]["approach"]["frames"] == 6 and d["phases"]["grasp"]["frames"] == 4
    assert d["phases"]["approach"]["bias"]["dx"] == pytest.approx(0.5)
    assert d["phases"]["approach"]["arm_mse"] == pytest.approx(0.125)  # 0.25 over dx, dy
    assert d["phases"]["grasp"]["arm_mse"] == 0.0
    never = label_diagnostics(np.full((4, 3), -1.0), np.full((4, 3), -1.0), names)
    assert never["gripper_switch"]["offset_frames"] is None and "grasp" not in never["phases"]


def test_binary_action_labels_are_snapped_to_their_training_values():
    from demoforge.labelers.idm.model import discrete_action_values, snap_discrete

    train = np.array([[0.1, -1.0], [0.3, 1.0], [0.2, 1.0]])
    discrete = discrete_action_values(train, ["dx", "gripper"])
    assert discrete == {"gripper": [-1.0, 1.0]}  # dx takes three values: continuous
    cfg = IDMConfig(action_names=["dx", "gripper"], camera="agentview", discrete_actions=discrete)
    predicted = np.array([[0.25, 0.3], [0.05, -0.2], [0.0, 1.4]], dtype=np.float32)
    snapped = snap_discrete(predicted, cfg)
    np.testing.assert_array_equal(snapped[:, 1], [1.0, -1.0, 1.0])
    np.testing.assert_array_equal(snapped[:, 0], predicted[:, 0])
    assert IDMConfig.from_dict(cfg.to_dict()).discrete_actions == discrete


def test_random_shift_moves_both_frames_of_a_pair_alike():
    from demoforge.labelers.idm.train import random_shift

    gen = torch.Generator().manual_seed(0)
    frame = torch.rand(4, 3, 16, 16)
    pairs = torch.cat([frame, frame], dim=1)  # identical frames: no motion
    shifted = random_shift(pairs, 3, gen)
    assert shifted.shape == pairs.shape
    assert torch.equal(shifted[:, :3], shifted[:, 3:])  # the same offset for both frames
    assert not torch.equal(shifted, pairs)  # some pair was moved
    assert random_shift(pairs, 0, gen) is pairs


def test_color_jitter_changes_both_frames_of_a_pair_alike():
    from demoforge.labelers.idm.train import color_jitter

    gen = torch.Generator().manual_seed(0)
    frame = torch.rand(8, 3, 16, 16) * 0.5 + 0.25  # away from the clamp
    pairs = torch.cat([frame, frame], dim=1)
    jittered = color_jitter(pairs, 0.2, gen)
    assert jittered.shape == pairs.shape
    assert torch.equal(jittered[:, :3], jittered[:, 3:])  # the same gains for both frames
    assert 0 <= jittered.min() and jittered.max() <= 1
    change = (jittered - pairs).abs().amax(dim=(1, 2, 3))
    assert (change > 1e-3).all() and (change < 0.5).all()  # every pair changed, within 1 ± 0.2
    assert color_jitter(pairs, 0.0, gen) is pairs


def test_difference_input_sees_the_motion_and_not_the_view():
    cfg = IDMConfig(action_names=["x", "y"], camera="c", image_size=16, channels=4,
                    frames_input="difference")  # fmt: skip
    model = build_model(cfg, seed=0).eval()
    view_a, view_b, motion = torch.rand(3, 1, 3, 16, 16).unbind(0)
    motion = motion * 0.1
    with torch.no_grad():
        still_a = model(torch.cat([view_a, view_a], dim=1))
        still_b = model(torch.cat([view_b, view_b], dim=1))
        moved_a = model(torch.cat([view_a, view_a + motion], dim=1))
        moved_b = model(torch.cat([view_b, view_b + motion], dim=1))
    torch.testing.assert_close(still_a, still_b)  # no motion: the view does not matter
    torch.testing.assert_close(moved_a, moved_b)  # the same motion, another view
    assert not torch.allclose(moved_a, still_a)
    assert IDMConfig.from_dict(cfg.to_dict()).frames_input == "difference"
    with pytest.raises(InputError, match="frames_input"):
        IDMConfig.from_dict({**cfg.to_dict(), "frames_input": "flow"})


def test_jitter_outside_zero_to_one_is_refused():
    from demoforge.labelers.idm import TrainSettings

    with pytest.raises(OptionError, match="--jitter"):
        TrainSettings(jitter=1.5)


def _with_poses(ep: Episode) -> Episode:
    """The square's centre as the end-effector position (px / 100 as metres, z 0) and a
    rotation about z that grows with the frame index."""
    from scipy.spatial.transform import Rotation

    centres = np.stack([np.argwhere(f[..., 0] == 255).mean(axis=0)[::-1] for f in ep.frames])
    quats = Rotation.from_euler("z", 0.01 * np.arange(len(centres))[:, None]).as_quat()
    poses = np.concatenate([centres / 100.0, np.zeros((len(centres), 1)), quats], axis=1)
    return Episode(ep.index, ep.frames, ep.actions, poses=poses.astype(np.float32))


def test_motion_targets_learn_how_far_the_square_moved():
    from demoforge.labelers.idm.infer import predict_motion

    rng = np.random.default_rng(0)
    train = [_with_poses(_moving_square_episode(i, rng)) for i in range(6)]
    val = [_with_poses(_moving_square_episode(10 + i, rng)) for i in range(2)]
    cfg = IDMConfig(
        action_names=NAMES, camera="synthetic", image_size=16, channels=16, motion_span=4,
        pooling="keypoints",
    )  # fmt: skip
    settings = TrainSettings(steps=300, batch=32, lr=3e-3, warmup_steps=20, val_every=100)
    cfg, result = train_idm(cfg, train, val, settings)
    motion = result.metrics["ensemble"]["motion"]
    assert set(motion) == {"gap_2", "gap_4"}
    far = motion["gap_4"]
    assert far["position_error_mean_m"] < 0.3 * far["no_motion_position_error_mean_m"]
    models = [load_state(cfg, s) for s in result.state_dicts]
    first, second = val[0].frames[:-4], val[0].frames[4:]
    read, actions = predict_motion(models, cfg, first, second)
    assert read.shape == (len(first), 6) and actions.shape == (len(first), len(NAMES))
    back, _ = predict_motion(models, cfg, second, first)  # the other way: the opposite motion
    assert np.abs(read[:, :2] + back[:, :2]).mean() < 0.5 * np.abs(read[:, :2]).mean()
    # the action head is as before: label_video returns actions only
    assert label_video(models, cfg, val[0].frames)[0].shape == (len(val[0].frames), 3)


def load_state(cfg: IDMConfig, state: dict) -> InverseDynamicsModel:
    from demoforge.labelers.idm.train import load_state

    return load_state(cfg, state)


def test_motion_pairs_span_both_ways_within_one_episode():
    from demoforge.labelers.idm.train import motion_pairs

    rng = np.random.default_rng(0)
    ep = _with_poses(_moving_square_episode(0, rng, steps=5))
    a, b, motion = motion_pairs(ep, 2)
    assert sorted(set((b - a).tolist())) == [-2, -1, 1, 2] and len(a) == 2 * (4 + 3)
    assert ((a >= 0) & (a < 5) & (b >= 0) & (b < 5)).all()
    np.testing.assert_allclose(motion[:, :3], ep.poses[b, :3] - ep.poses[a, :3], atol=1e-6)
    np.testing.assert_allclose(motion[:, 5], 0.01 * (b - a), atol=1e-6)  # the z rotation


def test_spatial_softmax_finds_the_brightest_pixel():
    from demoforge.labelers.idm.model import spatial_softmax

    features = torch.zeros(1, 2, 5, 7)
    features[0, 0, 0, 6] = 50.0  # top right
    features[0, 1, 4, 0] = 50.0  # bottom left
    np.testing.assert_allclose(spatial_softmax(features)[0], [1, -1, -1, 1], atol=1e-6)


def test_relative_motion_moves_one_pose_onto_the_other():
    from scipy.spatial.transform import Rotation

    from demoforge.labelers.idm.pose import motion_errors, moved_pose, relative_motion

    first = np.array([[0.1, 0.2, 0.9, *Rotation.from_euler("x", 3.0).as_quat()]])
    second = np.array([[0.12, 0.2, 0.85, *Rotation.from_euler("xz", [3.0, 0.2]).as_quat()]])
    motion = relative_motion(first, second)
    np.testing.assert_allclose(motion[0, :3], [0.02, 0, -0.05], atol=1e-12)
    reached = moved_pose(first[0], motion[0])
    np.testing.assert_allclose(reached[:3], second[0, :3], atol=1e-12)
    turn = Rotation.from_quat(reached[3:]) * Rotation.from_quat(second[0, 3:]).inv()
    assert turn.magnitude() < 1e-9
    errors = motion_errors(motion + [0.03, 0, 0, 0, 0, 0], motion)
    assert errors["position_error_mean_m"] == pytest.approx(0.03)
    assert errors["rotation_error_mean_deg"] == pytest.approx(0.0, abs=1e-6)
    assert errors["no_motion_position_error_mean_m"] == pytest.approx(np.hypot(0.02, 0.05))


def test_a_motion_config_round_trips_and_refuses_bad_values():
    cfg = _cfg(motion_span=10, pooling="keypoints")
    assert IDMConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    for bad in ({"motion_span": -1}, {"pooling": "max"}):
        with pytest.raises(ValueError, match="motion_span|pooling"):
            IDMConfig.from_dict({**cfg.to_dict(), **bad})
