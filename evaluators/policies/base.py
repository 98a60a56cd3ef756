"""The policy contract: what every policy has, and the optional capabilities pipelines use.

Every policy has a ``name``, ``reset(env)`` (``env`` is a live robosuite env in simulation,
``None`` offline; it may return the observation after moving the env, as replay does) and
``act(observation) -> action`` ((7,) float64, OSC_POSE delta in the dataset's action units).

Optional capabilities, each a protocol, and the one accessor per capability that pipelines
call instead of probing attributes themselves:

- ``SimReader`` (``needs_sim = True``): reads the simulator instead of observations (the
  scripted expert, open-loop replay); offline scoring must set the env to each saved state.
  Accessor: ``needs_sim(policy)``.
- ``DeclaresObservations`` (``observation_spec(fps)``): the observations the policy was
  trained on. Accessor: ``declared_observation_spec(policy, fps)`` (``None``: not declared).
- ``Chunking`` (``predict_chunk(observation)`` (H, 7) and ``chunk_stride``, the actions
  executed per chunk): action-chunking policies. Accessor: ``as_chunking(policy)``.
- ``Configured`` (``config``, a LeRobot ``PreTrainedConfig`` with ``input_features``).
  Accessor: ``lerobot_config(policy)``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from demoforge.evaluators.observations import ObservationSpec


@runtime_checkable
class Policy(Protocol):
    name: str

    def reset(self, env: Any) -> dict | None: ...

    def act(self, observation: dict) -> np.ndarray: ...


@runtime_checkable
class SimReader(Protocol):
    needs_sim: bool


@runtime_checkable
class DeclaresObservations(Protocol):
    def observation_spec(self, fps: int = 20) -> ObservationSpec: ...


@runtime_checkable
class Chunking(Protocol):
    chunk_stride: int

    def predict_chunk(self, observation: dict) -> np.ndarray: ...


@runtime_checkable
class Configured(Protocol):
    config: Any


def needs_sim(policy: Policy) -> bool:
    """Whether ``policy`` reads the simulator (so offline scoring replays saved states)."""
    return isinstance(policy, SimReader) and bool(policy.needs_sim)


def declared_observation_spec(policy: Policy, fps: int = 20) -> ObservationSpec | None:
    """The observations ``policy`` declares it was trained on, or ``None``."""
    return policy.observation_spec(fps) if isinstance(policy, DeclaresObservations) else None


def as_chunking(policy: Policy) -> Chunking | None:
    """``policy`` when it predicts action chunks, else ``None``."""
    return policy if isinstance(policy, Chunking) else None


def lerobot_config(policy: Policy) -> Any | None:
    """The LeRobot ``PreTrainedConfig`` of ``policy``, or ``None``."""
    return policy.config if isinstance(policy, Configured) else None


def missing_methods(policy: object) -> list[str]:
    """The required members of ``Policy`` that ``policy`` lacks (``name`` excluded: the
    registry names a user's policy after its spec)."""
    return [m for m in ("reset", "act") if not callable(getattr(policy, m, None))]
