"""``demoforge eval``: score a policy in simulation and offline, and compare two runs; one
module per concern (``sim``, ``offline``, ``compare``).

A run folder holds ``episodes.parquet`` (one row per episode), ``summary.json`` and, for
simulation, ``videos/`` of the first K episodes and an optional ``eval.rrd``.
"""

from demoforge.pipelines.evaluate.compare import compare_rows, compare_runs
from demoforge.pipelines.evaluate.offline import (
    OfflineEvalConfig,
    TrainingRecord,
    _dataset_observations,
    _trained_episodes,
    eval_offline,
)
from demoforge.pipelines.evaluate.sim import (
    SIM_TASKS,
    TRUST_REMOTE_CODE_HELP,
    EpisodeResult,
    EvalError,
    SimEvalConfig,
    eval_shard,
    eval_sim,
    observation_spec,
)

__all__ = [
    "SIM_TASKS",
    "TRUST_REMOTE_CODE_HELP",
    "EpisodeResult",
    "EvalError",
    "OfflineEvalConfig",
    "SimEvalConfig",
    "TrainingRecord",
    "_dataset_observations",
    "_trained_episodes",
    "compare_rows",
    "compare_runs",
    "eval_offline",
    "eval_shard",
    "eval_sim",
    "observation_spec",
]
