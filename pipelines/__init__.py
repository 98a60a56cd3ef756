"""Orchestration and I/O, in layers:

- ``pipelines.cli``: the ``demoforge`` command line (one subcommand per pipeline);
- the pipelines, one module or package each: ``collect``, ``augment``, ``evaluate``,
  ``track``, ``label`` (with ``label.follow`` and ``label.downstream``), ``idm``, ``train``,
  ``view``, ``query``, ``demo``, ``cards``;
- ``pipelines.sources``: the feature sources of ``augment`` and their registry;
- ``pipelines.machinery``: the dataset layout, extras, atomic outputs and the output guard,
  shards and executors, merge, policy loading, Rerun recordings, progress bars.

The import rules between them are import-linter contracts in pyproject.toml.
"""

__version__ = "0.1.0"
