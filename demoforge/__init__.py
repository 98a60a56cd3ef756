"""demoforge: dataset engineering and offline evaluation for robot learning.

The repository's folders install under this namespace (``pyproject.toml``'s package-dir):
``demoforge.pipelines``, ``demoforge.extractors``, ``demoforge.labelers``,
``demoforge.evaluators`` and ``demoforge.data_cards``; no generic top-level name is installed.
The modules here are what every layer shares and import no other part of demoforge: the error
taxonomy (``errors``), option declarations (``options``), the plug-in registry (``registry``)
and the per-process cache (``cache``)."""
