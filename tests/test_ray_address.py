"""``--ray-address``: each documented form is tried with a real ``demoforge`` process. A bad
address fails within seconds with one line and leaves nothing behind; ``ray://`` without
``ray[client]`` says what to install; ``HOST:PORT`` and ``auto`` reach a real cluster (a
local Ray that this test starts and stops)."""

from __future__ import annotations

import json
import os
import socket
import time

import pytest

from demoforge.pipelines.machinery.ray_address import client_installed
from tests.test_errors import demoforge, refused

HINT = "start a cluster with `ray start --head --port=6379` and pass HOST:6379"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_address_where_nothing_listens_fails_within_seconds(door_dataset, tmp_path):
    port = _free_port()
    out = tmp_path / "out"
    start = time.monotonic()
    result = demoforge(
        "augment", door_dataset, out, "--no-videos", "--executor", "ray",
        "--ray-address", f"127.0.0.1:{port}",
    )  # fmt: skip
    line = refused(result, f"--ray-address 127.0.0.1:{port}: no Ray cluster answers there")
    assert "Connection refused" in line and HINT in line
    assert time.monotonic() - start < 30
    assert list(tmp_path.iterdir()) == []  # no OUT, no OUT.partial


def test_auto_without_a_cluster_fails_within_seconds(door_dataset, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["RAY_TMPDIR"] = str(tmp_path / "ray-tmp")  # no cluster file of another run there
    out = tmp_path / "work" / "out"
    result = demoforge(
        "augment", door_dataset, out, "--no-videos", "--executor", "ray",
        "--ray-address", "auto", env=env,
    )  # fmt: skip
    refused(result, "--ray-address auto: no running Ray cluster found on this machine", HINT)
    assert sorted(p.name for p in (tmp_path / "work").iterdir()) == []  # no OUT, OUT.partial


@pytest.mark.parametrize(
    "address, needle",
    [
        ("head", "expected auto, HOST:PORT"),
        ("head:99999", "expected auto, HOST:PORT"),
        ("ray://", "expected auto, HOST:PORT"),
    ],
)
def test_a_malformed_address_is_refused_before_any_work(door_dataset, tmp_path, address, needle):
    out = tmp_path / "out"
    args = ["augment", door_dataset, out, "--executor", "ray", "--ray-address", address]
    refused(demoforge(*args), f"--ray-address {address!r}: {needle}")
    assert list(tmp_path.iterdir()) == []


def test_an_address_without_executor_ray_is_refused(door_dataset, tmp_path):
    result = demoforge("augment", door_dataset, tmp_path / "out", "--ray-address", "auto")
    refused(result, "--ray-address auto: add --executor ray")


@pytest.mark.skipif(client_installed(), reason="ray[client] is installed here")
def test_a_ray_client_address_says_what_to_install(door_dataset, tmp_path):
    import ray

    args = ["augment", door_dataset, tmp_path / "out", "--executor", "ray"]
    line = refused(demoforge(*args, "--ray-address", "ray://127.0.0.1:10001"))
    assert "need the ray[client] extra (grpcio)" in line
    assert f"pip install 'ray[client]=={ray.__version__}'" in line
    assert "cannot be installed offline" in line and "HOST:6379" in line
    assert list(tmp_path.iterdir()) == []


def test_host_port_and_auto_reach_a_running_cluster(door_dataset, tmp_path):
    """A local Ray started here stands for a cluster: ``demoforge`` connects to its GCS by
    address and by ``auto`` (``RAY_ADDRESS``), runs the shards there and leaves it running."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        gcs = ray.get_runtime_context().gcs_address
        for address, env in ((gcs, None), ("auto", {**os.environ, "RAY_ADDRESS": gcs})):
            out = tmp_path / f"out-{len(address)}"
            result = demoforge(
                "augment", door_dataset, out, "--no-videos", "--executor", "ray",
                "--ray-address", address, env=env,
            )  # fmt: skip
            assert result.returncode == 0, result.stdout + result.stderr
            assert json.loads((out / "meta" / "info.json").read_text())["total_episodes"] == 3
        assert ray.is_initialized() and ray.cluster_resources().get("CPU") == 2
    finally:
        ray.shutdown()
