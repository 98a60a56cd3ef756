"""The Label pipeline, one module per concern:

- ``action_free``: action-free copies of datasets, the true actions kept aside for scoring;
- ``labeling``: labeling videos with an inverse-dynamics model on the shard executor;
- ``score``: scoring labels against the true actions and in the simulator;
- ``follow``: executing a video with the IDM closed-loop (UniPi);
- ``downstream``: the policies trained on the labels (label usefulness).
"""

from demoforge.pipelines.label.action_free import (
    GROUND_TRUTH,
    LabelError,
    check_ground_truth_source,
    ground_truth_paths,
    make_action_free,
    read_ground_truth,
    write_ground_truth,
)
from demoforge.pipelines.label.labeling import DEVICES, LabelConfig, LabelJob, label, label_shard
from demoforge.pipelines.label.score import (
    ScoreConfig,
    _follow_env_config,
    _sim_env_config,
    execute_for,
    labeling_idm,
    reexecute,
    score_labels,
)

__all__ = [
    "DEVICES",
    "GROUND_TRUTH",
    "LabelConfig",
    "LabelError",
    "LabelJob",
    "ScoreConfig",
    "_follow_env_config",
    "_sim_env_config",
    "check_ground_truth_source",
    "execute_for",
    "ground_truth_paths",
    "label",
    "label_shard",
    "labeling_idm",
    "make_action_free",
    "read_ground_truth",
    "reexecute",
    "score_labels",
    "write_ground_truth",
]
