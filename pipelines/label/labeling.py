"""Labeling videos with an inverse-dynamics model on the shard executor (``label``): each
frame transition of each video gets the IDM's predicted action, written as a LeRobot dataset."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from demoforge.cache import BoundedCache
from demoforge.data_cards.card import FeatureDoc, ProvenanceStep, command_line, read_card_meta
from demoforge.errors import VideoDecodeError
from demoforge.options import (
    EPISODE_LIST,
    input_path,
    option,
    options_fingerprint,
    output_path,
    render_episode_spec,
)
from demoforge.pipelines.cards import write_card
from demoforge.pipelines.label.action_free import GROUND_TRUTH, LabelError, read_ground_truth
from demoforge.pipelines.machinery.dataset_io import (
    DatasetView,
    dataset_fingerprint,
    open_dataset,
)
from demoforge.pipelines.machinery.guard import guarded
from demoforge.pipelines.machinery.memory import check_memory, max_memory_option
from demoforge.pipelines.machinery.shards import (
    ExecutorConfig,
    Shard,
    plan_shards,
    resume_option,
    run_sharded,
    shard_size_option,
)
from demoforge.pipelines.sources.labels import ACTION_STD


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
    idm_digest: str = ""  # the model's content digest (``_model_digest``), taken once per run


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
    from demoforge.labelers.idm import load_idm

    key = (job.idm, job.idm_digest, job.device)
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
    from demoforge.pipelines.idm import episode_frames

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
    from demoforge.labelers.idm import VideoTooShortError, label_video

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
    from demoforge.data_cards.card import CardMeta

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
    from demoforge.pipelines.augment import AugmentConfig, augment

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
    from demoforge.pipelines.machinery.dataset_io import write_dataset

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
        raise LabelError(
            f"{source}: --annotated episodes {render_episode_spec(missing)} do not exist"
        )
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
    from demoforge.labelers.idm import load_idm
    from demoforge.labelers.idm.model import resolve_device

    device = str(resolve_device(cfg.device))
    executor = cfg.executor
    if device.startswith("cuda") and executor.kind == "ray":  # one GPU per shard
        executor = replace(executor, gpus_per_shard=1.0)
    cfg = replace(cfg, device=device, executor=executor)
    loaded = load_idm(Path(cfg.idm))  # validates the folder before any shard runs
    job, items, source_fp = _plan_source(cfg, loaded)
    job = replace(job, idm_digest=_model_digest(cfg.idm))
    check_label_memory(cfg, loaded.cfg, job, items)
    shards = plan_shards(items, cfg.shard_size)
    if on_plan:
        on_plan(len(shards))
    fp = {
        "source": source_fp,
        "idm": job.idm_digest,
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
