"""The Label pipeline: action-free copies of datasets (``make_action_free``), labeling videos
with an inverse-dynamics model on the shard executor (``label``), and scoring labels against
the true actions and by re-executing them in the simulator (``score_labels``).

An action-free dataset is a copy without the ``action`` column (videos copied, not re-encoded)
with the true actions kept aside, for scoring only, in ``ground_truth/actions.parquet``:
one row per frame, columns ``episode_index``, ``frame_index``, ``action`` (list of float32),
action names in the schema metadata key ``action_names`` (JSON).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from data_cards.card import FeatureDoc, ProvenanceStep, command_line, read_card_meta
from demoforge.cache import BoundedCache
from demoforge.errors import DemoforgeError, OptionError, VideoDecodeError
from demoforge.options import (
    EPISODE_LIST,
    EPISODES,
    input_path,
    option,
    options_fingerprint,
    output_path,
    render_episode_spec,
)
from pipelines.cards import write_card
from pipelines.machinery.atomic import atomic_output_dir
from pipelines.machinery.dataset_io import (
    DatasetError,
    DatasetView,
    dataset_fingerprint,
    episode_meta_files,
    load_lerobot,
    open_dataset,
    read_video_frames,
)
from pipelines.machinery.guard import guard_paths, guarded
from pipelines.machinery.memory import check_memory, max_memory_option
from pipelines.machinery.shards import (
    ExecutorConfig,
    Shard,
    plan_shards,
    resume_option,
    run_sharded,
    shard_size_option,
)
from pipelines.sources.labels import ACTION_STD

GROUND_TRUTH = Path("ground_truth") / "actions.parquet"


class LabelError(DemoforgeError, ValueError):
    """Label input that cannot be used: wrong camera, missing files, mismatched actions."""


# --- action-free copies -----------------------------------------------------------------


def episode_digests(view: DatasetView, episodes: list[int]) -> dict[int, str]:
    """A content digest of each episode that an action-free dataset and a labeled copy of it
    share: its ``observation.state`` values, else its first camera's decoded frames."""
    digests = {}
    for e in episodes:
        h = hashlib.blake2b(digest_size=16)
        if "observation.state" in view.features:
            h.update(np.ascontiguousarray(view.column(e, "observation.state"), np.float32).data)
        elif view.video_keys:
            path, start, stop = view.episode(e).videos[sorted(view.video_keys)[0]]
            h.update(read_video_frames(path, start, stop, episode=e).data)
        else:
            continue
        digests[e] = h.hexdigest()
    return digests


def write_ground_truth(path: Path, view: DatasetView, names: list[str]) -> int:
    """Write every episode's true actions to ``path`` (see the module docstring), bound to
    their episodes by ``episode_digests``; returns rows."""
    tables = []
    for ep in view.episodes:
        rows = view.frames(ep.index, ["episode_index", "frame_index", "action"])
        tables.append(rows)
    table = pa.concat_tables(tables)
    digests = episode_digests(view, [ep.index for ep in view.episodes])
    table = table.replace_schema_metadata(
        {"action_names": json.dumps(names), "episode_digests": json.dumps(digests)}
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    return table.num_rows


def ground_truth_paths(path: Path) -> list[Path]:
    """What a ground truth reads: the path and, for a dataset's ``ground_truth/actions.parquet``,
    that dataset (an output inside it is refused too)."""
    path = Path(path)
    return [path, path.parent.parent] if path.parts[-2:] == GROUND_TRUTH.parts else [path]


def read_ground_truth(path: Path) -> tuple[dict[int, np.ndarray], list[str]]:
    """``{episode: (T, A) float64 true actions in frame order}`` and the action names.

    ``path`` is an ``actions.parquet`` file or a dataset folder holding ``ground_truth/``.
    """
    path = Path(path)
    if path.is_dir():
        path = path / GROUND_TRUTH
    if not path.exists():
        raise LabelError(f"{path}: ground-truth actions file is missing")
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise LabelError(f"{path}: cannot read ground-truth parquet: {exc}") from exc
    meta = table.schema.metadata or {}
    if b"action_names" not in meta or "action" not in table.column_names:
        raise LabelError(f"{path}: not a ground-truth actions file (no action / action_names)")
    names = json.loads(meta[b"action_names"])
    table = table.sort_by([("episode_index", "ascending"), ("frame_index", "ascending")])
    episodes = table["episode_index"].to_numpy()
    actions = np.asarray(table["action"].to_pylist(), dtype=np.float64)
    return {int(e): actions[episodes == e] for e in np.unique(episodes)}, names


def check_ground_truth_source(path: Path, view: DatasetView, episodes: list[int]) -> None:
    """Refuse ground truth of other episodes than ``view``'s (same lengths or not): the
    digests it was written with must be those of ``view``'s episodes. Ground truth written
    before digests existed is not checked."""
    path = Path(path) / GROUND_TRUTH if Path(path).is_dir() else Path(path)
    meta = pq.read_schema(path).metadata or {}
    if b"episode_digests" not in meta:
        return
    theirs = json.loads(meta[b"episode_digests"])
    mine = episode_digests(view, episodes)
    wrong = [e for e in episodes if e in mine and theirs.get(str(e)) != mine[e]]
    if wrong:
        what = "observation.state" if "observation.state" in view.features else "video frames"
        raise LabelError(
            f"{path}: the ground truth of episodes {wrong} belongs to other episodes than "
            f"those of {view.root} (their {what} differ); score against the ground truth of "
            "the dataset that was labeled"
        )


def _drop_episode_stats(root: Path, key: str) -> None:
    """Remove the per-episode ``stats/KEY/...`` columns lerobot copied for a removed feature."""
    for path in episode_meta_files(root):
        table = pq.read_table(path)
        drop = [c for c in table.column_names if c.startswith(f"stats/{key}/")]
        if drop:
            pq.write_table(table.drop_columns(drop), path)


def make_action_free(dataset: Path, out: Path, command: str | None = None) -> Path:
    """Write ``out``: a copy of ``dataset`` without its ``action`` column, through lerobot's
    ``dataset_tools.remove_feature`` (videos copied, not re-encoded), with ``extras/`` copied and
    the true actions in ``out/ground_truth/actions.parquet``. ``command``: the provenance
    command of the copy (default: this process's command line)."""
    with guard_paths([Path(out)], [Path(dataset)]):
        return _make_action_free(Path(dataset), Path(out), command)


def _make_action_free(dataset: Path, out: Path, command: str | None) -> Path:
    from lerobot.datasets.dataset_tools import remove_feature

    view = open_dataset(dataset)
    if "action" not in view.features:
        raise DatasetError(f"{dataset}: the dataset has no action column to remove")
    if not view.version.startswith("v3"):
        raise DatasetError(f"{dataset}: make_action_free reads v3.0 datasets")
    names = view.names("action")
    with atomic_output_dir(out) as tmp:
        remove_feature(load_lerobot(dataset), "action", output_dir=tmp, repo_id=f"local/{out.name}")
        _drop_episode_stats(tmp, "action")
        write_ground_truth(tmp / GROUND_TRUTH, view, names)
        if view.extras_dir.is_dir():
            shutil.copytree(view.extras_dir, tmp / "extras")
        meta = read_card_meta(dataset)
        if meta is not None:
            meta.feature_docs.pop("action", None)
            meta.title = f"{meta.title} (action-free)"
            meta.limitations.append(
                "Action-free copy: `action` removed; the true actions are kept in "
                "`ground_truth/actions.parquet` for scoring labels only."
            )
            meta.provenance.append(
                ProvenanceStep(
                    step="action-free",
                    command=command or command_line(),
                    parameters={"removed": ["action"], "ground_truth": str(GROUND_TRUTH)},
                    input_fingerprint=dataset_fingerprint(dataset),
                )
            )
        write_card(tmp, meta)
    return out


# --- labeling -----------------------------------------------------------------------------


@dataclass(frozen=True)
class LabelJob:
    """What every shard needs; picklable. ``videos``: the mp4 files of a folder source,
    sorted (item i is ``videos[i]``); empty for a dataset source."""

    source: str
    idm: str
    camera: str
    device: str = "cpu"
    videos: tuple[str, ...] = ()
    batch: int = 256
    threads: int = 0  # torch CPU threads in the worker; 0 keeps torch's default
    annotated: tuple[int, ...] = ()  # episodes that keep their recorded (ground-truth) actions


DEVICES = ("auto", "cpu", "cuda")
DEVICE_HELP = "auto (CUDA when present), cpu or cuda."


@dataclass
class LabelConfig:
    source: Path = input_path(
        help="Action-free LeRobot dataset, or a folder of .mp4 files.", positional=True
    )
    out: Path = output_path(
        help="Labeled dataset to write (v3.0; must not exist).", positional=True
    )
    idm: Path = input_path(help="Model folder written by idm train.")
    camera: str | None = option(None, "Source camera (must be the model's; default: it).")
    device: str = option("auto", DEVICE_HELP, choices=lambda: DEVICES, execution=True)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    resume: bool = resume_option()
    shard_size: int = shard_size_option(4, "Episodes per shard.")
    threads: int = option(
        0, "torch CPU threads per worker (0: torch's default).", minimum=0, execution=True
    )
    # the annotated part of a UniPi-style mix of annotated + labeled data
    annotated: list[int] = option(
        default_factory=list,
        help="Episodes that keep their recorded actions (from SOURCE's ground_truth/) instead "
        "of labels, e.g. 0-17: annotated + labeled data for training a policy.",
        codec=EPISODE_LIST,
    )
    max_memory: int | None = max_memory_option()  # bytes; default: half of the machine's RAM


_MODELS: BoundedCache[tuple[str, str], object] = BoundedCache(2)  # by weights digest, device


def _model(job: LabelJob):
    from labelers.idm import load_idm

    key = (_model_digest(job.idm), job.device)
    return _MODELS.get(key, lambda: load_idm(Path(job.idm), job.device))


def read_mp4(path: Path) -> tuple[np.ndarray, float]:
    """All frames (T, H, W, 3) uint8 RGB of a video file and its frame rate (Hz)."""
    import av

    frames: list[np.ndarray] = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            fps = float(stream.average_rate or 0) or 20.0
            frames.extend(f.to_ndarray(format="rgb24") for f in container.decode(stream))
    except (av.error.FFmpegError, IndexError) as exc:
        reason = "no video stream" if isinstance(exc, IndexError) else exc.strerror or exc
        raise VideoDecodeError(
            f"cannot decode the video ({reason})", file=path, frame=len(frames)
        ) from exc
    if not frames:
        raise LabelError(f"{path}: video has no frames")
    return np.stack(frames), fps


def _item_frames(job: LabelJob, view: DatasetView | None, item: int) -> np.ndarray:
    if job.videos:
        return read_mp4(Path(job.source) / job.videos[item])[0]
    from pipelines.idm import episode_frames

    return episode_frames(view, item, job.camera, _model(job).cfg.image_size)


def _checked_state_view(job: LabelJob, view: DatasetView | None) -> DatasetView | None:
    """``view`` when the model is a ``--with-state`` one (its ``observation.state`` names
    checked against the model's), None for a frames-only model."""
    cfg = _model(job).cfg
    if not cfg.state_dim:
        return None
    if view is None or "observation.state" not in view.features:
        raise LabelError(f"{job.source}: the model {job.idm} needs observation.state; none here")
    names = view.names("observation.state")
    if names != cfg.state_names:
        raise LabelError(
            f"{job.source}: observation.state names {names} differ from the model's {cfg.state_names}"
        )
    return view


def label_shard(job: LabelJob, shard: Shard, shard_dir: Path) -> dict:
    """Label every episode (or video) of ``shard``: ``item_XXXXXX.npz`` with ``action`` and
    ``std`` (T, A) float32 in action units."""
    from labelers.idm import VideoTooShortError, label_video

    if job.threads:
        import torch

        torch.set_num_threads(job.threads)
    loaded = _model(job)
    view = None if job.videos else open_dataset(job.source)
    state_view = _checked_state_view(job, view)
    frames_total = 0
    truth = read_ground_truth(Path(job.source))[0] if set(shard.items) & set(job.annotated) else {}
    for item in shard.items:
        if item in job.annotated:
            actions = truth[item].astype(np.float32)
            np.savez(shard_dir / f"item_{item:06d}.npz", action=actions, std=0 * actions)
            frames_total += len(actions)
            continue
        frames = _item_frames(job, view, item)
        what = job.videos[item] if job.videos else f"episode {item}"
        states = state_view.column(item, "observation.state") if state_view else None
        try:
            mean, std = label_video(
                loaded.models, loaded.cfg, frames, states, job.device, job.batch
            )
        except VideoTooShortError as exc:
            raise LabelError(f"{job.source}: {what}: {exc}") from exc
        np.savez(shard_dir / f"item_{item:06d}.npz", action=mean, std=std)
        frames_total += len(frames)
    return {"items": list(shard.items), "frames": frames_total}


def _predictions(done: list[tuple[Shard, Path, dict]]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for shard, folder, _ in done:
        for item in shard.items:
            with np.load(folder / f"item_{item:06d}.npz") as npz:
                out[item] = (npz["action"], npz["std"])
    return out


def _label_features(names: list[str], ensemble: int) -> dict[str, dict]:
    spec = {"dtype": "float32", "shape": (len(names),), "names": list(names)}
    features = {"action": spec}
    if ensemble > 1:
        features[ACTION_STD] = {**spec, "names": [f"{n}_std" for n in names]}
    return features


def _label_card(root: Path, cfg: LabelConfig, loaded, source_fp: str, frames: int) -> None:
    meta = read_card_meta(cfg.source) if (Path(cfg.source) / "meta").is_dir() else None
    from data_cards.card import CardMeta

    meta = meta or CardMeta(title=f"{Path(cfg.source).name} (IDM-labeled)", description="")
    val = loaded.metrics.get("ensemble", {})
    meta.title = meta.title.replace(" (action-free)", "") + " (IDM-labeled)"
    meta.feature_docs["action"] = FeatureDoc(
        "as the training dataset's action",
        f"predicted by the inverse-dynamics model {cfg.idm} from frames (t, t+"
        f"{loaded.cfg.frame_gap}) of camera {loaded.cfg.camera}; the last frame repeats the "
        "previous transition's prediction",
    )
    if loaded.cfg.ensemble > 1:
        meta.feature_docs[ACTION_STD] = FeatureDoc(
            "as action", f"spread (std) of the {loaded.cfg.ensemble} ensemble members' predictions"
        )
    meta.limitations.append(
        "`action` is a model's label, not a recorded command; see the IDM's validation "
        "metrics in the provenance."
        + (
            f" Episodes {render_episode_spec(sorted(cfg.annotated))} are annotated: they keep their recorded actions."
            if cfg.annotated
            else ""
        )
    )
    figures = {
        "idm validation r2": {
            k: round(v, 4) for k, v in (val.get("r2") or {}).items() if v is not None
        },
        "idm validation mse": round(val.get("mse_mean", float("nan")), 6),
        "idm validation gripper accuracy": round(val.get("gripper_accuracy", float("nan")), 4),
        "labeled frames": frames,
    }
    meta.provenance.append(
        ProvenanceStep(
            step="label",
            command=command_line(),
            parameters={
                "idm": str(cfg.idm),
                "camera": loaded.cfg.camera,
                "frame_gap": loaded.cfg.frame_gap,
                "image_size": loaded.cfg.image_size,
                "ensemble": loaded.cfg.ensemble,
                "combine": "mean of every window covering a transition, then over members",
                "annotated": sorted(cfg.annotated),
            },
            input_fingerprint=source_fp,
            figures=figures,
        )
    )
    write_card(root, meta)


def _merge_dataset(cfg: LabelConfig, loaded, source_fp: str, done, tmp: Path) -> None:
    """The source dataset plus ``action`` (and ``action.std``), written through augment's
    feature path (videos copied, stats by lerobot's functions, extras kept), then the card."""
    from pipelines.augment import AugmentConfig, augment

    predictions = {
        str(item): str(folder / f"item_{item:06d}.npz")
        for shard, folder, _ in done
        for item in shard.items
    }
    options = {
        "predictions": predictions,
        "names": list(loaded.cfg.action_names),
        "ensemble": loaded.cfg.ensemble,
    }
    report = augment(
        AugmentConfig(
            source=Path(cfg.source), out=tmp, feature_source="labels", feature_options=options
        )
    )
    frames = sum(r["frames"] for r in report.records)
    _label_card(tmp, cfg, loaded, source_fp, frames)


def _merge_videos(cfg: LabelConfig, job: LabelJob, loaded, done, tmp: Path) -> None:
    """A new dataset from a folder of mp4 files: one episode per file (re-encoded by lerobot's
    writer: a plain video file has no LeRobot layout to copy into)."""
    from pipelines.machinery.dataset_io import write_dataset

    preds = _predictions(done)
    specs = _label_features(loaded.cfg.action_names, loaded.cfg.ensemble)
    first, fps = read_mp4(Path(cfg.source) / job.videos[0])
    key = f"observation.images.{loaded.cfg.camera}"
    features = {
        **specs,
        key: {"dtype": "video", "shape": first.shape[1:], "names": ["height", "width", "channels"]},
    }

    def episodes():
        for item, name in enumerate(job.videos):
            frames = read_mp4(Path(cfg.source) / name)[0]
            action, std = preds[item]
            rows = []
            for t in range(len(frames)):
                row = {key: frames[t], "action": action[t]}
                if ACTION_STD in specs:
                    row[ACTION_STD] = std[t]
                rows.append(row)
            yield rows, f"video {name}"

    write_dataset(tmp, fps=round(fps), features=features, robot_type="unknown", episodes=episodes())
    _label_card(
        tmp,
        cfg,
        loaded,
        f"{Path(cfg.source).name} ({len(job.videos)} mp4 files)",
        sum(len(p[0]) for p in preds.values()),
    )


def _model_digest(folder: Path) -> str:
    import hashlib

    digest = hashlib.sha256()
    for name in ("config.json", "model.safetensors"):
        path = Path(folder) / name
        digest.update(path.read_bytes() if path.exists() else b"")
    return digest.hexdigest()[:16]


def _plan_source(cfg: LabelConfig, loaded) -> tuple[LabelJob, list[int], str]:
    """The job, the items to label and the source fingerprint; errors for unusable input."""
    source = Path(cfg.source)
    model_camera = loaded.cfg.camera
    camera = cfg.camera or model_camera
    if camera != model_camera:
        raise LabelError(
            f"{cfg.idm}: the model was trained on camera {model_camera!r}, not {camera!r}"
        )
    if (source / "meta" / "info.json").exists():
        view = open_dataset(source)
        if "action" in view.features:
            raise LabelError(
                f"{source}: the dataset has an action column already; label an action-free "
                "copy (collect --action-free, or pipelines.label.make_action_free)"
            )
        cameras = [k.removeprefix("observation.images.") for k in view.video_keys]
        if camera not in cameras:
            raise LabelError(
                f"{source}: no camera {camera!r} (the model {cfg.idm} was trained on it); "
                f"the dataset has {cameras}"
            )
        episodes = [e.index for e in view.episodes]
        _check_annotated(cfg, source, episodes)
        job = LabelJob(
            str(source),
            str(cfg.idm),
            camera,
            cfg.device,
            threads=cfg.threads,
            annotated=tuple(cfg.annotated),
        )
        return job, episodes, dataset_fingerprint(source)
    if cfg.annotated:
        raise LabelError(f"{source}: --annotated needs a dataset source with ground_truth/")
    videos = tuple(sorted(p.name for p in source.glob("*.mp4"))) if source.is_dir() else ()
    if not videos:
        raise LabelError(f"{source}: neither a LeRobot dataset nor a folder of .mp4 files")
    sizes = {name: (source / name).stat().st_size for name in videos}
    job = LabelJob(str(source), str(cfg.idm), camera, cfg.device, videos, threads=cfg.threads)
    return job, list(range(len(videos))), json.dumps(sizes, sort_keys=True)


def _video_sizes(job: LabelJob, items: list[int]) -> list[tuple[str, int, int, int]]:
    """``(what, frames, height, width)`` of every item to label, from metadata (no decoding)."""
    import av

    if not job.videos:
        view = open_dataset(job.source)
        h, w = view.features[f"observation.images.{job.camera}"]["shape"][:2]
        lengths = {e.index: e.length for e in view.episodes}
        return [(f"episode {i}", lengths[i], h, w) for i in items if i not in job.annotated]
    sizes = []
    for i in items:
        path = Path(job.source) / job.videos[i]
        try:
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                context = stream.codec_context
                sizes.append((str(path), int(stream.frames), context.height, context.width))
        except (av.FFmpegError, IndexError) as exc:
            reason = "no video stream" if isinstance(exc, IndexError) else exc.strerror or exc
            raise VideoDecodeError(f"cannot read the video ({reason})", file=path) from exc
    return sizes


def check_label_memory(cfg: LabelConfig, model, job: LabelJob, items: list[int]) -> None:
    """Before any shard: the IDM's image is no larger than the video, and one worker's peak
    (an item's frames, resized, as float32, and one batch through the convolutions) times the
    workers fits the memory budget."""
    sizes = _video_sizes(job, items)
    if not sizes:
        return
    what, frames, h, w = max(sizes, key=lambda s: s[1] * s[2] * s[3])
    if model.image_size > max(h, w):
        raise LabelError(
            f"{cfg.idm}: the IDM's image_size {model.image_size} is larger than the video "
            f"({w}x{h}, {what}): the model cannot have been trained on this camera"
        )
    pixels, batch = model.image_size**2, min(job.batch, max(frames - 1, 1))
    peak = frames * h * w * 3 + frames * pixels * 15 + batch * pixels * (24 + 12 * model.channels)
    workers = min(cfg.executor.workers, -(-len(items) // cfg.shard_size))
    check_memory(
        peak * workers,
        f"label: {workers} worker(s), each with {what} ({frames} frames of {w}x{h}) at the "
        f"IDM's {model.image_size}x{model.image_size} x {model.channels} channels",
        "--workers (or label with a smaller IDM)",
        cfg.max_memory,
    )


def _check_annotated(cfg: LabelConfig, source: Path, episodes: list[int]) -> None:
    """The annotated episodes exist and have ground-truth actions of their length."""
    if not cfg.annotated:
        return
    missing = sorted(set(cfg.annotated) - set(episodes))
    if missing:
        raise LabelError(f"{source}: --annotated episodes {missing} do not exist")
    truth, _ = read_ground_truth(source)
    lacking = sorted(set(cfg.annotated) - set(truth))
    if lacking:
        raise LabelError(f"{source / GROUND_TRUTH}: no actions of annotated episodes {lacking}")


@guarded
def label(
    cfg: LabelConfig,
    on_shard: Callable[[Shard, dict, bool], None] | None = None,
    on_plan: Callable[[int], None] | None = None,
) -> list[dict]:
    """Label every episode (or mp4 file) of ``cfg.source`` into the dataset ``cfg.out``,
    sharded by episode on ``cfg.executor``; returns the shard summaries. ``on_plan`` gets the
    number of shards before any runs."""
    from labelers.idm import load_idm
    from labelers.idm.model import resolve_device

    device = str(resolve_device(cfg.device))
    executor = cfg.executor
    if device.startswith("cuda") and executor.kind == "ray":  # one GPU per shard
        executor = replace(executor, gpus_per_shard=1.0)
    cfg = replace(cfg, device=device, executor=executor)
    loaded = load_idm(Path(cfg.idm))  # validates the folder before any shard runs
    job, items, source_fp = _plan_source(cfg, loaded)
    check_label_memory(cfg, loaded.cfg, job, items)
    shards = plan_shards(items, cfg.shard_size)
    if on_plan:
        on_plan(len(shards))
    fp = {
        "source": source_fp,
        "idm": _model_digest(cfg.idm),
        "camera": job.camera,
        "kind": "label",
        **options_fingerprint(cfg),
        "annotated": sorted(cfg.annotated),
    }

    def merge(done, tmp: Path) -> None:
        if job.videos:
            _merge_videos(cfg, job, loaded, done, tmp)
        else:
            _merge_dataset(cfg, loaded, source_fp, done, tmp)

    return run_sharded(
        Path(cfg.out),
        fp,
        shards,
        label_shard,
        job,
        merge,
        executor=cfg.executor,
        resume=cfg.resume,
        on_shard=on_shard,
        noun="episodes",
        inputs=[Path(cfg.source), Path(cfg.idm)],
    )


# --- scoring ------------------------------------------------------------------------------


_SIM_ENVS: BoundedCache = BoundedCache(2, on_evict=lambda env: env.close())  # by env config


def reexecute(args: tuple) -> dict:
    """Worker: execute ``actions`` (T, A) open-loop from an episode's saved state; returns
    success (the task criterion at the last frame), eef positions (T, 3) m, final openness."""
    from evaluators.policies.replay import RecordedEpisode, ReplayPolicy

    env_cfg, model_xml, initial_state, actions = args
    recorded = RecordedEpisode(
        "labels", 0, np.asarray(actions), np.asarray(initial_state)[None], model_xml
    )
    return execute_for(env_cfg, ReplayPolicy(recorded), len(actions))


def execute_for(env_cfg, policy, steps: int) -> dict:
    """Worker side: run ``policy`` (which resets the env to its episode's saved state) for
    exactly ``steps`` frames on this process's env of ``env_cfg``; returns success (the task
    criterion at the last frame), eef positions (steps, 3) m and the final openness."""
    from evaluators.rollout import run_episode
    from evaluators.sim_env import make_door_env

    env = _SIM_ENVS.get(env_cfg, lambda: make_door_env(env_cfg))
    rollout = run_episode(env, env_cfg, policy, 0, steps, settle_steps=steps + 1, keep_images=False)
    return {
        "success": rollout.success,
        "eef": rollout.proprio[:, :3].astype(np.float64),
        "final_openness": float(rollout.openness[-1]),
    }


@dataclass
class ScoreConfig:
    labeled: Path = input_path(help="Dataset written by label.", positional=True)
    ground_truth: Path = input_path(
        help="ground_truth/actions.parquet, or the action-free dataset.", parse=ground_truth_paths
    )
    out: Path | None = output_path(None, "Score folder (default: LABELED_score next to LABELED).")
    sim: bool = option(False, "Also execute labeled, true and zero actions in simulation.")
    workers: int = option(1, "Processes for --sim.", minimum=1, execution=True)
    bootstrap: int = option(1000, cli=False)
    seed: int = option(0, cli=False)
    episodes: list[int] | None = option(  # None: every labeled one
        None,
        "Episodes to score, e.g. 18-36 (default: all): leave out annotated or failed ones.",
        codec=EPISODES,
    )
    follow: bool = option(
        False,
        "With --sim: also execute each video with the IDM closed-loop (UniPi): at every step it "
        "sees the live frame and the video's next frame.",
    )
    follow_idm: Path | None = input_path(  # given: follow each video with it (implies follow)
        None, "IDM for --follow (default: the one the card says labeled LABELED).", flag="idm"
    )

    def __post_init__(self) -> None:
        if self.out is None:
            self.out = Path(self.labeled).with_name(f"{Path(self.labeled).name}_score")
        if (self.follow or self.follow_idm is not None) and not self.sim:
            raise OptionError("--follow executes videos in simulation: add --sim")

    def following(self) -> Path | None:
        """The IDM that follows each video, or None."""
        if self.follow_idm is not None or not self.follow:
            return self.follow_idm
        return labeling_idm(Path(self.labeled))


def labeling_idm(labeled: Path) -> Path:
    """The IDM folder that the card of ``labeled`` says labeled it."""
    meta = read_card_meta(labeled)
    steps = [p for p in (meta.provenance if meta else []) if p.step == "label"]
    if not steps or not steps[-1].parameters.get("idm"):
        raise OptionError(f"{labeled}: the card names no IDM that labeled it; pass --idm MODEL")
    return Path(steps[-1].parameters["idm"])


def bootstrap_intervals(
    per_episode: list[tuple[np.ndarray, np.ndarray]],
    figures: Callable[[np.ndarray, np.ndarray], dict[str, float | None]],
    draws: int,
    seed: int,
) -> dict[str, tuple[float, float] | None]:
    """95% percentile interval of each of ``figures(pred, true)`` (name -> value or None)
    over episodes resampled with replacement, every figure from the same draws;
    ``per_episode``: (pred (T, A), true (T, A)) pairs. All None for one episode."""
    rng = np.random.default_rng(seed)
    values: dict[str, list[float]] = {}
    for _ in range(draws if len(per_episode) >= 2 else 0):
        pick = rng.integers(len(per_episode), size=len(per_episode))
        pred = np.concatenate([per_episode[i][0] for i in pick])
        true = np.concatenate([per_episode[i][1] for i in pick])
        for name, value in figures(pred, true).items():
            values.setdefault(name, [])
            if value is not None:
                values[name].append(value)
    names = figures(*per_episode[0]).keys() if per_episode else []
    return {
        name: (float(np.percentile(v, 2.5)), float(np.percentile(v, 97.5)))
        if (v := values.get(name))
        else None
        for name in names
    }


def _paired_actions(view: DatasetView, gt: dict[int, np.ndarray], names: list[str], where: str):
    """``{episode: (pred, true)}``, both (T-1, A): every frame but the last, which has no
    next frame to label from."""
    if "action" not in view.features:
        raise LabelError(f"{view.root}: no action column: not a labeled dataset")
    labeled_names = view.names("action")
    if labeled_names != names:
        raise LabelError(
            f"{view.root}: action names {labeled_names} differ from the ground truth's {names} ({where})"
        )
    pairs = {}
    for ep in view.episodes:
        if ep.index not in gt:
            raise LabelError(f"{where}: no ground-truth actions for episode {ep.index}")
        pred, true = view.column(ep.index, "action"), gt[ep.index]
        if pred.shape != true.shape:
            raise LabelError(
                f"{where}: episode {ep.index}: labeled actions {pred.shape} but ground truth {true.shape}"
            )
        pairs[ep.index] = (pred[:-1], true[:-1])
    return pairs


def _sim_env_config(view: DatasetView):
    from evaluators.sim_env import DoorEnvConfig

    kwargs = view.dataset_meta.get("env_kwargs", {})
    return DoorEnvConfig(
        cameras=(),
        use_latch=bool(kwargs.get("use_latch", False)),
        control_freq=int(kwargs.get("control_freq", view.fps)),
    )


def _sim_scores(
    view: DatasetView, pairs: dict, gt: dict, workers: int, follow_idm: Path | None = None
) -> dict[int, dict]:
    """Per episode with saved states: labeled, true and zero actions executed open-loop from
    the initial state (and, with ``follow_idm``, the video followed by that IDM closed-loop);
    success and mean / final eef distance (m) to the original episode."""
    from extractors.scene import read_model_xml
    from pipelines.label.follow import follow_episode, follow_jobs

    if not view.extras_dir.is_dir():
        raise LabelError(f"{view.extras_dir}: --sim needs extras/ with the saved initial states")
    env_cfg = _sim_env_config(view)
    jobs, keys = [], []
    for e in pairs:
        extras = view.extras(e)
        xml = read_model_xml(extras.model_path)
        true = gt[e]
        for kind, actions in (
            ("labeled", view.column(e, "action")),
            ("true", true),
            ("zero", np.zeros_like(true)),
        ):
            jobs.append((env_cfg, xml, extras.states[0], np.asarray(actions, dtype=np.float64)))
            keys.append((e, kind))
    results = _run_sim_jobs(view, reexecute, jobs, keys, workers)
    kinds = ["labeled", "true", "zero"]
    if follow_idm is not None:
        follow_cfg = _follow_env_config(view, env_cfg, follow_idm)
        jobs = follow_jobs(view, list(pairs), follow_idm, follow_cfg)
        results |= _run_sim_jobs(
            view, follow_episode, jobs, [(e, "follow") for e in pairs], workers
        )
        kinds.append("follow")
    return _sim_rows(view, pairs, results, kinds)


def _follow_env_config(view: DatasetView, env_cfg, idm: Path):
    """``env_cfg`` rendering the IDM's camera at the dataset's video resolution."""
    from dataclasses import replace

    from labelers.idm import load_idm

    camera = load_idm(Path(idm)).cfg.camera
    size = int(view.features[f"observation.images.{camera}"]["shape"][0])
    return replace(env_cfg, cameras=(camera,), image_size=size)


def _run_sim_jobs(view: DatasetView, fn, jobs: list, keys: list, workers: int) -> dict:
    from pipelines.machinery.shards import LocalExecutor

    results = {}
    for i, result in LocalExecutor(workers).imap_unordered(fn, jobs):
        if isinstance(result, BaseException):
            raise LabelError(
                f"{view.root}: episode {keys[i][0]}: executing {keys[i][1]} actions failed: {result}"
            )
        results[keys[i]] = result
    return results


def _sim_rows(view: DatasetView, pairs: dict, results: dict, kinds: list[str]) -> dict[int, dict]:
    from pipelines.sources.handles import recorded_eef

    out = {}
    for e in pairs:
        original = recorded_eef(view, view.frames(e))
        if original is None:
            original = results[(e, "true")]["eef"]
        row = {}
        for kind in kinds:
            r = results[(e, kind)]
            n = min(len(r["eef"]), len(original))
            dist = np.linalg.norm(r["eef"][:n] - original[:n], axis=1)
            row[f"sim_success/{kind}"] = bool(r["success"])
            row[f"sim_eef_error_mean_m/{kind}"] = float(dist.mean())
            row[f"sim_eef_error_final_m/{kind}"] = float(dist[-1])
            row[f"sim_final_openness/{kind}"] = r["final_openness"]
        out[e] = row
    return out


def _sim_summary(sim: dict[int, dict]) -> dict:
    from evaluators.stats import wilson_interval

    n = len(sim)
    summary = {"episodes": n}
    kinds = [
        k
        for k in ("labeled", "true", "zero", "follow")
        if f"sim_success/{k}" in next(iter(sim.values()))
    ]
    for kind in kinds:
        wins = sum(row[f"sim_success/{kind}"] for row in sim.values())
        interval = wilson_interval(wins, n)
        summary[kind] = {
            "successes": wins,
            "success_rate": interval.estimate,
            "success_rate_wilson95": [interval.low, interval.high],
            "eef_error_mean_m": float(
                np.mean([r[f"sim_eef_error_mean_m/{kind}"] for r in sim.values()])
            ),
            "eef_error_final_m": float(
                np.mean([r[f"sim_eef_error_final_m/{kind}"] for r in sim.values()])
            ),
        }
    true_rate = summary["true"]["success_rate"]
    for kind in ("labeled", "follow"):
        if kind in summary:
            rate = summary[kind]["success_rate"]
            summary[f"{kind}_over_true"] = rate / true_rate if true_rate else None
    return summary


def _diagnostic_columns(diagnostics: dict) -> dict:
    """Flat per-episode columns of ``labelers.idm.metrics.label_diagnostics``."""
    row = {f"gripper_switch/{k}": v for k, v in diagnostics["gripper_switch"].items()}
    for phase, figures in diagnostics["phases"].items():
        row[f"{phase}/frames"] = figures["frames"]
        row[f"{phase}/arm_mse"] = figures["arm_mse"]
        row.update({f"{phase}/bias/{k}": v for k, v in figures["bias"].items()})
    return row


def _diagnostic_summary(rows: list[dict]) -> dict:
    """Means over episodes of the per-phase arm MSE and the gripper switch offset: where
    the labels go wrong (approach vs grasp; closing early or late)."""
    summary = {}
    for key in ("approach/arm_mse", "grasp/arm_mse", "gripper_switch/offset_frames"):
        values = [r[key] for r in rows if r.get(key) is not None]
        summary[key] = float(np.mean(values)) if values else None
    offsets = [r.get("gripper_switch/offset_frames") for r in rows]
    summary["gripper_never_closed_episodes"] = sum(
        r.get("gripper_switch/labeled") is None and r.get("gripper_switch/true") is not None
        for r in rows
    )
    summary["gripper_switch_abs_offset_max"] = max(
        (abs(o) for o in offsets if o is not None), default=None
    )
    return summary


@guarded
def score_labels(cfg: ScoreConfig) -> dict:
    """Score ``cfg.labeled`` against ``cfg.ground_truth`` (and in simulation with ``sim``);
    writes ``score.parquet`` (one row per episode; also as ``episodes.parquet`` so that
    ``demoforge query`` reads the folder as an eval run) and ``summary.json``."""
    from labelers.idm import action_metrics
    from labelers.idm.metrics import label_diagnostics

    view = open_dataset(cfg.labeled)
    gt, names = read_ground_truth(cfg.ground_truth)
    pairs = _paired_actions(view, gt, names, str(cfg.ground_truth))
    check_ground_truth_source(cfg.ground_truth, view, sorted(pairs))
    if cfg.episodes is not None:
        missing = sorted(set(cfg.episodes) - set(pairs))
        if missing:
            raise LabelError(f"{cfg.labeled}: no labeled episodes {missing} to score")
        pairs = {e: pairs[e] for e in sorted(set(cfg.episodes))}
    rows = []
    for e, (pred, true) in pairs.items():
        m = action_metrics(pred, true, names)
        row = {
            "episode": e,
            "frames": m["frames"],
            "r2_mean": m["r2_mean"],
            "mse_mean": m["mse_mean"],
        }
        row.update({f"r2/{k}": v for k, v in m["r2"].items()})
        row.update({f"mse/{k}": v for k, v in m["mse"].items()})
        row["gripper_accuracy"] = m["gripper_accuracy"]
        row.update(_diagnostic_columns(label_diagnostics(pred, true, names)))
        rows.append(row)
    pooled = action_metrics(
        np.concatenate([p for p, _ in pairs.values()]),
        np.concatenate([t for _, t in pairs.values()]),
        names,
    )

    def figures(pred: np.ndarray, true: np.ndarray) -> dict[str, float | None]:
        r2 = action_metrics(pred, true, names)["r2"]
        return {**{f"r2/{n}": r2[n] for n in names}, "mse_mean": float(((pred - true) ** 2).mean())}

    intervals = bootstrap_intervals(list(pairs.values()), figures, cfg.bootstrap, cfg.seed)
    summary = {
        "policy": "idm labels",
        "labeled": str(cfg.labeled),
        "ground_truth": str(cfg.ground_truth),
        "episodes": len(rows),
        "scored_frames": "every frame but each episode's last (no next frame to label from)",
        **{
            k: pooled[k]
            for k in ("r2", "mse", "r2_mean", "r2_min", "mse_mean", "gripper_accuracy", "frames")
        },
        "bootstrap95_over_episodes": intervals,
        "diagnostics": _diagnostic_summary(rows),
    }
    if cfg.sim:
        sim = _sim_scores(view, pairs, gt, cfg.workers, cfg.following())
        for row in rows:
            row.update(sim[row["episode"]])
        summary["sim"] = _sim_summary(sim)
    keys = list(dict.fromkeys(k for row in rows for k in row))  # episodes may lack a phase
    table = pa.table({k: [row.get(k) for row in rows] for k in keys})
    with atomic_output_dir(Path(cfg.out)) as tmp:
        tmp.mkdir(parents=True)
        pq.write_table(table, tmp / "score.parquet")
        pq.write_table(table, tmp / "episodes.parquet")
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    return summary
