"""Orchestration and I/O: the ``demoforge`` CLI, one module per pipeline, LeRobot dataset
reading and writing, and the glue to Rerun and DuckDB."""

__version__ = "0.1.0"
