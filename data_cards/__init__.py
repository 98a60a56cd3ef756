"""Dataset cards: README.md at a dataset root, rendered from the data and its provenance."""
