"""The machinery every pipeline runs on: the dataset layout (``dataset_io``), saved simulator
states (``extras``), atomic outputs and the output guard, shards and executors, merging shard
outputs through lerobot, policy loading, Rerun recordings and the console's progress bars.

It never imports a pipeline, the CLI or a feature source (an import-linter contract).
"""
