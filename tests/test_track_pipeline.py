"""``demoforge track`` end to end: the collected Door dataset (real rendering, real OpenCV,
simulator ground truth) and a folder of video files; bad input leaves nothing behind."""

from __future__ import annotations

import shutil
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from demoforge.labelers.tracking.clips import ClipSpec
from demoforge.pipelines.cli import app
from demoforge.pipelines.machinery.dataset_io import open_dataset, read_video_frames
from demoforge.pipelines.track import TrackConfig, TrackError, track
from tests.test_tracking import texture_video

SHORT = ClipSpec(clip_seconds=2.0, min_seconds=1.0)  # the fixture's episodes last about 3 s
AJ_FLOOR = 0.3  # measured at 48 px, 2 s clips: lk 0.42, lk-anchored 0.50, dis 0.50


def write_video(path: Path, frames: np.ndarray, fps: int = 10) -> None:
    """Encode (T, H, W, 3) uint8 RGB frames losslessly (FFV1 in Matroska)."""
    with av.open(str(path), "w") as container:
        stream = container.add_stream("ffv1", rate=fps)
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "bgr0"
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode())


def _nothing_written(out: Path) -> bool:
    return not any(p.name.startswith((out.name, f".{out.name}")) for p in out.parent.iterdir())


@pytest.fixture(scope="module")
def tracked(door_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("track") / "tracks"
    cfg = TrackConfig(door_dataset, out, clips=SHORT, grid=6, backends=("lk", "lk-anchored", "dis"))
    return cfg, track(cfg)


def test_dataset_clips_tracks_images_and_metrics(tracked, door_dataset):
    cfg, report = tracked
    out = cfg.out
    clips = pq.read_table(out / "clips.parquet").to_pylist()
    view = open_dataset(door_dataset)
    assert report.clips == len(clips) == 3 and report.videos_without_clip == []
    first = clips[0]
    assert first["camera"] == "agentview" and (first["width"], first["height"]) == (48, 48)
    assert first["start_frame"] == 0 and first["end_frame"] == 39 and first["fps"] == view.fps
    assert first["end_time"] == pytest.approx(39 / view.fps)
    tracks = pq.read_table(out / "tracks").to_pandas()
    assert len(tracks) == 3 * 3 * 36 * 40  # clips x backends x points x frames
    assert set(tracks.columns) >= {
        "clip_id",
        "point_id",
        "frame",
        "x",
        "y",
        "visible",
        "gt_x",
        "gt_y",
        "gt_visible",
    }
    # frame 0 is the query grid, and ground truth reprojects onto it
    frame0 = tracks[tracks.frame == 0]
    assert np.allclose(
        frame0[["x", "y"]].to_numpy(), frame0[["gt_x", "gt_y"]].to_numpy(), atol=1e-3
    )
    path, start, stop = view.episode(0).videos["observation.images.agentview"]
    video = read_video_frames(path, start, stop)
    initial = cv2.imread(str(out / "images" / first["clip_id"] / "initial.png"))[..., ::-1]
    goal = cv2.imread(str(out / "images" / first["clip_id"] / "goal.png"))[..., ::-1]
    assert np.array_equal(initial, video[0]) and np.array_equal(goal, video[39])
    metrics = pq.read_table(out / "metrics.parquet").to_pandas()
    assert len(metrics) == 9 and set(metrics.backend) == {"lk", "lk-anchored", "dis"}
    for name, m in report.metrics.items():
        assert m["average_jaccard"] > AJ_FLOOR, name
        assert 0 < m["occlusion_accuracy"] <= 1 and 0 < m["delta_avg"] <= 1
    card = (out / "README.md").read_text()
    assert "| lk-anchored | 3 |" in card and "top-left corner" in card


def test_resume_of_a_finished_output_does_nothing(tracked):
    cfg, _ = tracked
    cfg.resume = True
    assert track(cfg).skipped
    cfg.resume = False


def test_video_folder_without_ground_truth(tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    write_video(videos / "a_long.mkv", texture_video((0.4, 0.2), frames=25))
    write_video(videos / "b_short.mkv", texture_video((0.0, 0.0), frames=8))
    result = CliRunner().invoke(
        app,
        [
            "track", str(videos), str(tmp_path / "out"), "--clip-seconds", "1.0",
            "--min-seconds", "1.0", "--grid", "4", "--margin", "16",
        ],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "2 clips from 2 videos (1 too short for a clip)" in result.output
    clips = pq.read_table(tmp_path / "out" / "clips.parquet").to_pylist()
    assert [c["source"] for c in clips] == ["a_long.mkv", "a_long.mkv"]
    assert [c["start_frame"] for c in clips] == [0, 10]
    tracks = pq.read_table(tmp_path / "out" / "tracks").to_pandas()
    assert tracks.gt_x.isna().all() and tracks.gt_visible.isna().all()
    clip1 = tracks[(tracks.clip_id == clips[1]["clip_id"])].sort_values(["point_id", "frame"])
    motion = clip1.groupby("point_id")[["x", "y"]].agg(lambda v: v.iloc[-1] - v.iloc[0])
    assert np.allclose(motion.to_numpy(), [3.6, 1.8], atol=0.1)  # 9 frames x (0.4, 0.2) px


def test_bad_input_is_named_and_nothing_is_written(door_dataset, tmp_path):
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "clip.mp4").write_bytes(b"not a video at all")
    no_extras = tmp_path / "no_extras"
    shutil.copytree(door_dataset, no_extras, ignore=shutil.ignore_patterns("extras"))
    corrupt = tmp_path / "corrupt"
    shutil.copytree(door_dataset, corrupt, ignore=shutil.ignore_patterns("extras"))
    for video in corrupt.glob("videos/*/*/*.mp4"):
        video.write_bytes(b"\x00" * 64)
    out = tmp_path / "out"
    cases = [
        (TrackConfig(corrupt, out, clips=SHORT), r"episode 0: .*file-000\.mp4: cannot read video"),
        (TrackConfig(broken, out, clips=SHORT), r"clip\.mp4: cannot read video"),
        (
            TrackConfig(door_dataset, out, camera="frontview", clips=SHORT),
            "camera 'frontview'.*agentview",
        ),
        (
            TrackConfig(door_dataset, out, clips=ClipSpec(60.0, None, 30.0)),
            r"no video is at least.*episode",
        ),
        (TrackConfig(door_dataset, out, clips=SHORT, grid=0), r"file-000\.mp4: episode 0: --grid"),
        (TrackConfig(door_dataset, out, clips=SHORT, backends=("nope",)), "available: lk"),
        (
            TrackConfig(no_extras, out, clips=SHORT, ground_truth="on"),
            "needs saved simulator states",
        ),
    ]
    for cfg, message in cases:
        with pytest.raises(TrackError, match=message):
            track(cfg)
        assert _nothing_written(out)
    result = CliRunner().invoke(app, ["track", str(door_dataset), str(out), "--grid", "0"])
    assert result.exit_code == 2 and "--grid must be" in result.output
    assert _nothing_written(out)


def test_query_views_and_clip_view(tracked, tmp_path):
    from demoforge.pipelines.query import query
    from demoforge.pipelines.view import Sink, view_track_clip
    from tests.test_view import read_blueprint, read_rrd

    cfg, _ = tracked
    # occlusion accuracy recomputed in SQL from the tracks equals the stored metric
    table = query(
        [cfg.out],
        """SELECT m.clip_id, m.occlusion_accuracy AS stored,
                  avg(CASE WHEN t.visible = t.gt_visible THEN 1.0 ELSE 0.0 END) AS recomputed
           FROM tracks t JOIN track_metrics m USING (run, clip_id, backend)
           JOIN clips c USING (run, clip_id)
           WHERE t.frame > 0 AND t.gt_visible IS NOT NULL AND t.backend = 'lk'
           GROUP BY ALL ORDER BY 1""",
    ).to_pylist()
    assert len(table) == 3
    for row in table:
        assert row["recomputed"] == pytest.approx(row["stored"])
    rrd = tmp_path / "clip.rrd"
    counts = view_track_clip(cfg.out, None, "lk-anchored", Sink(rrd=rrd))
    assert counts == {"prediction": 40, "ground_truth": 40}
    chunks = read_rrd(rrd)
    assert {"/prediction/image", "/prediction/visible", "/ground_truth/occluded"} <= set(chunks)
    shown = sum(c.num_rows for c in chunks["/prediction/tails"])
    assert shown == 40
    layers = ("image", "visible", "occluded", "tails")
    assert read_blueprint(rrd)["views"] == [
        ("2D", "lk-anchored", "prediction", tuple(f"prediction/{x}" for x in layers)),
        (
            "2D",
            "simulator ground truth",
            "ground_truth",
            tuple(f"ground_truth/{x}" for x in layers),
        ),
    ]
    with pytest.raises(ValueError, match="no tracks of backend"):
        view_track_clip(cfg.out, None, "nope", Sink(rrd=tmp_path / "x.rrd"))


def test_v21_source_gives_the_same_clips_and_ground_truth(tracked, tmp_path):
    from tests.test_dataset_io import make_v21_copy

    cfg, _ = tracked
    v21 = make_v21_copy(cfg.source, tmp_path / "v21")
    out = tmp_path / "v21_tracks"
    report = track(TrackConfig(v21, out, clips=SHORT, grid=6, backends=("lk",), episodes=[1]))
    assert report.clips == 1 and set(report.metrics) == {"lk"}
    ours = pq.read_table(out / "tracks").to_pandas()
    v3 = pq.read_table(cfg.out / "tracks").to_pandas()
    v3 = v3[(v3.backend == "lk") & (v3.clip_id == ours.clip_id.iloc[0])]
    key = ["point_id", "frame"]
    ours, v3 = (
        ours.sort_values(key).reset_index(drop=True),
        v3.sort_values(key).reset_index(drop=True),
    )
    # the simulator ground truth does not depend on the layout (or on the video's encoding)
    assert ours[["gt_x", "gt_y", "gt_visible"]].equals(v3[["gt_x", "gt_y", "gt_visible"]])
    clip = pq.read_table(out / "clips.parquet").to_pylist()[0]
    assert (clip["episode"], clip["start_frame"], clip["end_frame"]) == (1, 0, 39)


def test_tracks_as_per_frame_features_of_a_dataset_copy(tracked, door_dataset, tmp_path):
    """--as-features: the tracks land in a LeRobot copy of the dataset, frame by frame, with
    -1 / invisible outside the clips."""
    import pyarrow.parquet as pq

    from demoforge.pipelines.machinery.dataset_io import load_lerobot, open_dataset
    from demoforge.pipelines.machinery.shards import ExecutorConfig
    from demoforge.pipelines.track import write_track_features

    _, report = tracked
    out = tmp_path / "with_tracks"
    write_track_features(door_dataset, report.out, out, "lk", ExecutorConfig())
    ds = load_lerobot(out)
    key, seen = "observation.tracks.agentview", "observation.tracks_visible.agentview"
    assert tuple(ds.meta.features[key]["shape"]) == (72,)
    assert tuple(ds.meta.features[seen]["shape"]) == (36,)
    view = open_dataset(out)
    clip = pq.read_table(report.out / "clips.parquet").to_pylist()[0]
    rows = pq.read_table(report.out / "tracks").to_pandas()
    rows = rows[(rows.clip_id == clip["clip_id"]) & (rows.backend == "lk") & (rows.point_id == 4)]
    positions = view.column(clip["episode"], key).reshape(
        len(view.column(clip["episode"], seen)), -1, 2
    )
    for row in rows.itertuples():
        t = clip["start_frame"] + row.frame
        np.testing.assert_allclose(positions[t, 4], [row.x, row.y], atol=1e-4)
    after = clip["end_frame"] + 1
    if after < len(positions) and not any(
        c["episode"] == clip["episode"] and c["start_frame"] >= after
        for c in pq.read_table(report.out / "clips.parquet").to_pylist()
    ):
        assert (positions[after:] == -1).all()
    assert key in ds.meta.stats
