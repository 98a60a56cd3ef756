"""What every layer of demoforge shares: the error taxonomy (``demoforge.errors``). It
imports no other part of the project, so the libraries and the pipelines can all use it."""
