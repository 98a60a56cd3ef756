"""``python -m pipelines.cli``: the ``demoforge`` command."""

from pipelines.cli import app

app()
