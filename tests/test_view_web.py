"""``demoforge view --web`` (issue 20) in a real browser: the command serves an episode with
Rerun's own web viewer, headless Chromium (software WebGL, SwiftShader) loads the page it
prints, connects to the data and draws it; the screenshot is kept in
``runs/test-artifacts/view_web.png``. The viewer draws into a WebGL canvas, so the page has no
DOM text: what it received is read through the viewer's own JavaScript handle (active
recording id, the ``frame_index`` range) and what it drew is compared, pixel by pixel, with
the same viewer page before any data connection. The layout the recording carries (its
blueprint) is read back from the server by a second ``rerun`` client. Both servers listen on
loopback only: connections to this machine's other addresses are refused."""

from __future__ import annotations

import io
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from rerun.experimental import RrdReader

from demoforge.pipelines.machinery.dataset_io import open_dataset
from demoforge.pipelines.view import rerun_executable
from tests.browser import Browser, chromium_executable, save
from tests.test_trust_view import _free_port, _listening_addresses

# the page shows its canvas once the viewer (WebAssembly) has started
STARTED = "document.getElementById('the_canvas_id').classList.contains('visible')"
ARTIFACTS = Path(__file__).resolve().parents[1] / "runs" / "test-artifacts"


def _demoforge() -> list[str]:
    script = Path(sys.executable).parent / "demoforge"
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "from demoforge.pipelines.cli import app; app()"]


def _read_until(process: subprocess.Popen, marker: str, timeout_s: float) -> str:
    """Output of ``process`` up to the line holding ``marker``."""
    out, deadline = "", time.monotonic() + timeout_s
    while marker not in out:
        left = deadline - time.monotonic()
        if process.poll() is not None or left <= 0:
            raise AssertionError(f"view --web did not print {marker!r}:\n{out}")
        ready, _, _ = select.select([process.stdout], [], [], min(left, 1.0))
        if ready:
            out += os.read(process.stdout.fileno(), 65536).decode(errors="replace")
    return out


def _stop(process: subprocess.Popen, timeout_s: float = 15.0) -> str:
    """Ctrl-C to the command; its whole process group is killed if it does not stop (and
    whatever of the group is left once it stopped). Returns the rest of its output, read for
    at most ``timeout_s`` (a process left holding the pipe cannot block the test)."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    process.wait()
    rest, deadline = b"", time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([process.stdout], [], [], 1.0)
        if ready:
            chunk = os.read(process.stdout.fileno(), 65536)
            if not chunk:
                break
            rest += chunk
    process.stdout.close()
    return rest.decode(errors="replace")


def _other_addresses() -> list[str]:
    """This machine's non-loopback IP addresses."""
    found: set[str] = set()
    try:
        found |= set(
            subprocess.run(
                ["hostname", "-I"], capture_output=True, text=True, timeout=10
            ).stdout.split()
        )
    except (OSError, subprocess.TimeoutExpired):
        pass
    for family, probe in ((socket.AF_INET, "192.0.2.1"), (socket.AF_INET6, "2001:db8::1")):
        try:
            with socket.socket(family, socket.SOCK_DGRAM) as s:
                s.connect((probe, 9))  # no packet is sent: this only picks the route
                found.add(s.getsockname()[0])
        except OSError:
            pass
    return sorted(a for a in found if not a.startswith(("127.", "::1")) and a != "::")


def _refused(address: str, port: int) -> bool:
    family = socket.AF_INET6 if ":" in address else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.settimeout(3)
        try:
            s.connect((address, port))
        except ConnectionRefusedError:
            return True
        except OSError:  # unreachable, timed out: not served there either
            return True
    return False


def _pixels(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def _drawn(page, baseline: np.ndarray, timeout_s: float) -> tuple[bytes, float]:
    """A screenshot once the page differs from ``baseline`` and two in a row agree (the viewer
    finished drawing); with the fraction of pixels that differ from the baseline."""
    deadline, previous = time.monotonic() + timeout_s, None
    while True:
        png = page.screenshot()
        now = _pixels(png)
        changed = float(np.mean(np.any(np.abs(now - baseline) > 24, axis=-1)))
        if previous is not None and changed > 0.2 and np.array_equal(now, previous):
            return png, changed
        if time.monotonic() > deadline:
            return png, changed
        previous = now
        time.sleep(1.0)


def _view_contents(path: Path) -> set[str]:
    """Entity paths of the views in the blueprints of a finished ``.rrd``."""
    reader, contents = RrdReader(path), set()
    for store in reader.blueprints():
        for chunk in reader.stream(store=store).collect().stream():
            batch = chunk.to_record_batch()
            if "ViewContents:query" in batch.schema.names:
                for query in batch.column("ViewContents:query").to_pylist():
                    contents |= set(query or [])
    return contents


def _save_served(grpc_port: int, path: Path, deadline: float) -> None:
    """What the gRPC server hands a new client, saved to ``path`` by a ``rerun --save`` client
    that is stopped once the file stopped growing for a second (so that the file is never read
    while it is written)."""
    saver = subprocess.Popen(
        [str(rerun_executable()), f"rerun+http://127.0.0.1:{grpc_port}/proxy", "--save", path],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        size, since = -1, time.monotonic()
        while time.monotonic() < deadline and saver.poll() is None:
            time.sleep(0.25)
            now = path.stat().st_size if path.exists() else 0
            if now != size:
                size, since = now, time.monotonic()
            elif size > 0 and time.monotonic() - since >= 1.0:
                break
    finally:
        saver.terminate()
        try:
            saver.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(saver.pid, signal.SIGKILL)
            saver.wait()


def _served_blueprint(grpc_port: int, timeout_s: float = 30.0) -> set[str]:
    """Entity paths of the views in the blueprint the gRPC server hands a new client (empty
    when none arrived within ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    with tempfile.TemporaryDirectory() as tmp:
        for attempt in range(1000):
            path = Path(tmp) / f"received-{attempt}.rrd"
            _save_served(grpc_port, path, deadline)
            try:
                contents = _view_contents(path)
            except Exception:  # noqa: BLE001 - nothing (or no whole message) arrived in time
                contents = set()
            if contents or time.monotonic() >= deadline:
                return contents
    return set()


@contextmanager
def _view_web(*arguments: str) -> Iterator[tuple[str, str, int, int]]:
    """``demoforge view ARGUMENTS --web`` in a subprocess on free ports, until it printed how
    to reach it; yields (its output, the page URL, web port, gRPC port). Stopped with Ctrl-C on
    exit, which must end it cleanly and free both ports."""
    web_port, grpc_port = _free_port(), _free_port()
    command = [
        *_demoforge(),
        "view",
        *arguments,
        "--web",
        "--port",
        str(web_port),
        "--grpc-port",
        str(grpc_port),
    ]
    server = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env={**os.environ, "COLUMNS": "400"},
        start_new_session=True,
    )
    try:
        said = _read_until(server, "Ctrl-C", timeout_s=90)
        lines = {line.split(" ", 1)[0]: line for line in said.splitlines() if " " in line}
        page_url = lines["open"].split(" ", 1)[1].strip()
        assert page_url.startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp"), said
        assert f"-L {web_port}:127.0.0.1:{web_port}" in said, said
        assert f"-L {grpc_port}:127.0.0.1:{grpc_port}" in said, said
        yield said, page_url, web_port, grpc_port
    finally:
        rest = _stop(server)
    assert server.returncode == 0, rest
    assert "stopped" in rest
    for port in (web_port, grpc_port):
        assert _listening_addresses(port) == set(), f"port {port} still served after Ctrl-C"


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_view_web_draws_the_episode_in_headless_chromium(door_dataset):
    """Served with ``view --web``, loaded in headless Chromium: the viewer connects, receives
    the episode (all its frames) and its layout, and draws it (WebGL through SwiftShader works
    here; a blank or unchanged page fails). The servers are reachable on loopback only (where
    this machine has no other address, the bound address alone is checked)."""
    chromium_executable()  # fails with "run `make test`" when chromium is missing
    length = open_dataset(door_dataset).episode(0).length
    with _view_web(str(door_dataset), "--episode", "0") as (said, page_url, web_port, grpc_port):
        # loopback only: bound to 127.0.0.1, refused on every other address of this machine
        for port in (web_port, grpc_port):
            assert _listening_addresses(port) == {"0100007F"}, port
            for address in _other_addresses():
                assert _refused(address, port), f"{address}:{port} accepted a connection"

        with Browser(1280, 800) as browser:
            page = browser.new_page()
            # the baseline: the same viewer page, started, with no data connection
            page.navigate(f"http://127.0.0.1:{web_port}/")
            page.wait_for(STARTED, timeout_s=60)
            time.sleep(2)
            empty_png = page.screenshot()
            save(empty_png, ARTIFACTS / "view_web_empty.png")

            page.navigate(page_url)
            page.wait_for(STARTED, timeout_s=60)
            # the page keeps its viewer handle in a local variable: reach it through DevTools
            assert page.expose_instances("wasm_bindgen.WebHandle.prototype", "_viewers") == 1
            recording = page.wait_for("window._viewers[0].get_active_recording_id()", 30)
            assert recording == f"{door_dataset.name}/episode_0"
            time_range = page.wait_for(
                f"(() => {{ const r = window._viewers[0].get_timeline_time_range("
                f"{recording!r}, 'frame_index'); return r && r.max === {length - 1} && r; }})()",
                timeout_s=30,
            )
            assert time_range["min"] == 0, time_range
            viewer = "window._viewers[0]"
            assert page.evaluate(f"{viewer}.get_active_timeline({recording!r})") == "frame_index"
            assert not page.evaluate(f"{viewer}.has_panicked()")
            png, changed = _drawn(page, _pixels(empty_png), timeout_s=20)
            save(png, ARTIFACTS / "view_web.png")
        assert changed > 0.2, (
            f"the viewer drew nothing over its empty page ({changed:.1%} of pixels changed); "
            f"see {ARTIFACTS / 'view_web.png'}"
        )
        pixels = _pixels(png)

        def flat(region: np.ndarray) -> float:
            """Share of the region's pixels in its most common colour."""
            _, counts = np.unique(region.reshape(-1, 3), axis=0, return_counts=True)
            return counts.max() / counts.sum()

        # the camera view (left of the layout) shows the 48 px frames, not a flat panel; the
        # blueprint folded the side panel away: the page's left strip, where the empty viewer
        # (and a recording without a layout) shows its flat source and blueprint lists, is
        # camera image
        left = (slice(100, 560), slice(50, 190))
        assert flat(_pixels(empty_png)[left]) > 0.5
        assert flat(pixels[60:600, 20:600]) < 0.2, "the camera view is flat"
        assert flat(pixels[left]) < 0.2, "a side panel, not the camera, on the left"

        # the layout is served with the data: every view names its entities
        assert _served_blueprint(grpc_port) == {
            "observation.images.agentview",
            "state",
            "action",
        }


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_view_web_serves_an_eval_run_with_its_layout(tmp_path):
    """Every mode goes through the same server: an eval run served with ``--web`` gives the
    viewer page over HTTP and, to a client of its gRPC server, the per-episode plots' layout."""
    from urllib.request import ProxyHandler, build_opener

    from demoforge.pipelines.evaluate import SimEvalConfig, eval_sim

    run = tmp_path / "run"
    eval_sim(SimEvalConfig(policy="zero", out=run, episodes=2, max_steps=5))
    with _view_web(str(run)) as (said, page_url, web_port, grpc_port):
        assert "2 episodes" in said
        with build_opener(ProxyHandler({})).open(page_url, timeout=10) as page:
            assert "<title>Rerun Viewer</title>" in page.read().decode()
        contents = _served_blueprint(grpc_port)
        assert "summary" in contents and "episodes/success" in contents


def test_web_server_listens_elsewhere_only_with_host():
    from demoforge.pipelines.view import web_server

    web_port, grpc_port = _free_port(), _free_port()
    with web_server(web_port, grpc_port, host="0.0.0.0") as viewer:
        assert _listening_addresses(web_port) == {"00000000"}
        assert _listening_addresses(grpc_port) == {"00000000"}
        assert f"-L {web_port}:127.0.0.1:{web_port}" in viewer.ssh_command()
        assert viewer.page_url("127.0.0.1") == (
            f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"
        )
        assert "0.0.0.0" not in viewer.page_url()  # a wildcard is no address to open
    assert _listening_addresses(web_port) == _listening_addresses(grpc_port) == set()


def test_web_is_one_of_the_sinks(door_dataset, tmp_path):
    from typer.testing import CliRunner

    from demoforge.pipelines.cli import app

    out = tmp_path / "x.rrd"
    result = CliRunner().invoke(app, ["view", str(door_dataset), "--web", "--rrd", str(out)])
    assert result.exit_code == 2 and "--web" in result.output and not out.exists()
