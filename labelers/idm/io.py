"""An IDM folder: ``model.safetensors`` (every ensemble member, keys ``member{i}.{param}``),
``config.json`` (architecture, action names, camera, image size, frame gap, normalisation),
``metrics.json`` and ``train_log.jsonl``. Loading reads JSON and safetensors only: nothing in a
model folder is unpickled or run."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from demoforge.errors import DemoforgeError
from demoforge.labelers.idm.model import IDMConfig, InverseDynamicsModel

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
METRICS = "metrics.json"
TRAIN_LOG = "train_log.jsonl"


class IDMLoadError(DemoforgeError, ValueError):
    """A model folder is missing files, is corrupt or does not match its config."""


@dataclass
class LoadedIDM:
    """A loaded model folder: config, ensemble members (eval mode) and validation metrics."""

    folder: Path
    cfg: IDMConfig
    models: list[InverseDynamicsModel]
    metrics: dict


def save_idm(
    folder: Path,
    cfg: IDMConfig,
    state_dicts: list[dict[str, torch.Tensor]],
    metrics: dict,
    log: list[dict],
) -> None:
    """Write the model folder's files into ``folder`` (created if missing)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = {
        f"member{i}.{name}": t.detach().cpu().contiguous()
        for i, state in enumerate(state_dicts)
        for name, t in state.items()
    }
    save_file(tensors, str(folder / WEIGHTS), metadata={"format": "demoforge-idm"})
    (folder / CONFIG).write_text(json.dumps(cfg.to_dict(), indent=2), encoding="utf-8")
    (folder / METRICS).write_text(json.dumps(metrics, indent=2), encoding="utf-8")
    (folder / TRAIN_LOG).write_text(
        "".join(json.dumps(row) + "\n" for row in log), encoding="utf-8"
    )


def read_config(folder: Path) -> IDMConfig:
    path = Path(folder) / CONFIG
    if not path.exists():
        raise IDMLoadError(f"{path}: not an IDM folder (config.json is missing)")
    try:
        return IDMConfig.from_dict(json.loads(path.read_text(encoding="utf-8")))
    except (json.JSONDecodeError, TypeError, ValueError) as exc:
        raise IDMLoadError(f"{path}: invalid IDM config: {exc}") from exc


def _member_states(path: Path, cfg: IDMConfig) -> list[dict[str, torch.Tensor]]:
    try:
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise IDMLoadError(f"{path}: cannot read safetensors: {exc}") from exc
    states: list[dict[str, torch.Tensor]] = [{} for _ in range(cfg.ensemble)]
    for key, tensor in tensors.items():
        member, _, name = key.partition(".")
        i = int(member[6:]) if member.startswith("member") and member[6:].isdigit() else -1
        if not 0 <= i < cfg.ensemble:
            raise IDMLoadError(f"{path}: tensor {key!r} belongs to no member of {cfg.ensemble}")
        states[i][name] = tensor
    return states


def load_idm(folder: Path, device: torch.device | str = "cpu") -> LoadedIDM:
    """Load a model folder; errors name the file and what does not match."""
    folder = Path(folder)
    cfg = read_config(folder)
    if cfg.normalisation is None:
        raise IDMLoadError(f"{folder / CONFIG}: no normalisation (was the model trained?)")
    path = folder / WEIGHTS
    if not path.exists():
        raise IDMLoadError(f"{path}: model weights are missing")
    models = []
    for i, state in enumerate(_member_states(path, cfg)):
        with torch.device("meta"):  # shapes only: a tampered config allocates nothing
            expected = InverseDynamicsModel(cfg).state_dict()
        for name, tensor in expected.items():
            got = state.get(name)
            if got is None or got.shape != tensor.shape:
                raise IDMLoadError(
                    f"{path}: member {i} tensor {name!r} is "
                    f"{'missing' if got is None else tuple(got.shape)}, config.json "
                    f"({cfg.action_dim} actions, frame gap {cfg.frame_gap}, {cfg.channels} "
                    f"channels, {cfg.state_dim} state dims) needs {tuple(tensor.shape)}"
                )
        extra = sorted(set(state) - set(expected))
        if extra:
            raise IDMLoadError(f"{path}: member {i} has unexpected tensors {extra[:5]}")
        model = InverseDynamicsModel(cfg)
        model.load_state_dict(state, strict=True)
        models.append(model.to(device).eval())
    metrics_path = folder / METRICS
    metrics = json.loads(metrics_path.read_text(encoding="utf-8")) if metrics_path.exists() else {}
    return LoadedIDM(folder, cfg, models, metrics)
