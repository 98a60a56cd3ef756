"""Loading an episode's MuJoCo model, with asset paths rewritten to this machine.

RoboCasa (and robosuite) bake the collecting machine's absolute asset paths into the saved
XML. We rewrite every ``file="..."`` whose path contains ``robosuite/models/assets/`` or
``robocasa/models/assets/`` to the locally installed package's asset folder.

Replay loads a kinematic copy of the model (``kinematic_spec``: MuJoCo's ``MjSpec`` editing
API drops what only changes how the model looks and collides), and keeps compiled models in
a bounded cache keyed by the digest of their XML (``ModelCache``): episodes that share a
model (robosuite, robomimic, LIBERO: one per task) compile it once.
"""

from __future__ import annotations

import functools
import gzip
import importlib.util
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco

from demoforge.cache import BoundedCache, digest
from demoforge.errors import DemoforgeError

_FILE_ATTR = re.compile(r'file="([^"]+)"')
_PACKAGES_WITH_ASSETS = ("robosuite", "robocasa")


class SceneError(DemoforgeError, ValueError):
    """An episode's model could not be loaded."""


@functools.cache
def _asset_roots() -> tuple[tuple[str, Path], ...]:
    roots = []
    for package in _PACKAGES_WITH_ASSETS:
        spec = importlib.util.find_spec(package)
        if spec and spec.submodule_search_locations:
            base = Path(next(iter(spec.submodule_search_locations)))
            roots.append((f"{package}/models/assets/", base / "models" / "assets"))
    return tuple(roots)


def local_asset_roots() -> dict[str, Path]:
    """``{"robosuite/models/assets/": <local dir>, ...}`` for the packages installed here."""
    return dict(_asset_roots())


def rewrite_asset_paths(
    xml: str, roots: dict[str, Path] | None = None, check: bool = True
) -> tuple[str, list[str]]:
    """Return the XML with asset paths rewritten to ``roots`` and the list of missing files
    (absolute paths that do not exist; not looked for when ``check`` is False)."""
    markers = [(m, str(r)) for m, r in (_asset_roots() if roots is None else roots.items())]
    missing: list[str] = []

    def _rewrite(match: re.Match) -> str:
        path = match.group(1)
        for marker, root in markers:
            at = path.replace("\\", "/").rfind(marker)
            if at >= 0:
                path = str(Path(root) / path.replace("\\", "/")[at + len(marker) :])
                break
        if check and Path(path).is_absolute() and not Path(path).exists():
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
    return model_text(Path(path).read_bytes(), path)


_TEXTURE_TAG = re.compile(r"<texture\b[^>]*/>")
_MATERIAL_TAG = re.compile(r"<material\b[^>]*/>")
# literal first, so that the search skips ahead (a leading \s tried every whitespace: 5x slower)
_MATERIAL_ATTRIBUTE = re.compile(r'material\s*=\s*"[^"]*"')
_GEOM_TAG = re.compile(r"<geom\b[^>]*>")
_MESH_TAG = re.compile(r"<mesh\b[^>]*/>")
_ATTRIBUTE = re.compile(r'([\w:-]+)\s*=\s*"([^"]*)"')


def _attributes(tag: str) -> dict[str, str]:
    return dict(_ATTRIBUTE.findall(tag))


def _without_attribute(match: re.Match) -> str:
    """A ``material="..."`` match cut out, unless it is the tail of another attribute's name."""
    return "" if match.string[match.start() - 1].isspace() else match.group(0)


def kinematic_text(xml: str, keep: str = "handle") -> str:
    """``xml`` with what ``kinematic_xml`` drops cut out of the text itself, no XML tree
    built: every ``<texture/>``, every ``<material/>`` and ``material="..."`` (looks only: a
    fifth of the parse of a robosuite scene), every self-closing mesh geom (``type="mesh"`` or
    a ``mesh`` attribute) whose name lacks ``keep``, and every ``<mesh/>`` asset that no
    remaining geom names (a mesh without a name is known by its file's stem, as MuJoCo knows
    it). A geom, material or mesh written with children is kept, which only costs compile
    time."""
    xml = _TEXTURE_TAG.sub("", xml)
    xml = _MATERIAL_ATTRIBUTE.sub(_without_attribute, _MATERIAL_TAG.sub("", xml))
    used: set[str | None] = set()

    def geom(match: re.Match) -> str:
        tag = match.group(0)
        if "mesh" not in tag:  # most geoms are primitives: no attributes to parse
            return tag
        attributes = _attributes(tag)
        is_mesh = attributes.get("type") == "mesh" or "mesh" in attributes
        if tag.endswith("/>") and is_mesh and keep not in attributes.get("name", "").lower():
            return ""
        used.add(attributes.get("mesh"))
        return tag

    xml = _GEOM_TAG.sub(geom, xml)

    def mesh(match: re.Match) -> str:
        attributes = _attributes(match.group(0))
        name = attributes.get("name") or Path(attributes.get("file", "")).stem
        return match.group(0) if not name or name in used else ""

    return _MESH_TAG.sub(mesh, xml)


# Replay runs only mj_kinematics, which needs a small stack and no constraint arena. robosuite
# sizes its arena for njmax = nconmax = 5000 (1.3 GB of address space per MjData); a process
# caching tens of those in adjacent mappings could no longer fork (Linux's heuristic overcommit
# refuses any one mapping larger than RAM, and the kernel merges adjacent ones).
KINEMATIC_ARENA_BYTES = 32 << 20


def kinematic_spec(
    xml: str, keep: str = "handle", roots: dict[str, Path] | None = None
) -> mujoco.MjSpec:
    """The kinematic copy of ``xml`` as an ``MjSpec``: ``kinematic_text`` of it with asset
    paths rewritten to ``roots``, parsed by MuJoCo, any material left (one written with
    children) without textures, masses and inertias bounded (bodies left without geoms still
    compile), an arena of ``KINEMATIC_ARENA_BYTES``. Same joints, qpos addresses, body, site
    and kept-geom frames as the full model; no Python XML tree (``kinematic_xml``, the former
    route, took twice as long)."""
    text, _ = rewrite_asset_paths(kinematic_text(xml, keep), roots, check=False)
    spec = mujoco.MjSpec.from_string(text)
    for material in spec.materials:
        material.textures = [""] * len(material.textures)
    spec.compiler.boundmass = 1e-6
    spec.compiler.boundinertia = 1e-9
    spec.memory = KINEMATIC_ARENA_BYTES
    return spec


def _missing_spec_files(spec: mujoco.MjSpec) -> list[str]:
    """Absolute asset paths the spec still reads that do not exist on this machine."""
    files = [a.file for group in (spec.meshes, spec.hfields, spec.skins) for a in group]
    return [f for f in files if f and Path(f).is_absolute() and not Path(f).exists()]


def _missing_error(path: Path, missing: list[str]) -> SceneError:
    shown = "\n  ".join(sorted(set(missing))[:20])
    return SceneError(
        f"{path}: {len(set(missing))} asset file(s) not found on this machine "
        f"(install robosuite/robocasa assets):\n  {shown}"
    )


def compile_model(
    xml: str, path: Path, roots: dict[str, Path] | None = None, kinematic: bool = True
) -> mujoco.MjModel:
    """Compile the model text ``xml`` (read from ``path``, named in errors) with asset paths
    rewritten to ``roots``; ``kinematic=True`` compiles ``kinematic_spec`` of it."""
    try:
        if not kinematic:
            xml, missing = rewrite_asset_paths(xml, roots)
            if missing:
                raise _missing_error(path, missing)
            return mujoco.MjModel.from_xml_string(xml)
        spec = kinematic_spec(xml, roots=roots)
        missing = _missing_spec_files(spec)
        if missing:
            raise _missing_error(path, missing)
        return spec.compile()
    except ValueError as exc:
        if isinstance(exc, SceneError):
            raise
        raise SceneError(f"{path}: MuJoCo cannot compile the model: {exc}") from exc


class ModelCache:
    """Compiled models by the blake2b digest of their XML text (plus the asset roots and the
    kinematic flag), least recently used dropped beyond ``size`` entries. A cached ``MjModel``
    is shared: callers must not write to it (replay only reads it).

    ``get_file`` also remembers which text each model file's bytes hold, so that the copies
    of one file (episodes that share a model) are neither decompressed nor hashed as text
    again; files that differ only in their gzip header still meet at the text."""

    def __init__(self, size: int = 32) -> None:
        self.cache: BoundedCache[str, mujoco.MjModel] = BoundedCache(size)
        self.texts: BoundedCache[str, str] = BoundedCache(4 * size)  # file digest -> text's

    def get(
        self, xml: str, path: Path, roots: dict[str, Path] | None, kinematic: bool
    ) -> mujoco.MjModel:
        key = self._key(digest(xml.encode()), roots, kinematic)
        return self.cache.get(key, lambda: compile_model(xml, path, roots, kinematic))

    def get_file(
        self, raw: bytes, path: Path, roots: dict[str, Path] | None, kinematic: bool
    ) -> mujoco.MjModel:
        """The model of the file at ``path`` whose bytes are ``raw`` (see ``model_text``); the
        text is decoded only when this file's bytes or its model are not cached."""
        text = functools.cache(lambda: model_text(raw, path))
        text_digest = self.texts.get(digest(raw), lambda: digest(text().encode()))
        key = self._key(text_digest, roots, kinematic)
        return self.cache.get(key, lambda: compile_model(text(), path, roots, kinematic))

    @staticmethod
    def _key(text_digest: str, roots: dict[str, Path] | None, kinematic: bool) -> str:
        return digest(text_digest, sorted((roots or {}).items()), kinematic)

    @property
    def hits(self) -> int:
        return self.cache.hits

    @property
    def misses(self) -> int:
        return self.cache.misses

    @property
    def models(self) -> dict[str, mujoco.MjModel]:
        return self.cache.values

    def clear(self) -> None:
        self.cache.clear()
        self.texts.clear()


MODEL_CACHE = ModelCache()  # per process: each worker keeps its own


def load_model(
    path: Path,
    roots: dict[str, Path] | None = None,
    kinematic: bool = True,
    cache: ModelCache | None = MODEL_CACHE,
) -> mujoco.MjModel:
    """Load an episode's model with asset paths rewritten; errors name the file and assets.

    ``kinematic=True`` (the default, for replay) loads ``kinematic_spec`` of it: same joints,
    body and site frames, a fraction of the compile time. ``cache`` (None: compile afresh)
    returns the model already compiled from the same XML, shared and read-only.
    """
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise SceneError(f"{path}: cannot read model XML: {exc}") from exc
    if cache is None:
        return compile_model(model_text(raw, path), path, roots, kinematic)
    return cache.get_file(raw, path, roots, kinematic)


def model_text(raw: bytes, path: Path) -> str:
    """The XML text of a model file's bytes ``raw`` (gzipped when ``path`` ends in .gz);
    an error names the file."""
    try:
        text = (gzip.decompress(raw) if Path(path).suffix == ".gz" else raw).decode("utf-8")
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read model XML: {exc}") from exc
    return text.replace("\r\n", "\n").replace("\r", "\n")  # as text mode reads it


def load_model_reference(path: Path, roots: dict[str, Path] | None = None) -> mujoco.MjModel:
    """The kinematic model as it was built before ``kinematic_spec``: ``kinematic_xml``
    (ElementTree) and ``MjModel.from_xml_string``, uncached. The reference that tests and
    benchmarks compare the spec route against."""
    try:
        xml = kinematic_xml(read_model_xml(path))
    except (OSError, EOFError, UnicodeDecodeError, ET.ParseError) as exc:
        raise SceneError(f"{path}: cannot read model XML: {exc}") from exc
    xml, missing = rewrite_asset_paths(xml, roots)
    if missing:
        raise _missing_error(path, missing)
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as exc:
        raise SceneError(f"{path}: MuJoCo cannot compile the model: {exc}") from exc
