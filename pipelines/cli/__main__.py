"""``python -m demoforge.pipelines.cli``: the ``demoforge`` command."""

from demoforge.pipelines.cli import app

app()
