"""Loading an episode's MuJoCo model, with asset paths rewritten to this machine.

RoboCasa (and robosuite) bake the collecting machine's absolute asset paths into the saved
XML. We rewrite every ``file="..."`` whose path contains ``robosuite/models/assets/`` or
``robocasa/models/assets/`` to the locally installed package's asset folder.
"""

from __future__ import annotations

import gzip
import importlib.util
import re
from pathlib import Path

import mujoco

_FILE_ATTR = re.compile(r'file="([^"]+)"')
_PACKAGES_WITH_ASSETS = ("robosuite", "robocasa")


class SceneError(ValueError):
    """An episode's model could not be loaded."""


def local_asset_roots() -> dict[str, Path]:
    """``{"robosuite/models/assets/": <local dir>, ...}`` for the packages installed here."""
    roots = {}
    for package in _PACKAGES_WITH_ASSETS:
        spec = importlib.util.find_spec(package)
        if spec and spec.submodule_search_locations:
            base = Path(next(iter(spec.submodule_search_locations)))
            roots[f"{package}/models/assets/"] = base / "models" / "assets"
    return roots


def rewrite_asset_paths(xml: str, roots: dict[str, Path] | None = None) -> tuple[str, list[str]]:
    """Return the XML with asset paths rewritten to ``roots`` and the list of missing files."""
    roots = local_asset_roots() if roots is None else roots
    missing: list[str] = []

    def _rewrite(match: re.Match) -> str:
        path = match.group(1)
        for marker, root in roots.items():
            at = path.replace("\\", "/").rfind(marker)
            if at >= 0:
                path = str(root / path.replace("\\", "/")[at + len(marker) :])
                break
        if Path(path).is_absolute() and not Path(path).exists():
            missing.append(path)
        return f'file="{path}"'

    return _FILE_ATTR.sub(_rewrite, xml), missing


def read_model_xml(path: Path) -> str:
    """The text of ``model.xml`` or ``model.xml.gz``."""
    if path.suffix == ".gz":
        with gzip.open(path, "rt", encoding="utf-8") as f:
            return f.read()
    return path.read_text(encoding="utf-8")


def load_model(path: Path, roots: dict[str, Path] | None = None) -> mujoco.MjModel:
    """Load an episode's model with asset paths rewritten; errors name the file and assets."""
    try:
        xml = read_model_xml(path)
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read model XML: {exc}") from exc
    xml, missing = rewrite_asset_paths(xml, roots)
    if missing:
        shown = "\n  ".join(sorted(set(missing))[:20])
        raise SceneError(
            f"{path}: {len(set(missing))} asset file(s) not found on this machine "
            f"(install robosuite/robocasa assets):\n  {shown}"
        )
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as exc:
        raise SceneError(f"{path}: MuJoCo cannot compile the model: {exc}") from exc
