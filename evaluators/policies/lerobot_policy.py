"""``lerobot:PATH``: a LeRobot ``PreTrainedPolicy`` checkpoint loaded from disk with its saved
pre- and post-processors (normalisation lives there); no network."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evaluators.observations import IMAGE_PREFIX, ObservationSpec
from evaluators.sim_env import STATE_NAMES
from extractors.handle_features import HANDLE_FEATURE_NAMES

HANDLE_NAMES = [n for names in HANDLE_FEATURE_NAMES.values() for n in names]


class CheckpointError(ValueError):
    """The path holds no loadable LeRobot checkpoint."""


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


class LeRobotPolicy:
    """A LeRobot policy; action chunks are handled by the policy's own action queue."""

    def __init__(self, path: Path, task: str = "open the door"):
        import torch
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        self.path = find_checkpoint(path)
        self.name = f"lerobot:{path}"
        self.task = task
        self.torch = torch
        cfg = PreTrainedConfig.from_pretrained(self.path)
        cfg.device = "cpu"
        self.config = cfg
        self.observation_spec()  # fail on inputs the env cannot provide, before loading weights
        self.policy = get_policy_class(cfg.type).from_pretrained(self.path, config=cfg)
        self.policy.eval()
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            cfg,
            pretrained_path=str(self.path),
            preprocessor_overrides={"device_processor": {"device": "cpu"}},
            postprocessor_overrides={"device_processor": {"device": "cpu"}},
        )

    def observation_features(self) -> dict[str, dict]:
        """The policy's input features as dataset-style feature specs (for ObservationSpec)."""
        features = {}
        for key, feature in self.config.input_features.items():
            shape = tuple(feature.shape)
            if key.startswith(IMAGE_PREFIX):
                features[key] = {"dtype": "video", "shape": (shape[1], shape[2], shape[0])}
            elif key == "observation.state":
                names = {16: STATE_NAMES, 27: STATE_NAMES + HANDLE_NAMES}.get(shape[0])
                features[key] = {
                    "dtype": "float32",
                    "shape": shape,
                    "names": names or [f"?{i}" for i in range(shape[0])],
                }
            else:
                features[key] = {"dtype": "float32", "shape": shape}
        return features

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
