"""``demoforge train``: a small LeRobot policy trained on a dataset with LeRobot's own code
(``make_policy``, its pre/post-processors, the config's optimizer preset and
``policy.forward``), saved with ``save_pretrained`` so ``lerobot:PATH`` loads it.

This is for smoke-scale runs on the CPU (tests, the demo); full training belongs to
``lerobot-train``, whose checkpoints ``eval`` reads the same way.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pipelines.atomic import atomic_output_dir
from pipelines.dataset_io import VIDEO_BACKEND


@dataclass
class TrainConfig:
    dataset: Path
    out: Path
    policy: str = "act"
    steps: int = 200
    batch_size: int = 8
    seed: int = 0
    cameras: tuple[str, ...] | None = None  # None: every camera of the dataset
    episodes: list[int] | None = None  # None: every episode
    lr: float = 1e-4
    policy_kwargs: dict = field(default_factory=dict)


TINY_ACT = {
    "chunk_size": 10,
    "n_action_steps": 10,
    "dim_model": 64,
    "n_heads": 2,
    "dim_feedforward": 128,
    "n_encoder_layers": 1,
    "n_decoder_layers": 1,
    "use_vae": False,
    "pretrained_backbone_weights": None,  # no network: never fetch ImageNet weights
}


def train_policy(cfg: TrainConfig, on_step: Callable[[int, float], None] | None = None) -> Path:
    """Train and save; returns the checkpoint folder (``cfg.out``)."""
    import torch
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features

    torch.manual_seed(cfg.seed)
    root = Path(cfg.dataset)
    meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)
    kwargs = {**(TINY_ACT if cfg.policy == "act" else {}), **cfg.policy_kwargs}
    policy_cfg = make_policy_config(
        cfg.policy, device="cpu", push_to_hub=False, optimizer_lr=cfg.lr, **kwargs
    )
    features = dataset_to_policy_features(meta.features)
    cameras = (
        cfg.cameras if cfg.cameras is not None else tuple(k.split(".")[-1] for k in meta.video_keys)
    )
    policy_cfg.input_features = {
        k: f
        for k, f in features.items()
        if k == "observation.state"
        or (f.type is FeatureType.VISUAL and k.split(".")[-1] in cameras)
    }
    policy = make_policy(policy_cfg, ds_meta=meta)
    preprocessor, postprocessor = make_pre_post_processors(policy_cfg, dataset_stats=meta.stats)
    dataset = LeRobotDataset(
        f"local/{root.name}",
        root=root,
        episodes=cfg.episodes,
        delta_timestamps=resolve_delta_timestamps(policy_cfg, meta),
        video_backend=VIDEO_BACKEND,
    )
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=cfg.batch_size, shuffle=True, drop_last=True
    )
    optimizer = policy_cfg.get_optimizer_preset().build(policy.parameters())
    policy.train()
    step = 0
    while step < cfg.steps:
        for batch in loader:
            loss, _ = policy.forward(preprocessor(batch))
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
            optimizer.step()
            step += 1
            if on_step:
                on_step(step, loss.item())
            if step >= cfg.steps:
                break
    policy.eval()
    with atomic_output_dir(Path(cfg.out)) as tmp:
        policy.save_pretrained(tmp)
        preprocessor.save_pretrained(tmp)
        postprocessor.save_pretrained(tmp)
    return Path(cfg.out)
