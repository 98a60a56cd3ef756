"""``demoforge track``: label video clips with point tracks (Track2Act style) and, where the
source has saved simulator states, score each tracker against simulator ground truth.

SOURCE is a LeRobot dataset (v3.0 or v2.1; one camera stream) or a folder of video files.
Each video is cut into clips by time; a ``grid x grid`` lattice of queries on each clip's
first frame is tracked through the clip by every chosen backend. Output folder::

    clips.parquet        clip_id, source, episode, camera, start/end frame and time, fps, size
    tracks/shard-*.parquet   clip_id, backend, point_id, frame (in the clip), x, y, visible,
                         gt_x, gt_y, gt_visible (null without ground truth)
    images/<clip_id>/initial.png, goal.png   the clip's first and last frame
    metrics.parquet      TAP-Vid metrics per clip and backend (with ground truth)
    summary.json         counts and metrics per backend; README.md: the card

Pixel convention everywhere: ``(x, y)``, ``(0, 0)`` the top-left corner of the top-left
pixel, at the clip's native resolution. Runs as shards of videos (``pipelines.machinery.shards``).
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from demoforge.data_cards.card import tool_versions
from demoforge.errors import DemoforgeError
from demoforge.evaluators.tapvid import TrackMetrics, mean_metrics, tapvid_metrics
from demoforge.labelers.tracking.clips import ClipError, ClipSpec, ClipWindow, cut_clips, query_grid
from demoforge.labelers.tracking.registry import BACKENDS, describe_backends, make_tracker
from demoforge.options import (
    EPISODES,
    NAMES,
    command_line,
    input_path,
    option,
    options_fingerprint,
    output_path,
    render_episode_spec,
)
from demoforge.pipelines.machinery.dataset_io import (
    DatasetError,
    DatasetView,
    dataset_fingerprint,
    open_dataset,
    read_video_frames,
)
from demoforge.pipelines.machinery.guard import check_outputs, guarded
from demoforge.pipelines.machinery.memory import check_memory, max_memory_option
from demoforge.pipelines.machinery.shards import (
    ExecutorConfig,
    Shard,
    default_shard_size,
    plan_shards,
    resume_option,
    run_sharded,
    shard_size_option,
)

VIDEO_SUFFIXES = (".mp4", ".mkv", ".webm")
IMAGE_PREFIX = "observation.images."
GROUND_TRUTH_MODES = ("auto", "on", "off")


class TrackError(DemoforgeError, ValueError):
    """Bad track input or settings; the message names the file and episode."""


@dataclass
class TrackConfig:
    source: Path = input_path(
        help="LeRobot dataset (v3.0 or v2.1) or a folder of mp4/mkv/webm files.", positional=True
    )
    out: Path = output_path(help="Output folder (must not exist).", positional=True)
    camera: str | None = option(None, "Camera stream, e.g. agentview (default: the first).")
    clips: ClipSpec = field(default_factory=ClipSpec)
    grid: int = option(20, "Queries: a grid x grid lattice on frame 0.")
    margin: float | None = option(None, "Grid margin in pixels (default 5% of the short side).")
    jitter: float = option(0.0, "Jitter grid points by this fraction of a cell.")
    backends: tuple[str, ...] = option(
        ("lk",),
        f"Tracker backend(s), comma-separated: {BACKENDS.describe()}.",
        flag="backend",
        codec=NAMES,
    )
    ground_truth: str = option(
        "auto",
        "auto (when extras/ holds simulator states), on or off.",
        choices=lambda: GROUND_TRUTH_MODES,
    )
    episodes: list[int] | None = option(
        None, "Episodes (or video numbers), e.g. 0,3,5-9.", codec=EPISODES
    )
    shard_size: int | None = shard_size_option(help="Videos per shard; default: about 64 shards.")
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    resume: bool = resume_option()
    max_memory: int | None = max_memory_option()  # bytes; default: half of the machine's RAM
    as_features: Path | None = output_path(
        None,
        "Also write a copy of the dataset here with per-frame observation.tracks.<camera> and "
        "observation.tracks_visible.<camera> of the first backend.",
    )


@dataclass(frozen=True)
class VideoItem:
    """One video to cut: an episode's camera stream (frames ``from_s <= t < to_s`` of
    ``path``) or a whole video file (``episode`` is then its number in the folder)."""

    episode: int
    path: str
    from_s: float
    to_s: float
    frames: int
    fps: float
    width: int
    height: int


@dataclass(frozen=True)
class TrackJob:
    """What every shard needs (picklable): the config, and what planning resolved from the
    source: its camera, its videos and whether ground truth is computed."""

    cfg: TrackConfig
    camera: str
    videos: dict[int, VideoItem]
    ground_truth: bool

    @property
    def source(self) -> str:
        return str(self.cfg.source)


@dataclass
class TrackReport:
    out: Path
    videos: int
    clips: int
    videos_without_clip: list[int]
    metrics: dict[str, dict]
    skipped: bool = False


# --- planning: everything checked before anything is written ---------------------------


def _probe(path: Path) -> tuple[float, int, int, int]:
    """fps, frame count (0 if the container does not say), width, height of a video file."""
    import av

    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            fps = float(stream.average_rate or 0)
            frames = int(stream.frames or 0)
            if not frames:  # Matroska/WebM do not store a count: count packets (no decoding)
                frames = sum(1 for packet in container.demux(stream) if packet.size)
            return fps, frames, stream.codec_context.width, stream.codec_context.height
    except (av.FFmpegError, IndexError, OSError) as exc:
        raise TrackError(f"{path}: cannot read video: {exc}") from exc


def camera_key(features: dict, camera: str | None, where: Path) -> str:
    """The video feature key of ``camera`` (``agentview`` or the full key); default the first."""
    keys = [k for k, v in features.items() if v.get("dtype") == "video"]
    if not keys:
        raise TrackError(f"{where}: the dataset has no video streams")
    if camera is None:
        return keys[0]
    for key in (camera, IMAGE_PREFIX + camera):
        if key in keys:
            return key
    names = ", ".join(k.removeprefix(IMAGE_PREFIX) for k in keys)
    raise TrackError(f"{where}: camera {camera!r} is not in the dataset; it has {names}")


def _dataset_videos(cfg: TrackConfig) -> tuple[str, dict[int, VideoItem], bool]:
    view = open_dataset(cfg.source)
    key = camera_key(view.features, cfg.camera, cfg.source)
    all_eps = [e.index for e in view.episodes]
    episodes = sorted(set(cfg.episodes)) if cfg.episodes else all_eps
    missing = sorted(set(episodes) - set(all_eps))
    if missing:
        raise TrackError(
            f"{cfg.source}: episodes {render_episode_spec(missing)} do not exist "
            f"({len(all_eps)} episodes)"
        )
    probes: dict[Path, tuple] = {}
    videos = {}
    for ep in episodes:
        path, from_s, to_s = view.episode(ep).videos[key]
        if path not in probes:
            try:
                probes[path] = _probe(path)
            except TrackError as exc:
                raise TrackError(f"episode {ep}: {exc}") from exc
        _, _, width, height = probes[path]
        length = view.episode(ep).length
        videos[ep] = VideoItem(ep, str(path), from_s, to_s, length, view.fps, width, height)
    has_extras = view.extras_dir.is_dir()
    return key.removeprefix(IMAGE_PREFIX), videos, has_extras


def _folder_videos(cfg: TrackConfig) -> tuple[str, dict[int, VideoItem], bool]:
    files = sorted(p for p in cfg.source.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
    if not files:
        raise TrackError(f"{cfg.source}: no video files ({', '.join(VIDEO_SUFFIXES)})")
    selected = set(cfg.episodes) if cfg.episodes else set(range(len(files)))
    videos = {}
    for number, path in enumerate(files):
        if number in selected:
            fps, frames, width, height = _probe(path)
            if fps <= 0 or frames <= 0:
                raise TrackError(f"{path}: video {number}: no frame rate or frame count")
            videos[number] = VideoItem(number, str(path), 0.0, np.inf, frames, fps, width, height)
    return cfg.camera or "video", videos, False


def _check_clips(cfg: TrackConfig, videos: dict[int, VideoItem]) -> None:
    for v in videos.values():
        try:
            query_grid(v.width, v.height, cfg.grid, cfg.margin, cfg.jitter)
        except ClipError as exc:
            raise TrackError(f"{v.path}: episode {v.episode}: {exc}") from exc
    windows = {ep: cut_clips(v.frames, v.fps, cfg.clips) for ep, v in videos.items()}
    if not any(windows.values()):
        longest = max(videos.values(), key=lambda v: v.frames / v.fps)
        raise TrackError(
            f"{cfg.source}: no video is at least --min-seconds {cfg.clips.min_seconds} s long: "
            f"the longest is {longest.frames / longest.fps:.2f} s ({longest.path}, episode "
            f"{longest.episode}); lower --min-seconds / --clip-seconds"
        )


# bytes per query point, clip frame and backend at a shard's peak: its long-table row (about
# 50 B: ids, x, y, visibility, ground truth) and the transient copies that build it
TRACK_BYTES_PER_POINT_FRAME = 80


def shard_memory(job: TrackJob, shard: Shard) -> float:
    """Estimated peak bytes of one track shard: every track row of its clips, held until the
    shard writes them, plus the decoded frames of its largest video."""
    rows, frames = 0, 0
    for episode in shard.items:
        video = job.videos[episode]
        clip_frames = sum(w.frames for w in cut_clips(video.frames, video.fps, job.cfg.clips))
        rows += clip_frames * job.cfg.grid**2 * len(job.cfg.backends)
        frames = max(frames, video.frames * video.width * video.height * 3)
    return rows * TRACK_BYTES_PER_POINT_FRAME + frames


def check_track_memory(cfg: TrackConfig, job: TrackJob, shards: list[Shard]) -> None:
    """Refuse, before any shard runs, work whose concurrent shards exceed the memory budget."""
    if not shards:
        return
    peaks = sorted(((shard_memory(job, s), s) for s in shards), key=lambda p: p[0])
    concurrent = peaks[-min(cfg.executor.workers, len(shards)) :]
    worst = concurrent[-1][1]
    check_memory(
        sum(p for p, _ in concurrent),
        f"track: {len(concurrent)} concurrent shard(s) ({worst.describe('episodes')} holds "
        f"{job.cfg.grid**2} points x their clip frames x {len(job.cfg.backends)} backend(s))",
        "--grid, --shard-size or --workers",
        cfg.max_memory,
    )


def check_settings(cfg: TrackConfig) -> None:
    """The options alone (before the source is read): ``TrackError`` names the option."""
    if not cfg.backends:
        raise TrackError(f"--backend: no tracker backend given; available: {describe_backends()}")
    for name in cfg.backends:
        if name not in BACKENDS:
            raise TrackError(f"unknown tracker backend {name!r}; available: {describe_backends()}")
    if cfg.ground_truth not in GROUND_TRUTH_MODES:
        raise TrackError(f"--ground-truth must be one of {', '.join(GROUND_TRUTH_MODES)}")
    if not 0 <= cfg.jitter < 1:
        raise TrackError(f"--jitter must be in [0, 1), got {cfg.jitter}")
    if cfg.margin is not None and not (math.isfinite(cfg.margin) and cfg.margin >= 0):
        raise TrackError(f"--margin must be a finite number of pixels >= 0, got {cfg.margin}")


def check_as_features(source: Path, tracks_dir: Path, out: Path) -> None:
    """``--as-features OUT``: refused before any work when OUT overlaps the source or the
    tracks, exists, or when the source is a video folder (there is no dataset to copy)."""
    check_outputs([Path(out)], [Path(source), Path(tracks_dir)])
    if not (Path(source) / "meta" / "info.json").exists():
        raise TrackError(f"{source}: --as-features needs a LeRobot dataset, not a video folder")


def plan_track(cfg: TrackConfig) -> TrackJob:
    """Check the source and settings and describe the work; raises ``TrackError``."""
    check_settings(cfg)
    source = Path(cfg.source)
    if not source.is_dir():
        raise TrackError(f"{source}: no such folder")
    try:
        is_dataset = (source / "meta" / "info.json").exists()
        camera, videos, has_extras = (_dataset_videos if is_dataset else _folder_videos)(cfg)
    except DatasetError as exc:
        raise TrackError(str(exc)) from exc
    if cfg.ground_truth == "on" and not has_extras:
        raise TrackError(f"{source}: --ground-truth on needs saved simulator states in extras/")
    _check_clips(cfg, videos)
    gt = cfg.ground_truth == "on" or (cfg.ground_truth == "auto" and has_extras)
    return TrackJob(cfg, camera, videos, gt)


def source_fingerprint(source: Path) -> str:
    """The dataset fingerprint, or for a video folder a hash of file names and sizes."""
    if (source / "meta" / "info.json").exists():
        return dataset_fingerprint(source)
    digest = hashlib.sha256()
    for path in sorted(source.iterdir()):
        if path.suffix.lower() in VIDEO_SUFFIXES:
            digest.update(f"{path.name}:{path.stat().st_size}".encode())
    return f"{source.name}@sha256:{digest.hexdigest()[:16]}"


def job_fingerprint(cfg: TrackConfig, job: TrackJob, shard_size: int) -> dict:
    return {
        **options_fingerprint(cfg),
        "source": source_fingerprint(Path(cfg.source)),
        "camera": job.camera,
        "episodes": sorted(job.videos),
        "backends": {b: make_tracker(b).options() for b in cfg.backends},
        "ground_truth": job.ground_truth,
        "shard_size": shard_size,
    }


# --- one shard: decode, cut, track, ground truth ----------------------------------------


def clip_id(episode: int, window: ClipWindow) -> str:
    return f"ep{episode:06d}_f{window.start:06d}"


def _read_video(job: TrackJob, video: VideoItem) -> np.ndarray:
    """All frames (T, H, W, 3) uint8 of one video; errors name the file and the episode."""
    frames = read_video_frames(Path(video.path), video.from_s, video.to_s, episode=video.episode)
    if np.isfinite(video.to_s) and len(frames) != video.frames:
        raise TrackError(
            f"{video.path}: episode {video.episode}: decoded {len(frames)} frames, "
            f"the dataset says {video.frames}"
        )
    return frames


class _GroundTruth:
    """Renders ground truth for the clips of one episode (model loaded once)."""

    def __init__(self, job: TrackJob, view: DatasetView, episode: int, width: int, height: int):
        from demoforge.extractors.gt_tracks import SceneRenderer, focal_length
        from demoforge.extractors.replay import check_states, qpos_of
        from demoforge.extractors.scene import load_model

        extras = view.extras(episode)
        model = load_model(extras.model_path, kinematic=False)  # meshes: occlusion needs them
        check_states(extras.states, model, f"{extras.model_path.parent} (episode {episode})")
        self.qpos = qpos_of(extras.states, model)
        try:
            self.renderer = SceneRenderer(model, job.camera, width, height)
        except ValueError as exc:
            raise TrackError(f"{extras.model_path}: episode {episode}: {exc}") from exc
        self.focal = focal_length(model, self.renderer.camera, height)

    def clip(self, window: ClipWindow, queries: np.ndarray):
        from demoforge.extractors.gt_tracks import ground_truth_tracks

        frames = self.renderer.render(self.qpos[window.start : window.stop])
        return ground_truth_tracks(frames, queries, self.focal, self.renderer.near)

    def close(self) -> None:
        self.renderer.close()


def _track_rows(cid: str, backend: str, tracks: np.ndarray, visible: np.ndarray, gt) -> pa.Table:
    """Long table of one clip and backend: one row per point and frame."""
    n, t = visible.shape
    columns = {
        "clip_id": pa.array([cid] * (n * t)),
        "backend": pa.array([backend] * (n * t)),
        "point_id": pa.array(np.repeat(np.arange(n, dtype=np.int32), t)),
        "frame": pa.array(np.tile(np.arange(t, dtype=np.int32), n)),
        "x": pa.array(tracks[..., 0].ravel()),
        "y": pa.array(tracks[..., 1].ravel()),
        "visible": pa.array(visible.ravel()),
    }
    if gt is None:
        null_f, null_b = pa.nulls(n * t, pa.float32()), pa.nulls(n * t, pa.bool_())
        columns.update(gt_x=null_f, gt_y=null_f, gt_visible=null_b)
    else:
        mask = np.repeat(~gt.query_valid, t)
        columns["gt_x"] = pa.array(
            gt.tracks[..., 0].ravel(), mask=mask | np.isnan(gt.tracks[..., 0].ravel())
        )
        columns["gt_y"] = pa.array(
            gt.tracks[..., 1].ravel(), mask=mask | np.isnan(gt.tracks[..., 1].ravel())
        )
        columns["gt_visible"] = pa.array(gt.visible.ravel(), mask=mask)
    return pa.table(columns)


def _save_images(shard_dir: Path, cid: str, clip: np.ndarray) -> None:
    import cv2

    folder = shard_dir / "images" / cid
    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / "initial.png"), cv2.cvtColor(clip[0], cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(folder / "goal.png"), cv2.cvtColor(clip[-1], cv2.COLOR_RGB2BGR))


def _clip_row(job: TrackJob, video: VideoItem, cid: str, window: ClipWindow) -> dict:
    return {
        "clip_id": cid,
        "source": job.source if np.isfinite(video.to_s) else Path(video.path).name,
        "episode": video.episode,
        "camera": job.camera,
        "start_frame": window.start,
        "end_frame": window.stop - 1,
        "start_time": window.start / video.fps,
        "end_time": (window.stop - 1) / video.fps,
        "frames": window.frames,
        "fps": video.fps,
        "width": video.width,
        "height": video.height,
    }


def _track_clip(job, trackers, video, window, frames, gt_source, shard_dir) -> tuple:
    """Track one clip with every backend; returns its clip row, track tables, metric rows."""
    cid = clip_id(video.episode, window)
    clip = frames[window.start : window.stop]
    seed = int(hashlib.sha256(cid.encode()).hexdigest()[:8], 16)
    queries = query_grid(
        video.width, video.height, job.cfg.grid, job.cfg.margin, job.cfg.jitter, seed
    )
    gt = gt_source.clip(window, queries) if gt_source else None
    tables, metric_rows = [], []
    for tracker in trackers:
        start = time.perf_counter()
        tracks, visible = tracker.track(clip, queries)
        seconds = time.perf_counter() - start
        tables.append(_track_rows(cid, tracker.name, tracks, visible, gt))
        row = {"clip_id": cid, "backend": tracker.name, "seconds": seconds}
        row["frames_per_second"] = window.frames / max(seconds, 1e-9)
        if gt is not None:
            metrics = tapvid_metrics(
                tracks, visible, gt.tracks, gt.visible, video.width, video.height, gt.query_valid
            )
            row |= metrics.to_row()
            row["gt_visible_fraction"] = float(gt.visible[gt.query_valid, 1:].mean())
        metric_rows.append(row)
    _save_images(shard_dir, cid, clip)
    return _clip_row(job, video, cid, window), tables, metric_rows


def run_track_shard(job: TrackJob, shard: Shard, shard_dir: Path) -> dict:
    """Shard worker: every clip of the shard's videos, written into ``shard_dir``."""
    trackers = [make_tracker(name) for name in job.cfg.backends]
    clip_rows, tables, metric_rows, without_clip = [], [], [], []
    view = open_dataset(job.source) if job.ground_truth else None
    for episode in shard.items:
        video = job.videos[episode]
        windows = cut_clips(video.frames, video.fps, job.cfg.clips)
        if not windows:
            without_clip.append(episode)
            continue
        frames = _read_video(job, video)
        gt_source = _GroundTruth(job, view, episode, video.width, video.height) if view else None
        try:
            for window in windows:
                row, clip_tables, rows = _track_clip(
                    job, trackers, video, window, frames, gt_source, shard_dir
                )
                clip_rows.append(row)
                tables += clip_tables
                metric_rows += rows
        finally:
            if gt_source:
                gt_source.close()
    if clip_rows:
        pq.write_table(pa.Table.from_pylist(clip_rows), shard_dir / "clips.parquet")
        pq.write_table(pa.concat_tables(tables), shard_dir / "tracks.parquet")
        pq.write_table(pa.Table.from_pylist(metric_rows), shard_dir / "metrics.parquet")
    return {"clips": len(clip_rows), "videos_without_clip": without_clip}


# --- merge and card ---------------------------------------------------------------------


def _concat(paths: list[Path]) -> pa.Table | None:
    tables = [pq.read_table(p) for p in paths if p.exists()]
    return pa.concat_tables(tables, promote_options="default") if tables else None


def summarize(metrics: pa.Table | None) -> dict[str, dict]:
    """Per backend: TAP-Vid metrics averaged over clips (with ground truth) and speed."""
    if metrics is None:
        return {}
    rows = metrics.to_pylist()
    out = {}
    for backend in dict.fromkeys(r["backend"] for r in rows):
        mine = [r for r in rows if r["backend"] == backend]
        entry = {
            "clips": len(mine),
            "frames_per_second": sum(r["frames_per_second"] for r in mine) / len(mine),
        }
        if mine[0].get("average_jaccard") is not None:
            per_clip = [
                TrackMetrics(
                    r["average_jaccard"],
                    r["delta_avg"],
                    r["occlusion_accuracy"],
                    {d: r[f"jaccard_{d}"] for d in (1, 2, 4, 8, 16)},
                    {d: r[f"delta_{d}"] for d in (1, 2, 4, 8, 16)},
                    r["evaluated_points"],
                    r["visible_points"],
                )  # fmt: skip
                for r in mine
            ]
            entry |= mean_metrics(per_clip).to_row()
        out[backend] = entry
    return out


class _Merge:
    """Picklable merge step holding what the card needs."""

    def __init__(self, cfg: TrackConfig, job: TrackJob, fingerprint_: dict):
        self.cfg, self.job, self.fingerprint = cfg, job, fingerprint_

    def __call__(self, done: list[tuple[Shard, Path, dict]], tmp: Path) -> None:
        tmp.mkdir(parents=True)
        (tmp / "tracks").mkdir()
        (tmp / "images").mkdir()
        for shard, shard_dir, _ in done:
            if (shard_dir / "tracks.parquet").exists():
                shutil.copyfile(
                    shard_dir / "tracks.parquet", tmp / "tracks" / f"{shard.id}.parquet"
                )
            if (shard_dir / "images").is_dir():
                shutil.copytree(shard_dir / "images", tmp / "images", dirs_exist_ok=True)
        clips = _concat([d / "clips.parquet" for _, d, _ in done])
        metrics = _concat([d / "metrics.parquet" for _, d, _ in done])
        pq.write_table(clips, tmp / "clips.parquet")
        pq.write_table(metrics, tmp / "metrics.parquet")
        summary = {
            "source": self.job.source,
            "camera": self.job.camera,
            "videos": len(self.job.videos),
            "clips": clips.num_rows,
            "videos_without_clip": sorted(e for _, _, s in done for e in s["videos_without_clip"]),
            "ground_truth": self.job.ground_truth,
            "metrics": summarize(metrics),
        }
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
        (tmp / "README.md").write_text(track_card(self.cfg, self.job, summary, self.fingerprint))


def _metrics_table(metrics: dict[str, dict]) -> list[str]:
    lines = [
        "| backend | clips | AJ | δ_avg | OA | J@1 | J@4 | J@16 | frames/s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in metrics.items():
        if "average_jaccard" not in m:
            lines.append(
                f"| {name} | {m['clips']} | – | – | – | – | – | – | {m['frames_per_second']:.0f} |"
            )
            continue
        lines.append(
            f"| {name} | {m['clips']} | {m['average_jaccard']:.3f} | {m['delta_avg']:.3f} | "
            f"{m['occlusion_accuracy']:.3f} | {m['jaccard_1']:.3f} | {m['jaccard_4']:.3f} | "
            f"{m['jaccard_16']:.3f} | {m['frames_per_second']:.0f} |"
        )
    return lines


def track_card(cfg: TrackConfig, job: TrackJob, summary: dict, fingerprint_: dict) -> str:
    """The output folder's card: what it holds, the metrics table, conventions, provenance."""
    without = summary["videos_without_clip"]
    lines = [
        f"# Point tracks of {Path(job.source).name} ({job.camera})",
        "",
        f"{summary['clips']} clips from {summary['videos']} videos "
        f"({cfg.clips.clip_seconds} s clips, stride {cfg.clips.stride_seconds or cfg.clips.clip_seconds} s, "
        f"min {cfg.clips.min_seconds} s); {len(without)} videos shorter than --min-seconds gave no clip"
        + (f" (episodes {without})." if without else "."),
        f"Queries: a {job.cfg.grid}x{job.cfg.grid} grid on each clip's first frame"
        + (f", jittered by {job.cfg.jitter} of a cell." if job.cfg.jitter else "."),
        "",
        "## Accuracy against simulator ground truth (TAP-Vid, query-first, mean over clips)"
        if job.ground_truth
        else "## Trackers (no ground truth: the source has no saved simulator states)",
        "",
        *_metrics_table(summary["metrics"]),
        "",
        "## Conventions",
        "",
        "- Pixels: (x, y), x right, y down, (0, 0) the top-left corner of the top-left pixel, "
        "at the clip's native resolution; `frame` counts from the clip's first frame "
        "(`clips.start_frame` + frame is the frame of the video).",
        "- TAP-Vid metrics at 256x256 (coordinates scaled), thresholds 1, 2, 4, 8, 16 px; "
        "queries on frame 0, evaluated on frames 1..T-1.",
        "- Ground truth: each query pixel back-projected with the rendered depth, attached to the "
        "body under it, projected on every frame; occluded when behind the camera, outside "
        "the image, rendered depth (max of the 4 surrounding pixels) < 0.99 x the point's depth, "
        "or none of those pixels shows its body.",
        "- `images/<clip_id>/initial.png` and `goal.png`: the clip's first and last frame.",
        "",
        "## Provenance",
        "",
        f"- command: `{command_line('track', cfg)}`",
        f"- input: {fingerprint_['source']}",
        f"- parameters: `{json.dumps({k: v for k, v in fingerprint_.items() if k != 'source'}, default=str)}`",
        f"- versions: {json.dumps(tool_versions())}",
        f"- written: {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}",
    ]
    return "\n".join(lines) + "\n"


@guarded
def track(
    cfg: TrackConfig, on_shard: Callable[[Shard, dict, bool], None] | None = None
) -> TrackReport:
    """Plan, run every shard and merge into ``cfg.out`` (see the module docstring)."""
    job = plan_track(cfg)
    shard_size = cfg.shard_size or default_shard_size(len(job.videos))
    fingerprint_ = job_fingerprint(cfg, job, shard_size)
    shards = plan_shards(sorted(job.videos), shard_size)
    check_track_memory(cfg, job, shards)
    summaries = run_sharded(
        Path(cfg.out),
        fingerprint_,
        shards,
        run_track_shard,
        job,
        _Merge(cfg, job, fingerprint_),
        executor=cfg.executor,
        resume=cfg.resume,
        on_shard=on_shard,
        noun="episodes",
        inputs=[Path(cfg.source)],
    )
    summary = json.loads((Path(cfg.out) / "summary.json").read_text(encoding="utf-8"))
    return TrackReport(
        out=Path(cfg.out),
        videos=summary["videos"],
        clips=summary["clips"],
        videos_without_clip=summary["videos_without_clip"],
        metrics=summary["metrics"],
        skipped=not summaries,
    )


def write_track_features(
    source: Path, tracks_dir: Path, out: Path, backend: str, executor: ExecutorConfig, **kwargs
):
    """``--as-features``: a copy of the LeRobot dataset ``source`` with per-frame
    ``observation.tracks.<camera>`` (2N: x, y per point) and ``observation.tracks_visible.
    <camera>`` (N) from ``backend``'s tracks in ``tracks_dir``, through augment's feature
    path (see ``pipelines.sources.tracks``)."""
    from demoforge.pipelines.augment import AugmentConfig, augment

    check_as_features(source, tracks_dir, out)
    clips = pq.read_table(Path(tracks_dir) / "clips.parquet", columns=["camera"])
    cameras = sorted(set(clips["camera"].to_pylist()))
    if len(cameras) != 1:
        raise TrackError(f"{tracks_dir}: clips of cameras {cameras}: expected one")
    options = {"tracks": str(tracks_dir), "camera": cameras[0], "backend": backend}
    cfg = AugmentConfig(
        source=Path(source),
        out=Path(out),
        feature_source="tracks",
        feature_options=options,
        executor=executor,
    )
    return augment(cfg, **kwargs)
