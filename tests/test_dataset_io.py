"""Reading v3.0 and v2.1 layouts, and clear errors for bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from demoforge.pipelines.machinery.dataset_io import DatasetError, open_dataset
from demoforge.pipelines.machinery.extras import ExtrasError


def make_v21_copy(v3_root: Path, out: Path) -> Path:
    """Rewrite a v3.0 dataset in the v2.1 layout RoboCasa publishes (per-episode parquet and
    mp4, jsonl metadata with per-episode stats), keeping extras/."""
    from lerobot.datasets.compute_stats import compute_episode_stats
    from lerobot.datasets.video_utils import encode_video_frames
    from PIL import Image

    from demoforge.pipelines.machinery.dataset_io import load_lerobot

    view = open_dataset(v3_root)
    lerobot_ds = load_lerobot(v3_root)
    info = dict(view.info)
    info["codebase_version"] = "v2.1"
    info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    info["video_path"] = (
        "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    )
    info["chunks_size"] = 1000
    info["total_chunks"] = 1
    info["total_videos"] = len(view.video_keys) * len(view.episodes)
    for v3_only in ("data_files_size_in_mb", "video_files_size_in_mb"):
        info.pop(v3_only, None)
    (out / "meta").mkdir(parents=True)
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    with open(out / "meta" / "episodes.jsonl", "w") as f:
        for ep in view.episodes:
            f.write(
                json.dumps({"episode_index": ep.index, "tasks": ep.tasks, "length": ep.length})
                + "\n"
            )
    with open(out / "meta" / "tasks.jsonl", "w") as f:
        for index, task in view.tasks.items():
            f.write(json.dumps({"task_index": index, "task": task}) + "\n")
    numeric = {
        k: v for k, v in info["features"].items() if v["dtype"] not in ("video", "image", "string")
    }
    stats_file = open(out / "meta" / "episodes_stats.jsonl", "w")
    start = 0
    for ep in view.episodes:
        frames = view.frames(ep.index)
        path = out / info["data_path"].format(episode_chunk=0, episode_index=ep.index)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(frames, path)
        columns = {k: np.asarray(frames[k].to_pylist(), dtype=np.float64) for k in numeric}
        columns = {k: v if v.ndim > 1 else v[:, None] for k, v in columns.items()}
        stats = compute_episode_stats(columns, numeric)
        for key in view.video_keys:
            video = out / info["video_path"].format(
                episode_chunk=0, video_key=key, episode_index=ep.index
            )
            video.parent.mkdir(parents=True, exist_ok=True)
            images = video.parent / f"frames_{ep.index}"
            images.mkdir()
            for t in range(ep.length):
                chw = lerobot_ds[start + t][key]
                Image.fromarray((chw.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(
                    images / f"frame-{t:06d}.png"
                )
            encode_video_frames(images, video, info["fps"])
            shutil.rmtree(images)
            stats[key] = {
                k: np.full((3, 1, 1), 0.5) if k != "count" else np.array([ep.length])
                for k in ("min", "max", "mean", "std", "count")
            }
        start += ep.length
        serial = {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in stats.items()}
        stats_file.write(json.dumps({"episode_index": ep.index, "stats": serial}) + "\n")
    stats_file.close()
    shutil.copytree(v3_root / "extras", out / "extras")
    return out


def test_v21_layout_reads_like_v3(door_dataset, tmp_path):
    v21 = open_dataset(make_v21_copy(door_dataset, tmp_path / "v21"))
    v3 = open_dataset(door_dataset)
    assert v21.version == "v2.1"
    assert [e.length for e in v21.episodes] == [e.length for e in v3.episodes]
    assert v21.tasks == v3.tasks
    for ep in v3.episodes:
        np.testing.assert_array_equal(
            v21.column(ep.index, "observation.state"), v3.column(ep.index, "observation.state")
        )
        np.testing.assert_array_equal(v21.extras(ep.index).states, v3.extras(ep.index).states)
        assert (
            v21.episode(ep.index).videos["observation.images.agentview"][0].name
            == f"episode_{ep.index:06d}.mp4"
        )


@pytest.fixture
def scratch(door_dataset, tmp_path) -> Path:
    copy = tmp_path / "scratch"
    shutil.copytree(door_dataset, copy)
    return copy


def test_missing_extras_names_the_folder(scratch):
    shutil.rmtree(scratch / "extras")
    with pytest.raises(ExtrasError, match=r"extras.*no extras/ folder"):
        open_dataset(scratch).extras(0)


def test_states_length_mismatch_names_file_and_episode(scratch):
    path = scratch / "extras" / "episode_000001" / "states.npz"
    states = np.load(path)["states"]
    np.savez(path, states=states[:-5])
    with pytest.raises(
        ExtrasError, match=r"episode_000001/states\.npz: episode 1: states have \d+ rows"
    ):
        open_dataset(scratch).extras(1)
    # other episodes still read
    assert open_dataset(scratch).extras(0).states.shape[0] > 0


def test_corrupt_parquet_names_file_and_episode(scratch):
    data = open_dataset(scratch).episode(2).data_path
    data.write_bytes(data.read_bytes()[:200])
    with pytest.raises(DatasetError, match=rf"{data.name}: episode 2: cannot read parquet"):
        open_dataset(scratch).frames(2)


def test_not_a_dataset(tmp_path):
    with pytest.raises(DatasetError, match="meta/info.json is missing"):
        open_dataset(tmp_path)


@pytest.mark.parametrize("statistics", [True, False])
def test_row_groups_of_episodes_hold_what_a_filter_reads(tmp_path, statistics):
    import pyarrow as pa

    from demoforge.pipelines.machinery.dataset_io import read_row_groups_of

    episode = np.repeat(np.arange(9), [3, 1, 4, 2, 5, 1, 2, 3, 4])
    table = pa.table({"index": np.arange(len(episode)), "episode_index": episode})
    path = tmp_path / "data.parquet"
    # row groups of 5 rows: some hold several episodes, some episodes span two groups
    pq.write_table(table, path, row_group_size=5, write_statistics=statistics)
    for wanted in ([0], [2], [4, 7], [8], [1, 5, 6], [9]):
        got = read_row_groups_of(path, wanted)
        expected = pq.read_table(path, filters=[("episode_index", "in", wanted)])
        mask = np.isin(got["episode_index"].to_numpy(), wanted)
        assert got.filter(pa.array(mask)).equals(expected)
        if statistics:  # only the groups that hold one of the episodes were read
            groups = {int(i) // 5 for i in np.flatnonzero(np.isin(episode, wanted))}
            assert got.num_rows == sum(min(5, len(episode) - 5 * g) for g in groups)
        else:
            assert got.num_rows == len(episode)


def test_episode_frames_come_ordered_by_frame_from_a_shuffled_file(scratch):
    import pyarrow as pa

    from demoforge.pipelines.machinery.dataset_io import _by_episode_and_frame

    view = open_dataset(scratch)
    path = view.episode(0).data_path
    table = pq.read_table(path)
    pq.write_table(table.take(np.random.default_rng(0).permutation(table.num_rows)), path)
    assert open_dataset(scratch).episodes_frames([0])[0].equals(table)
    # episodes interleaved in one file, a frame twice: ordered, ties kept in file order
    mixed = pa.table(
        {
            "episode_index": [3, 1, 3, 1, 1, 3],
            "frame_index": [1, 1, 0, 0, 1, 2],
            "row": [0, 1, 2, 3, 4, 5],
        }
    )
    ordered = _by_episode_and_frame(mixed)
    assert ordered["row"].to_pylist() == [3, 1, 4, 2, 0, 5]
    assert _by_episode_and_frame(ordered) is ordered  # already ordered: left as it is
