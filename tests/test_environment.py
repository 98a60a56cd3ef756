"""The environment: the versions the code needs, and exactly one OpenCV. An install made
another way than ``make setup`` passes when it satisfies ``pyproject.toml``; the one ``make``
builds must also match the committed lock."""

from __future__ import annotations

import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"
REMOVED_ON_PURPOSE = {"opencv-python"}  # robosuite's GUI OpenCV; see the Makefile
MADE_BY_MAKE = Path(sys.prefix) / ".setup-stamp"  # the Makefile's stamp in its .venv


def locked_versions() -> dict[str, str]:
    pins = {}
    for line in LOCK.read_text().splitlines():
        match = re.match(r"^([A-Za-z0-9_.\-]+)==([^\s;]+)", line)
        if match:
            pins[match[1].lower().replace("_", "-")] = match[2]
    return pins


def declared_requirements() -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return [
        Requirement(r) for r in project["dependencies"] + project["optional-dependencies"]["dev"]
    ]


def test_installed_versions_satisfy_what_the_code_declares():
    wrong = {}
    for req in declared_requirements():
        installed = metadata.version(req.name)
        if not req.specifier.contains(installed, prereleases=True):
            wrong[req.name] = (installed, str(req.specifier))
    assert wrong == {}
    if MADE_BY_MAKE.exists():  # make setup installs exactly the lock
        pins = locked_versions()
        assert {"lerobot", "robosuite", "mujoco", "duckdb", "ray", "torch"} <= set(pins)
        off_lock = {
            name: (metadata.version(name), version)
            for name, version in pins.items()
            if name not in REMOVED_ON_PURPOSE and metadata.version(name) != version
        }
        assert off_lock == {}


def test_exactly_one_opencv_with_what_the_trackers_use():
    import cv2

    installed = {d.metadata["Name"].lower() for d in metadata.distributions()}
    opencvs = sorted(n for n in installed if n.startswith("opencv"))
    assert len(opencvs) == 1, opencvs  # two builds both write cv2/: one breaks the other
    assert hasattr(cv2, "calcOpticalFlowPyrLK") and hasattr(cv2, "DISOpticalFlow_create")
    if MADE_BY_MAKE.exists():
        assert opencvs == ["opencv-python-headless"]


def test_every_package_folder_installs_under_the_demoforge_namespace():
    """pyproject.toml lists every package (a new subpackage left out would be missing from an
    install) and maps the design's folders under ``demoforge``: no generic top-level name."""
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {"demoforge.pipelines": "pipelines", "demoforge.extractors": "extractors"}
    assert setuptools["package-dir"] == folders | {
        "demoforge.labelers": "labelers",
        "demoforge.evaluators": "evaluators",
        "demoforge.data_cards": "data_cards",
    }
    found = {"demoforge"}
    for package, folder in setuptools["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            parts = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((package, *parts)))
    assert set(setuptools["packages"]) == found
    top_level = metadata.distribution("demoforge").read_text("top_level.txt") or "demoforge"
    assert top_level.split() == ["demoforge"]
