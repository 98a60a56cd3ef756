"""Loading an episode's MuJoCo model, with asset paths rewritten to this machine.

RoboCasa (and robosuite) bake the collecting machine's absolute asset paths into the saved
XML. We rewrite every ``file="..."`` whose path contains ``robosuite/models/assets/`` or
``robocasa/models/assets/`` to the locally installed package's asset folder.
"""

from __future__ import annotations

import gzip
import importlib.util
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco

from demoforge.errors import DemoforgeError

_FILE_ATTR = re.compile(r'file="([^"]+)"')
_PACKAGES_WITH_ASSETS = ("robosuite", "robocasa")


class SceneError(DemoforgeError, ValueError):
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


def kinematic_xml(xml: str, keep: str = "handle") -> str:
    """The XML reduced to what forward kinematics reads: bodies, joints, sites and the geoms
    whose names contain ``keep``; textures, the other mesh geoms and the meshes no geom uses are dropped.

    Textures and meshes only change how a model looks and collides, yet decoding textures and
    building mesh hulls is almost all of the compile time of a robosuite/RoboCasa scene (about
    0.8 s of 0.9 s for the Door). Body masses are bounded so that bodies left without geoms
    still compile; joint layout, body frames and site frames are unchanged.
    """
    root = ET.fromstring(xml)
    for asset in root.iter("asset"):
        for texture in asset.findall("texture"):
            asset.remove(texture)
        for material in asset.findall("material"):
            material.attrib.pop("texture", None)
    for parent in root.iter():
        for geom in parent.findall("geom"):
            is_mesh = geom.get("type") == "mesh" or "mesh" in geom.attrib
            if is_mesh and keep not in (geom.get("name") or "").lower():
                parent.remove(geom)
    used = {geom.get("mesh") for geom in root.iter("geom")}
    for asset in root.iter("asset"):
        for mesh in asset.findall("mesh"):
            if mesh.get("name") not in used:
                asset.remove(mesh)
    compiler = root.find("compiler")
    if compiler is None:
        compiler = ET.SubElement(root, "compiler")
    compiler.set("boundmass", "1e-6")
    compiler.set("boundinertia", "1e-9")
    return ET.tostring(root, encoding="unicode")


def read_model_xml(path: Path) -> str:
    """The text of ``model.xml`` or ``model.xml.gz``."""
    if path.suffix == ".gz":
        with gzip.open(path, "rt", encoding="utf-8") as f:
            return f.read()
    return path.read_text(encoding="utf-8")


def load_model(
    path: Path, roots: dict[str, Path] | None = None, kinematic: bool = True
) -> mujoco.MjModel:
    """Load an episode's model with asset paths rewritten; errors name the file and assets.

    ``kinematic=True`` (the default, for replay) loads ``kinematic_xml`` of it: same joints,
    body and site frames, a fraction of the compile time.
    """
    try:
        xml = read_model_xml(path)
        if kinematic:
            xml = kinematic_xml(xml)
    except (OSError, EOFError, UnicodeDecodeError, ET.ParseError) as exc:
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
