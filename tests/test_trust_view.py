"""``demoforge view`` (issue 9, items 4 and 5): ``--serve`` listens on loopback only unless
``--host`` says otherwise, and what it serves is the episode (received back by a real
``rerun`` viewer process and read with Rerun's own reader); a missing episode leaves no
temporary file; an eval run is described in episodes."""

from __future__ import annotations

import socket
import subprocess
import time
from pathlib import Path

import pytest
from rerun.experimental import RrdReader
from typer.testing import CliRunner

from demoforge.pipelines.cli import app
from demoforge.pipelines.machinery.dataset_io import DatasetError, open_dataset
from demoforge.pipelines.view import Sink, grpc_server, rerun_executable, view_dataset


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening_addresses(port: int) -> set[str]:
    """Local IPv4/IPv6 addresses (hex, as /proc/net/tcp* writes them) in LISTEN on ``port``."""
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not Path(table).exists():
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            address, hex_port = fields[1].rsplit(":", 1)
            if int(hex_port, 16) == port and fields[3] == "0A":
                out.add(address)
    return out


def _receive(url: str, path: Path, rows: int, timeout_s: float = 30.0) -> dict[str, int]:
    """Connect a ``rerun`` process to ``url`` saving to ``path`` until ``rows`` rows of
    ``/state`` arrived; returns rows per entity."""
    saver = subprocess.Popen(
        [str(rerun_executable()), url, "--save", str(path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    counts: dict[str, int] = {}
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and counts.get("/state", 0) < rows:
            time.sleep(0.5)
            try:
                counts = {}
                for chunk in RrdReader(path).stream().collect().stream():
                    if not chunk.is_static:
                        counts[chunk.entity_path] = (
                            counts.get(chunk.entity_path, 0) + chunk.num_rows
                        )
            except Exception:  # noqa: BLE001 - the file is still being written
                counts = {}
    finally:
        saver.terminate()
        saver.wait(timeout=10)
    return counts


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_serve_listens_on_loopback_and_serves_the_episode(door_dataset, tmp_path):
    port = _free_port()
    length = open_dataset(door_dataset).episode(1).length
    with grpc_server(port) as url:
        assert _listening_addresses(port) == {"0100007F"}  # 127.0.0.1 only, not 0.0.0.0
        view_dataset(door_dataset, 1, Sink(serve_url=url))
        counts = _receive(url, tmp_path / "received.rrd", length)
    assert counts["/state"] == length and counts["/action"] == length
    assert counts["/observation.images.agentview"] == length
    assert _listening_addresses(port) == set()  # stopped with the context


def test_serve_elsewhere_only_with_host():
    port = _free_port()
    with grpc_server(port, host="0.0.0.0"):
        assert _listening_addresses(port) == {"00000000"}


def test_missing_episode_leaves_no_temporary_file(door_dataset, tmp_path):
    out = tmp_path / "out.rrd"
    with pytest.raises(DatasetError, match="episode 99 does not exist"):
        view_dataset(door_dataset, 99, Sink(rrd=out))
    assert list(tmp_path.iterdir()) == []
    result = CliRunner().invoke(
        app, ["view", str(door_dataset), "--episode", "99", "--rrd", str(out)]
    )
    assert result.exit_code == 2 and "episode 99 does not exist" in result.output
    assert list(tmp_path.iterdir()) == []


def test_failed_logging_removes_the_partial_recording(door_dataset, tmp_path):
    """A decode error half way (a truncated video) must not leave the .rrd or its temporary."""
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(door_dataset, broken)
    video = next((broken / "videos").rglob("*.mp4"))
    video.write_bytes(video.read_bytes()[:200])
    out = tmp_path / "rec" / "out.rrd"
    with pytest.raises(Exception):  # noqa: B017 - PyAV's error type; the point is the cleanup
        view_dataset(broken, 0, Sink(rrd=out))
    assert list((tmp_path / "rec").iterdir()) == []


def test_view_of_an_eval_run_counts_episodes(tmp_path):
    from demoforge.pipelines.evaluate import SimEvalConfig, eval_sim

    run = tmp_path / "run"
    eval_sim(SimEvalConfig(policy="zero", out=run, episodes=2, max_steps=5))
    result = CliRunner().invoke(app, ["view", str(run), "--rrd", str(tmp_path / "run.rrd")])
    assert result.exit_code == 0, result.output
    said = " ".join(result.output.split())
    assert "2 episodes" in said and "frames" not in said
    (run / "summary.json").write_text("{broken")
    bad = CliRunner().invoke(app, ["view", str(run), "--rrd", str(tmp_path / "bad.rrd")])
    assert bad.exit_code == 2 and "summary.json" in bad.output


def test_cli_serve_prints_the_loopback_url_and_stops(door_dataset):
    port = _free_port()
    result = CliRunner().invoke(
        app, ["view", str(door_dataset), "--episode", "0", "--serve", str(port)], input="\n"
    )
    said = "".join(result.output.split())
    assert result.exit_code == 0, result.output
    assert f"rerun+http://127.0.0.1:{port}/proxy" in said
    assert _listening_addresses(port) == set()
