"""Workers die with their driver: after SIGKILL or SIGTERM of ``augment --workers 2`` no
spawned worker survives it for more than a few seconds, and ``--resume`` finishes the run."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import psutil
import pytest

DEMOFORGE = str(Path(sys.executable).with_name("demoforge"))


def _tagged(tag: str) -> list[psutil.Process]:
    """Live processes whose environment carries ``tag`` (the driver and its workers)."""
    found = []
    for proc in psutil.process_iter():
        try:
            if proc.environ().get("DEMOFORGE_TEST_TAG") == tag and proc.status() != "zombie":
                found.append(proc)
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    return found


def _wait(predicate, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.2)
    return predicate()


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_no_worker_outlives_a_killed_driver(door_dataset, tmp_path, sig):
    tag = uuid.uuid4().hex
    out = tmp_path / "out"
    env = {**os.environ, "DEMOFORGE_TEST_TAG": tag}
    cmd = [DEMOFORGE, "augment", str(door_dataset), str(out), "--workers", "2", "--shard-size", "1"]
    driver = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        assert _wait(lambda: len(_tagged(tag)) >= 3, 60), "the driver never spawned its workers"
        driver.send_signal(sig)
        driver.wait(timeout=30)
        assert _wait(lambda: not _tagged(tag), 10), f"workers outlived the driver: {_tagged(tag)}"
    finally:
        for proc in _tagged(tag):
            proc.kill()
        if driver.poll() is None:
            driver.kill()
    assert not out.exists()  # nothing half-written at OUT
    resumed = subprocess.run([*cmd, "--resume"], env=env, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert (out / "meta" / "info.json").exists()
    shutil.rmtree(out)
