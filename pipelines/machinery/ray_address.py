"""``--ray-address``: which forms work, checked before any work, and a connection that fails
within seconds with one line (Ray itself retries a dead address for minutes).

The forms: none (a local Ray with ``--workers`` CPUs), ``auto`` (the cluster this machine
runs, from ``RAY_ADDRESS`` or ``ray start``), ``HOST:PORT`` (a cluster's GCS, e.g.
``head:6379``) and ``ray://HOST:PORT`` (Ray Client, which needs the ``ray[client]`` extra).
"""

from __future__ import annotations

import importlib.util
import re
import socket
from typing import Any

from demoforge.errors import OptionError

CLIENT_PREFIX = "ray://"
START_HINT = (
    "start a cluster with `ray start --head --port=6379` and pass HOST:6379, or leave "
    "--ray-address out for a local Ray"
)
_HOST_PORT = re.compile(r"^(?P<host>\[[0-9a-fA-F:]+\]|[A-Za-z0-9._-]+):(?P<port>\d{1,5})$")
CONNECT_TIMEOUT_S = 3.0


class RayAddressError(OptionError):
    """A ``--ray-address`` that has the wrong form or where no cluster answers."""


def client_installed() -> bool:
    """Whether Ray Client (``ray[client]``: grpcio) can be imported."""
    return importlib.util.find_spec("grpc") is not None


def _host_port(address: str, given: str | None = None) -> tuple[str, int]:
    match = _HOST_PORT.match(address)
    port = int(match["port"]) if match else 0
    if not match or not 0 < port < 65536:
        raise RayAddressError(
            f"--ray-address {given or address!r}: expected auto, HOST:PORT (a cluster's GCS, e.g. "
            f"head:6379) or ray://HOST:PORT (Ray Client)"
        )
    return match["host"].strip("[]"), port


def check_ray_address(address: str | None) -> None:
    """The form of ``address`` (no connection yet); ``ray://`` also needs ``ray[client]``."""
    if address is None or address == "auto":
        return
    if address.startswith(CLIENT_PREFIX):
        _host_port(address.removeprefix(CLIENT_PREFIX), address)
        if not client_installed():
            import ray

            raise RayAddressError(
                f"--ray-address {address}: Ray Client addresses (ray://) need the ray[client] "
                f"extra (grpcio), which this environment lacks and which is not in demoforge's "
                f"lock, so it cannot be installed offline; install it where a package index is "
                f"reachable (pip install 'ray[client]=={ray.__version__}'), or pass the "
                f"cluster's GCS address HOST:6379 instead"
            )
        return
    _host_port(address)


def _reachable(address: str, given: str | None = None) -> None:
    """A TCP connection to ``HOST:PORT`` within ``CONNECT_TIMEOUT_S``, else one line."""
    host, port = _host_port(address, given)
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            return
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
    raise RayAddressError(
        f"--ray-address {given or address}: no Ray cluster answers there (tried a TCP connection to "
        f"{host}:{port} for {CONNECT_TIMEOUT_S:.0f} s: {reason}); {START_HINT}"
    )


def _discover() -> str:
    """The GCS address ``auto`` means (``RAY_ADDRESS``, else the cluster ``ray start`` ran)."""
    try:
        from ray._private.services import canonicalize_bootstrap_address_or_die
    except ImportError:  # another Ray: ray.init reports it instead
        return "auto"
    try:
        return canonicalize_bootstrap_address_or_die("auto")
    except ConnectionError:
        raise RayAddressError(
            "--ray-address auto: no running Ray cluster found on this machine (RAY_ADDRESS, "
            f"`ray start`); {START_HINT}"
        ) from None


def check_ray_reachable(address: str | None) -> None:
    """Before any work: the form of ``address``, and a TCP answer at ``HOST:PORT``."""
    check_ray_address(address)
    target = _discover() if address == "auto" else address
    target = target.removeprefix(CLIENT_PREFIX) if target else target
    if target not in (None, "auto"):
        _reachable(target, address)


def init_ray(address: str | None, **kwargs: Any) -> None:
    """``ray.init(address, **kwargs)``, failing within seconds with ``RayAddressError``."""
    import ray

    check_ray_reachable(address)
    if address is not None and address.startswith(CLIENT_PREFIX):
        kwargs = {k: v for k, v in kwargs.items() if k in ("runtime_env", "log_to_driver")}
    try:
        ray.init(address=address, **kwargs)
    except (ConnectionError, TimeoutError, ValueError, RuntimeError) as exc:
        if address in (None, "auto") and isinstance(exc, ConnectionError):
            first = "no running Ray cluster found on this machine (RAY_ADDRESS, `ray start`)"
        else:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise RayAddressError(f"--ray-address {address}: {first}; {START_HINT}") from exc
