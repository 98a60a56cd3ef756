"""Policy adapters: ``reset()``, ``act(observation) -> action``."""
