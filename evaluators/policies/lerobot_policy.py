"""``lerobot:PATH``: a LeRobot ``PreTrainedPolicy`` checkpoint loaded from disk with its saved
pre- and post-processors (normalisation lives there); no network.

A checkpoint is untrusted input. Before lerobot reads it:

- every JSON file is parsed here, so that bad JSON is one error naming the file;
- every processor step must name a step of lerobot's processor registry
  (``"registry_name"``); a step naming a module path (``"class": "os.system"``), which lerobot
  would import and call, is refused unless ``trust_remote_code``;
- a processor step's ``state_file`` must be a file of the checkpoint folder itself.

The order of ``observation.state`` (and the names of every other vector input) is read from
the training dataset the checkpoint records (``train_config.json``'s ``dataset.root``,
through lerobot-train's ``rename_map``), never guessed from the state's length. Inputs the
model does not consume (ACT reads only ``observation.state``, images and
``observation.environment_state``) are found by probing the model and reported with an
``InputNotConsumedWarning``.
"""

from __future__ import annotations

import contextlib
import io
import json
import warnings
from pathlib import Path

import numpy as np

from demoforge.errors import DemoforgeError
from demoforge.evaluators.observations import IMAGE_PREFIX, ObservationSpec
from demoforge.extractors.state_layout import declared_names

PROCESSOR_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")
TRAIN_CONFIG = "train_config.json"


class CheckpointError(DemoforgeError, ValueError):
    """The path holds no loadable, trustworthy LeRobot checkpoint; the message names the file."""


class InputNotConsumedWarning(UserWarning):
    """A policy declares an input feature that its model ignores."""


def find_checkpoint(path: Path) -> Path:
    """The folder with ``config.json`` and ``model.safetensors``: ``path`` itself, or
    lerobot-train's ``checkpoints/last/pretrained_model`` below it."""
    path = Path(path)
    for candidate in (
        path,
        path / "pretrained_model",
        path / "checkpoints" / "last" / "pretrained_model",
    ):
        if (candidate / "config.json").exists() and (candidate / "model.safetensors").exists():
            return candidate
    raise CheckpointError(f"{path}: no LeRobot checkpoint (config.json + model.safetensors) found")


def read_json_object(path: Path) -> dict:
    """The JSON object in ``path``; any failure is a ``CheckpointError`` naming the file."""
    try:
        value = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: cannot read JSON: {exc}") from exc
    if not isinstance(value, dict):
        raise CheckpointError(f"{path}: expected a JSON object, found {type(value).__name__}")
    return value


def check_processor_steps(folder: Path, trust_remote_code: bool = False) -> None:
    """Refuse processor steps that would make lerobot import code the checkpoint names."""
    for filename in PROCESSOR_FILES:
        path = folder / filename
        if not path.exists():
            raise CheckpointError(f"{path}: missing (the policy's saved processor)")
        steps = read_json_object(path).get("steps")
        if not isinstance(steps, list):
            raise CheckpointError(f"{path}: 'steps' must be a list")
        for i, step in enumerate(steps):
            if not isinstance(step, dict):
                raise CheckpointError(f"{path}: step {i} is not a JSON object")
            registry_name = step.get("registry_name")
            if registry_name is None and not trust_remote_code:
                raise CheckpointError(
                    f"{path}: step {i} names the module path {step.get('class')!r} instead of a "
                    "step of lerobot's processor registry; loading it would import and run code "
                    "the checkpoint names. Refused; pass --trust-remote-code if you trust it"
                )
            if registry_name is not None and not isinstance(registry_name, str):
                raise CheckpointError(f"{path}: step {i}: registry_name must be a string")
            state_file = step.get("state_file")
            if state_file is not None and (
                not isinstance(state_file, str)
                or Path(state_file).name != state_file
                or not (folder / state_file).is_file()
            ):
                raise CheckpointError(
                    f"{path}: step {i}: state_file {state_file!r} is not a file of {folder}"
                )


def check_weights(path: Path) -> None:
    """Open ``model.safetensors``'s header and every tensor, so a truncated or random file is
    one error naming it (not a long SafetensorError trace later)."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as weights:
            for key in weights.keys():  # noqa: SIM118 - safe_open has no __iter__
                weights.get_slice(key).get_shape()
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: not a readable safetensors file: {exc}") from exc


def training_feature_names(folder: Path, keys: list[str]) -> dict[str, list[str]]:
    """Names of the vector ``keys`` (policy input keys) in the dataset the checkpoint was
    trained on, as ``train_config.json`` records it; a key without names maps to ``[]``."""
    config_path = folder / TRAIN_CONFIG
    if not config_path.exists():
        raise CheckpointError(
            f"{config_path}: missing: cannot tell which dataset the policy was trained on, so "
            "the order of its state inputs is unknown (refusing to guess it from their length)"
        )
    train = read_json_object(config_path)
    dataset = train.get("dataset") if isinstance(train.get("dataset"), dict) else {}
    root = dataset.get("root")
    info_path = Path(str(root)) / "meta" / "info.json" if root else None
    if info_path is None or not info_path.is_file():
        raise CheckpointError(
            f"{config_path}: the training dataset {root or dataset.get('repo_id')!r} is not on "
            "disk (no meta/info.json): cannot match the policy's state inputs to named columns"
        )
    features = read_json_object(info_path).get("features")
    if not isinstance(features, dict):
        raise CheckpointError(f"{info_path}: no 'features'")
    rename = train.get("rename_map") if isinstance(train.get("rename_map"), dict) else {}
    dataset_key = {key: {str(v): str(k) for k, v in rename.items()}.get(key, key) for key in keys}
    check_training_stats(folder, Path(str(root)), dataset_key)
    out = {}
    for key in keys:
        out[key] = declared_names(features.get(dataset_key[key])) or []
    return out


def _normalizer_means(folder: Path) -> dict[str, np.ndarray]:
    """``{feature: mean}`` of the checkpoint's saved normaliser (the training data's stats)."""
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    path = folder / PROCESSOR_FILES[0]
    steps = read_json_object(path).get("steps") or []
    out: dict[str, np.ndarray] = {}
    for step in steps:
        if step.get("registry_name") == "normalizer_processor" and step.get("state_file"):
            try:
                state = load_file(str(folder / step["state_file"]))
            except (SafetensorError, OSError) as exc:
                raise CheckpointError(f"{folder / step['state_file']}: unreadable: {exc}") from exc
            out.update({k[: -len(".mean")]: v for k, v in state.items() if k.endswith(".mean")})
    return out


def check_training_stats(folder: Path, root: Path, dataset_key: dict[str, str]) -> None:
    """Refuse a recorded training dataset whose ``meta/stats.json`` means of the policy's
    vector inputs differ from those the checkpoint normalises with: the dataset at that path
    is no longer the one the policy was trained on (re-written, or its columns reordered)."""
    stats_path = root / "meta" / "stats.json"
    if not stats_path.is_file():
        return  # nothing to compare with
    stats = read_json_object(stats_path)
    means = _normalizer_means(folder)
    for key, data_key in dataset_key.items():
        saved, recorded = means.get(key), (stats.get(data_key) or {}).get("mean")
        if saved is None or recorded is None:
            continue
        recorded = np.asarray(recorded, dtype=np.float64).reshape(-1)
        saved = np.asarray(saved, dtype=np.float64).reshape(-1)
        if recorded.shape == saved.shape and np.allclose(recorded, saved, rtol=1e-4, atol=1e-5):
            continue
        reordered = recorded.shape == saved.shape and np.allclose(
            np.sort(recorded), np.sort(saved), rtol=1e-4, atol=1e-5
        )
        raise CheckpointError(
            f"{stats_path}: the {data_key} means of the recorded training dataset differ from "
            f"those the checkpoint {folder} normalises with"
            + (
                " (the same values in another order: its columns were reordered)"
                if reordered
                else ""
            )
            + ": it is not the data the policy was trained on, so its names cannot be trusted"
        )


def _feature_specs(cfg, names: dict[str, list[str]], source: Path) -> dict[str, dict]:
    """The policy's input features as dataset-style feature specs (for ObservationSpec)."""
    features = {}
    for key, feature in cfg.input_features.items():
        shape = tuple(feature.shape)
        if key.startswith(IMAGE_PREFIX):
            features[key] = {"dtype": "video", "shape": (shape[1], shape[2], shape[0])}
            continue
        spec: dict = {"dtype": "float32", "shape": shape}
        key_names = names.get(key, [])
        if key == "observation.state" and len(key_names) != shape[0]:
            raise CheckpointError(
                f"{source}: the training dataset names {len(key_names)} observation.state "
                f"columns but the policy takes {shape[0]}: cannot match them by name"
            )
        if len(key_names) == int(np.prod(shape)):
            spec["names"] = key_names
        features[key] = spec
    return features


class LeRobotPolicy:
    """A LeRobot policy; action chunks are handled by the policy's own action queue."""

    def __init__(self, path: Path, task: str = "open the door", trust_remote_code: bool = False):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class

        self.path = find_checkpoint(path)
        self.name = f"lerobot:{path}"
        self.task = task
        self.torch = torch
        read_json_object(self.path / "config.json")
        check_processor_steps(self.path, trust_remote_code)
        try:
            cfg = PreTrainedConfig.from_pretrained(self.path)
        except Exception as exc:  # draccus raises many types for a bad config
            raise CheckpointError(
                f"{self.path / 'config.json'}: not a LeRobot policy config: {exc}"
            ) from exc
        cfg.device = "cpu"
        self.config = cfg
        vector_keys = [k for k in cfg.input_features if not k.startswith(IMAGE_PREFIX)]
        self._features = _feature_specs(
            cfg, training_feature_names(self.path, vector_keys), self.path / TRAIN_CONFIG
        )
        self.observation_spec()  # fail on inputs the env cannot provide, before loading weights
        check_weights(self.path / "model.safetensors")
        try:  # lerobot prints "Loading weights from local directory" into the progress display
            with contextlib.redirect_stdout(io.StringIO()):
                self.policy = get_policy_class(cfg.type).from_pretrained(self.path, config=cfg)
        except Exception as exc:  # weights that do not fit the config
            raise CheckpointError(f"{self.path / 'model.safetensors'}: cannot load: {exc}") from exc
        self.policy.eval()
        self._load_processors()
        self.unconsumed_inputs = unconsumed_inputs(self.policy, cfg)
        if self.unconsumed_inputs:
            warnings.warn(
                f"{self.path}: the {cfg.type} model does not consume its declared input(s) "
                f"{', '.join(self.unconsumed_inputs)}: they are normalised and then ignored "
                "(train on a state that concatenates them instead)",
                InputNotConsumedWarning,
                stacklevel=2,
            )

    def _load_processors(self) -> None:
        from lerobot.policies.factory import make_pre_post_processors

        try:
            self.preprocessor, self.postprocessor = make_pre_post_processors(
                self.config,
                pretrained_path=str(self.path),
                preprocessor_overrides={"device_processor": {"device": "cpu"}},
                postprocessor_overrides={"device_processor": {"device": "cpu"}},
            )
        except Exception as exc:  # lerobot raises ImportError/ValueError/SafetensorError...
            files = ", ".join(str(self.path / f) for f in PROCESSOR_FILES)
            raise CheckpointError(f"{files}: cannot load the processors: {exc}") from exc

    def observation_features(self) -> dict[str, dict]:
        """The policy's input features as dataset-style feature specs, with the names and
        order of the training dataset."""
        return self._features

    def observation_spec(self, fps: int = 20) -> ObservationSpec:
        return ObservationSpec.from_features(self.observation_features(), fps)

    def reset(self, env) -> None:
        self.policy.reset()
        self.preprocessor.reset()
        self.postprocessor.reset()
        return None

    @property
    def chunk_stride(self) -> int:
        return int(getattr(self.config, "n_action_steps", 1))

    def predict_chunk(self, observation: dict) -> np.ndarray:
        """The whole predicted action chunk (H, 7) for one observation, in dataset units."""
        torch = self.torch
        with torch.inference_mode():
            chunk = self.policy.predict_action_chunk(self.preprocessor(self._batch(observation)))
            chunk = self.postprocessor(chunk)
        return chunk.squeeze(0).cpu().numpy().astype(np.float64)

    def _batch(self, observation: dict) -> dict:
        torch = self.torch
        batch: dict = {"task": [self.task]}
        for key in self.config.input_features:
            value = observation[key]
            if key.startswith(IMAGE_PREFIX):
                tensor = (
                    torch.from_numpy(np.ascontiguousarray(value)).permute(2, 0, 1).float() / 255.0
                )
            else:
                tensor = torch.from_numpy(np.asarray(value, dtype=np.float32))
            batch[key] = tensor.unsqueeze(0)
        return batch

    def act(self, observation: dict) -> np.ndarray:
        torch = self.torch
        with torch.inference_mode():
            action = self.policy.select_action(self.preprocessor(self._batch(observation)))
            action = self.postprocessor(action)
        return action.squeeze(0).cpu().numpy().astype(np.float64)


def unconsumed_inputs(model, cfg) -> list[str]:
    """Input features whose value does not change ``model``'s predicted action chunk: two
    random (normalised-space) batches that differ only in that feature give equal chunks.
    ``[]`` when the model cannot be probed this way (its ``predict_action_chunk`` wants
    another batch layout)."""
    import torch

    def chunk(batch: dict) -> torch.Tensor:
        with torch.random.fork_rng(), torch.inference_mode():
            torch.manual_seed(0)  # policies that sample (diffusion) draw the same noise
            return model.predict_action_chunk(dict(batch))

    generator = torch.Generator().manual_seed(0)
    shapes = {k: tuple(f.shape) for k, f in cfg.input_features.items()}
    batch = {k: torch.randn((1, *s), generator=generator) for k, s in shapes.items()}
    try:
        base = chunk(batch)
        ignored = []
        for key, shape in shapes.items():
            other = torch.randn((1, *shape), generator=generator) * 3.0 + 1.0
            if torch.equal(chunk({**batch, key: other}), base):
                ignored.append(key)
    except Exception:  # noqa: BLE001 - a model that cannot be probed is not reported
        return []
    finally:
        model.reset()
    return ignored
