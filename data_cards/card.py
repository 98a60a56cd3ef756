"""Rendering a Hugging Face-style dataset card from a dataset's files.

Everything a card says comes from two sources, so the card can always be regenerated:
``meta/info.json`` (features, episodes, frames, fps) and ``meta/demoforge.json`` (description,
feature definitions, conventions, limitations and the provenance chain, appended to by each
demoforge step that writes the dataset).
"""

from __future__ import annotations

import json
import platform
import re
import shlex
import sys
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

import jinja2
import yaml

from demoforge.errors import InputError
from demoforge.evaluators.criteria import DEFAULT_THRESHOLD
from demoforge.extractors.state_layout import declared_names

CARD_META = Path("meta") / "demoforge.json"
_TEMPLATE = Path(__file__).parent / "templates" / "dataset_card.md"
_TRACKED_PACKAGES = ("demoforge", "lerobot", "robosuite", "mujoco", "numpy", "torch")


@dataclass
class ProvenanceStep:
    """One step that wrote or changed the dataset."""

    step: str
    command: str
    parameters: dict
    input_fingerprint: str | None = None
    figures: dict = field(default_factory=dict)
    version: str = ""
    versions: dict = field(default_factory=dict)
    time: str = ""
    seconds: float | None = None  # wall time of the step

    def __post_init__(self) -> None:
        self.version = self.version or package_version("demoforge")
        self.versions = self.versions or tool_versions()
        self.time = self.time or datetime.now(UTC).isoformat(timespec="seconds")


@dataclass
class FeatureDoc:
    units: str = ""
    definition: str = ""


@dataclass
class CardMeta:
    """The card's hand-written parts, stored in ``meta/demoforge.json``."""

    title: str
    description: str
    feature_docs: dict[str, FeatureDoc] = field(default_factory=dict)
    conventions: list[str] = field(default_factory=list)
    limitations: list[str] = field(default_factory=list)
    summary_extra: dict[str, str] = field(default_factory=dict)
    provenance: list[ProvenanceStep] = field(default_factory=list)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)

    @classmethod
    def from_json(cls, text: str) -> CardMeta:
        raw = json.loads(text)
        raw["feature_docs"] = {k: FeatureDoc(**v) for k, v in raw.get("feature_docs", {}).items()}
        raw["provenance"] = [ProvenanceStep(**p) for p in raw.get("provenance", [])]
        return cls(**raw)


def package_version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "unknown"


def tool_versions() -> dict[str, str]:
    versions = {name: package_version(name) for name in _TRACKED_PACKAGES}
    versions["python"] = platform.python_version()
    return versions


def command_line() -> str:
    return " ".join(shlex.quote(a) for a in ["demoforge", *sys.argv[1:]])


def cli_command(subcommand: str, *arguments: object, **options: object) -> str:
    """The ``demoforge`` command line that redoes one step alone: positional ``arguments``,
    then ``--option value`` for every option (``True`` as a bare flag; None and False left
    out; underscores as dashes), shell-quoted."""
    words = ["demoforge", *subcommand.split(), *map(str, arguments)]
    for name, value in options.items():
        flag = "--" + name.replace("_", "-")
        if value is None or value is False:
            continue
        words += [flag] if value is True else [flag, str(value)]
    return " ".join(shlex.quote(w) for w in words)


def read_card_meta(root: Path) -> CardMeta | None:
    """The card's stored parts, None when the dataset has none; a damaged file is an error
    naming it."""
    path = Path(root) / CARD_META
    if not path.exists():
        return None
    try:
        return CardMeta.from_json(path.read_text(encoding="utf-8"))
    except (ValueError, TypeError, AttributeError, KeyError) as exc:  # JSON, UTF-8, fields
        raise InputError(f"{path}: not a demoforge card file ({exc})") from exc


def write_card_meta(root: Path, meta: CardMeta) -> None:
    (Path(root) / CARD_META).write_text(meta.to_json(), encoding="utf-8")


SUCCESS_OPENNESS = DEFAULT_THRESHOLD  # the task's success: target door >= 0.9 of its range
SUCCESS_SOURCES = {
    "ep_meta": "`success` in extras/episode_*/ep_meta.json",
    "openness": f"`observation.door_openness` >= {SUCCESS_OPENNESS} at the last frame",
    "next.success": "`next.success` at the last frame",
}
# the stated task success (target door >= 0.9 after the last action) is recomputed from the
# first of these the data has (the openness observation is read before the last action, so it
# is second); next.success is robosuite's own, weaker flag (hinge > 0.3 rad), shown beside it
TASK_SUCCESS_SOURCES = ("ep_meta", "openness")


@dataclass
class DataFacts:
    """What the data itself says, recomputed by reading it (not ``info.json``).

    feature_shapes: per feature, the shape found in the data files (parquet list lengths,
    video frame height x width x 3). feature_dtypes: per numeric column, its element dtype
    in the data files (``float32``, ``float64``, ``int64``, ``bool``, ...). successes: per ``SUCCESS_SOURCES`` key present in the
    data, (episodes flagged successful, episodes with the flag).
    """

    episodes: int
    frames: int
    feature_shapes: dict[str, tuple[int, ...]]
    successes: dict[str, tuple[int, int]] = field(default_factory=dict)
    feature_dtypes: dict[str, str] = field(default_factory=dict)  # numeric columns' dtypes

    def success_text(self) -> str:
        return "; ".join(
            f"{SUCCESS_SOURCES[k]}: {n}/{total}" for k, (n, total) in self.successes.items()
        )


NUMERIC_DTYPES = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "bool")
_FRACTION = re.compile(r"\((\d+)\s*/\s*(\d+)\)")
_PERCENT = re.compile(r"([0-9.]+)\s*%")


def _stated_success(text: str) -> tuple[int, int] | float | None:
    """``(k, n)`` from a stated ``"... (k/n)"``, else a rate from ``"...%"``, else None."""
    if m := _FRACTION.search(text):
        return int(m.group(1)), int(m.group(2))
    if m := _PERCENT.search(text):
        return float(m.group(1)) / 100.0
    return None


def fact_problems(info: dict, meta: CardMeta | None, facts: DataFacts) -> list[str]:
    """Where the figures a card states (from ``info.json`` and the card meta) disagree with
    the figures recomputed from the data; empty when every one matches."""
    problems = []
    for what, stated, found in (
        ("episodes", info.get("total_episodes"), facts.episodes),
        ("frames", info.get("total_frames"), facts.frames),
    ):
        if stated != found:
            problems.append(f"{what}: the card states {stated}, the data has {found}")
    for key, spec in info.get("features", {}).items():
        if key not in facts.feature_shapes:
            continue
        stated = tuple(int(x) for x in spec.get("shape", ()))
        if stated != facts.feature_shapes[key]:
            problems.append(
                f"feature {key}: the card states shape {list(stated)}, "
                f"the data has {list(facts.feature_shapes[key])}"
            )
    for key, spec in info.get("features", {}).items():
        found = facts.feature_dtypes.get(key)
        if found is not None and spec.get("dtype") in NUMERIC_DTYPES and spec["dtype"] != found:
            problems.append(
                f"feature {key}: the card states dtype {spec['dtype']}, the data has {found}"
            )
    for key, text in (meta.summary_extra if meta else {}).items():
        if "success" in key.lower():
            problems += _success_problems(key, str(text), facts)
    return problems


def _success_problems(key: str, text: str, facts: DataFacts) -> list[str]:
    stated = _stated_success(text)
    if stated is None:
        return []
    source = next((s for s in TASK_SUCCESS_SOURCES if s in facts.successes), None)
    if source is None:
        return [f"{key}: the card states {text}, but the data holds no success flags"]
    n, total = facts.successes[source]
    ok = stated == (n, total) if isinstance(stated, tuple) else abs(stated - n / total) < 5e-4
    if ok:
        return []
    return [f"{key}: the card states {text}, the data has {n}/{total} ({SUCCESS_SOURCES[source]})"]


def dataset_summary(info: dict, tasks: list[str]) -> dict:
    return {
        "episodes": info["total_episodes"],
        "frames": info["total_frames"],
        "fps": info["fps"],
        "robot_type": info.get("robot_type") or "unknown",
        "tasks": tasks,
    }


def front_matter(info: dict) -> dict:
    data_files = "data/*/*.parquet"
    return {
        "license": "apache-2.0",
        "task_categories": ["robotics"],
        "tags": ["LeRobot", "demoforge"],
        "configs": [{"config_name": "default", "data_files": data_files}],
        "codebase_version": info.get("codebase_version"),
    }


def render_card(
    info: dict, tasks: list[str], meta: CardMeta, facts: DataFacts | None = None
) -> str:
    """The README.md text of a dataset with this ``info.json``, tasks and card meta; with
    ``facts``, the success flags found in the data get a row of their own."""
    features = []
    for key, spec in info["features"].items():
        doc = meta.feature_docs.get(key, FeatureDoc())
        names = declared_names(spec)
        features.append(
            {
                "key": key,
                "dtype": spec["dtype"],
                "shape": "x".join(str(s) for s in spec["shape"]),
                "names": ", ".join(map(str, names)) if isinstance(names, list) else "",
                "units": doc.units,
                "definition": doc.definition,
            }
        )
    extra = dict(meta.summary_extra)
    if facts is not None and facts.successes:
        extra["success flags in the data"] = facts.success_text()
    summary = dataset_summary(info, tasks) | {"extra": extra}
    steps = [
        asdict(s)
        | {
            "parameters_json": json.dumps(s.parameters, sort_keys=True),
            "versions_text": ", ".join(f"{k} {v}" for k, v in s.versions.items()),
        }
        for s in meta.provenance
    ]
    template = jinja2.Template(_TEMPLATE.read_text(encoding="utf-8"), keep_trailing_newline=True)
    return template.render(
        front_matter=yaml.safe_dump(front_matter(info), sort_keys=False),
        title=meta.title,
        description=meta.description,
        summary=summary,
        features=features,
        conventions=meta.conventions,
        provenance=steps,
        limitations=meta.limitations,
    )
