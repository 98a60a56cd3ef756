"""The environment ``make setup`` builds: the committed lock decides every version, and exactly
one OpenCV (the headless build) is installed on purpose."""

from __future__ import annotations

import re
from importlib import metadata
from pathlib import Path

LOCK = Path(__file__).resolve().parents[1] / "requirements.lock"
REMOVED_ON_PURPOSE = {"opencv-python"}  # robosuite's GUI OpenCV; see the Makefile


def locked_versions() -> dict[str, str]:
    pins = {}
    for line in LOCK.read_text().splitlines():
        match = re.match(r"^([A-Za-z0-9_.\-]+)==([^\s;]+)", line)
        if match:
            pins[match[1].lower().replace("_", "-")] = match[2]
    return pins


def test_installed_versions_are_the_locked_ones():
    pins = locked_versions()
    assert {"lerobot", "robosuite", "mujoco", "duckdb", "ray", "torch"} <= set(pins)
    wrong = {}
    for name, version in pins.items():
        if name in REMOVED_ON_PURPOSE:
            continue
        installed = metadata.version(name)
        if installed != version:
            wrong[name] = (installed, version)
    assert wrong == {}


def test_exactly_one_opencv_the_headless_build():
    import cv2

    installed = {d.metadata["Name"].lower() for d in metadata.distributions()}
    opencvs = sorted(n for n in installed if n.startswith("opencv"))
    assert opencvs == ["opencv-python-headless"]
    assert cv2.__version__ == locked_versions()["opencv-python-headless"].rsplit(".", 1)[0]
    assert hasattr(cv2, "calcOpticalFlowPyrLK") and hasattr(cv2, "DISOpticalFlow_create")
