"""A config field is the one place an option exists: its type, default, choices and help.

Pipeline configs are dataclasses whose fields are declared with ``option(...)``. Everything
else is derived from those declarations, never written again:

- the command line (``pipelines.cli.derive`` builds each command's parameters from them);
- the provenance command on a card (``command_line``), which parses back to the same config;
- the resume fingerprint (``options_fingerprint``): every field but those that only say where
  or how the work runs (``execution=True``) and the paths (whose contents a pipeline digests);
- the inputs and outputs the output guard checks (``role``: ``pipelines.machinery.guard``).

Nested config fields (an env, an executor, discovery overrides) are flattened: their fields are
options of the command too. A field with ``variants`` picks its config class by name (``--env
cabinet``). Values the command line writes as text use a ``Codec`` (episode specs, lists).

This module imports no other part of demoforge but its errors, so that the libraries
(evaluators, extractors) can declare their configs' options too.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shlex
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

from demoforge.errors import OptionError

OPTIONS_VERSION = 1  # bump when a fingerprint's meaning changes: old partial work is refused
META = "demoforge.option"
ROLE = "role"
INPUT, OUTPUT = "input", "output"


@dataclass(frozen=True)
class Codec:
    """How a value is written on the command line: ``parse(text) -> value`` and
    ``render(value) -> text`` (``render(parse(t))`` parses back to the same value)."""

    parse: Callable[[Any], Any]
    render: Callable[[Any], Any]
    metavar: str = "TEXT"
    multiple: bool = False  # a repeatable option: parse takes, render gives, a list of texts


@dataclass(frozen=True)
class Option:
    """The command-line side of a config field (kept in the field's metadata)."""

    help: str = ""
    flag: str | None = None  # the option's name without dashes; default: the field's
    off_flag: str | None = None  # a bool's negative flag (default: --no-FLAG)
    short: str | None = None  # a one-letter alias, e.g. "q" for -q
    positional: bool = False
    minimum: float | None = None
    choices: Callable[[], Sequence[str]] | None = None  # read from the registry that owns them
    codec: Codec | None = None
    execution: bool = False  # where or how the work runs, not what it makes
    variants: Mapping[str, type] | None = None  # a nested config whose class is picked by name
    cli: bool = True  # False: set by code (the demo, a library), not on the command line
    fingerprinted: bool = True  # False: what stands for it in a fingerprint is added by code


def option(
    default: Any = MISSING,
    help: str = "",
    *,
    default_factory: Any = MISSING,
    role: str | None = None,
    parse: Callable[[Any], list[Path]] | None = None,
    **cli: Any,
) -> Any:
    """A config field with its option: ``help``, and ``Option``'s other fields as keywords.
    ``role`` (``INPUT``/``OUTPUT``) and ``parse`` (a value -> its paths, e.g. a policy spec)
    declare the paths the output guard checks."""
    metadata = {META: Option(help=help, **cli), ROLE: role, "parse": parse}
    return field(default=default, default_factory=default_factory, metadata=metadata)


def input_path(default: Any = MISSING, help: str = "", **cli: Any) -> Any:
    """A config field the command reads (``parse``: maps a value such as a policy spec to
    paths)."""
    return option(default, help, role=INPUT, **cli)


def output_path(default: Any = MISSING, help: str = "", **cli: Any) -> Any:
    """A config field the command writes (a folder or a file)."""
    return option(default, help, role=OUTPUT, **cli)


def option_of(f: dataclasses.Field) -> Option | None:
    return f.metadata.get(META)


@dataclass(frozen=True)
class Param:
    """One command-line parameter: the field it sets, at ``path`` (attribute names from the
    root config)."""

    name: str  # the Python name of the parameter (the flag with underscores)
    path: tuple[str, ...]
    field: dataclasses.Field
    option: Option
    annotation: Any  # the field's resolved type

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    @property
    def off_flag(self) -> str:
        """A bool option's negative flag."""
        return "--" + (self.option.off_flag or "no-" + self.name).replace("_", "-")


def _default(f: dataclasses.Field) -> Any:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return MISSING


def params(cls: type) -> list[Param]:
    """The command-line parameters of config class ``cls``, nested configs flattened, in field
    order. Names are unique across the nesting (a clash is a bug of the config)."""
    found: dict[str, Param] = {}
    for param in _walk(cls, ()):
        if param.name in found and found[param.name].path != param.path:
            raise TypeError(f"{cls.__name__}: option --{param.name} is declared twice")
        found.setdefault(param.name, param)
    return list(found.values())


def _walk(cls: type, path: tuple[str, ...]) -> Iterator[Param]:
    hints = typing.get_type_hints(cls)
    for f in fields(cls):
        opt = option_of(f)
        if not f.init or (opt is not None and not opt.cli):
            continue
        annotation = hints[f.name]
        if opt is not None and opt.variants:
            yield Param(opt.flag or f.name, (*path, f.name), f, opt, str)
            for variant in opt.variants.values():
                yield from _walk(variant, (*path, f.name))
        elif opt is None and isinstance(annotation, type) and is_dataclass(annotation):
            yield from _walk(annotation, (*path, f.name))
        elif opt is not None:
            yield Param(opt.flag or f.name, (*path, f.name), f, opt, annotation)


def variant_name(param: Param, value: Any) -> str:
    """The name under which ``value``'s class is registered in a variants parameter."""
    return next(k for k, c in param.option.variants.items() if type(value) is c)


def default_of(param: Param) -> Any:
    """The parameter's default, as its field declares it (variants: the name of the default
    variant)."""
    value = _default(param.field)
    if param.option.variants and value is not MISSING:
        return variant_name(param, value)
    return value


def value_of(cfg: Any, param: Param) -> Any:
    """The parameter's value in config ``cfg`` (``MISSING`` where its variant lacks it;
    variants: the name of the chosen class)."""
    value = cfg
    for name in param.path:
        if not hasattr(value, name):
            return MISSING
        value = getattr(value, name)
    return variant_name(param, value) if param.option.variants else value


def build(cls: type, values: Mapping[str, Any]) -> Any:
    """The config ``cls`` from parameter values by name (missing ones keep their defaults;
    nested configs and variants are built from their own parameters)."""
    by_path = {p.path: p for p in params(cls)}
    return _build(cls, (), values, by_path)


def _build(cls: type, path: tuple, values: Mapping[str, Any], by_path: dict) -> Any:
    kwargs = {}
    hints = typing.get_type_hints(cls)
    for f in fields(cls):
        here, opt = (*path, f.name), option_of(f)
        param = by_path.get(here)
        if not f.init or (opt is not None and not opt.cli):
            continue
        if opt is not None and opt.variants:
            name = values.get(param.name)
            variant = opt.variants[name] if name is not None else type(_default(f))
            kwargs[f.name] = _build(variant, here, values, by_path)
        elif opt is None and isinstance(hints[f.name], type) and is_dataclass(hints[f.name]):
            kwargs[f.name] = _build(hints[f.name], here, values, by_path)
        elif param is not None and values.get(param.name, MISSING) is not MISSING:
            kwargs[f.name] = values[param.name]
    _refuse_foreign(cls, path, values, by_path)
    return cls(**kwargs)


def _refuse_foreign(cls: type, path: tuple, values: Mapping[str, Any], by_path: dict) -> None:
    """An option of another variant given away from its default (``--use-latch`` with
    ``--env cabinet``) is an error, not silently dropped."""
    own = {f.name for f in fields(cls)}
    for here, param in by_path.items():
        if here[:-1] != path or here[-1] in own or param.name not in values:
            continue
        if values[param.name] != _default(param.field):
            raise OptionError(f"{param.flag} does not apply to this {path[-1]} ({cls.__name__})")


def render_value(param: Param, value: Any) -> str:
    """The text of a value on the command line."""
    if param.option.codec is not None:
        return param.option.codec.render(value)
    return str(value)


def command_line(command: str, cfg: Any) -> str:
    """The ``demoforge`` command line that redoes the step of config ``cfg``: positional
    parameters, then every option away from its default (execution options left out: the
    result does not depend on them), shell-quoted."""
    words = ["demoforge", *command.split()]
    flags: list[str] = []
    for param in params(type(cfg)):
        value = value_of(cfg, param)
        if value is MISSING or param.option.execution:
            continue
        if param.option.positional and isinstance(value, list | tuple):
            words += [str(item) for item in value]
        elif param.option.positional:
            words.append(render_value(param, value))
        elif value != default_of(param):
            flags += _flag_words(param, value)
    return " ".join(shlex.quote(w) for w in [*words, *flags])


def _flag_words(param: Param, value: Any) -> list[str]:
    codec = param.option.codec
    if codec is not None and codec.multiple:
        return [w for text in codec.render(value) for w in (param.flag, text)]
    if isinstance(value, bool) and codec is None:
        return [param.flag if value else param.off_flag]
    if value is None:
        raise OptionError(f"{param.flag}: None cannot be written on the command line")
    if isinstance(value, list | tuple) and param.option.codec is None:
        return [w for item in value for w in (param.flag, str(item))]
    return [param.flag, render_value(param, value)]


def options_fingerprint(cfg: Any) -> dict:
    """Every field of ``cfg`` (nested ones flattened by name) as JSON values, with the
    version: what a resume must find unchanged. Execution options and paths are left out:
    results do not depend on where the work runs, and a pipeline adds its inputs' content
    digests."""
    out: dict[str, Any] = {"options_version": OPTIONS_VERSION}
    for name, f, value in _all_fields(cfg):
        opt = option_of(f)
        if opt is not None and (opt.execution or not opt.fingerprinted):
            continue
        if f.metadata.get(ROLE) is not None:
            continue
        out[name] = json.loads(json.dumps(value, default=_jsonable))
    return out


def _all_fields(cfg: Any) -> Iterator[tuple[str, dataclasses.Field, Any]]:
    for f in fields(cfg):
        value, opt = getattr(cfg, f.name), option_of(f)
        if is_dataclass(value) and not isinstance(value, type):
            if opt is not None and opt.variants:
                yield (
                    opt.flag or f.name,
                    f,
                    next(k for k, c in opt.variants.items() if type(value) is c),
                )
            yield from _all_fields(value)
        else:
            yield f.name, f, value


def _jsonable(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if is_dataclass(value):
        return dataclasses.asdict(value)
    if isinstance(value, set | frozenset):
        return sorted(value)
    return repr(value)


# --- codecs shared by the configs ---------------------------------------------------------

_RANGE = re.compile(r"^(\d+)(?:-(\d+))?$")


MAX_EPISODES = 10_000_000  # an episode list is expanded: a larger index is a typo, not data


def parse_episode_spec(spec: str | None) -> list[int] | None:
    """``"0,3,5-9"`` -> ``[0, 3, 5, 6, 7, 8, 9]``; None or empty -> None (all episodes).

    Each part is ``N`` or ``LO-HI`` with ``LO <= HI``, both non-negative integers."""
    if spec is None or not spec.strip():
        return None
    out: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        match = _RANGE.match(part)
        if not match:
            raise OptionError(
                f"bad episode spec {spec!r}: {part!r} is not N or LO-HI (e.g. 0,3,5-9)"
            )
        lo = int(match[1])
        hi = int(match[2]) if match[2] is not None else lo
        if hi < lo:
            raise OptionError(f"bad episode spec {spec!r}: range {part!r} ends before it starts")
        if hi >= MAX_EPISODES:
            raise OptionError(
                f"bad episode spec {spec!r}: {hi} is beyond the {MAX_EPISODES:,} episodes a "
                "dataset can hold here"
            )
        out.update(range(lo, hi + 1))
    return sorted(out)


def render_episode_spec(episodes: Sequence[int] | None) -> str:
    """``[0, 1, 2, 3, 7]`` -> ``"0-3,7"`` (sorted, runs as ranges): the form
    ``parse_episode_spec`` reads."""
    ordered = sorted(set(episodes or ()))
    parts, start = [], None
    for i, ep in enumerate(ordered):
        start = ep if start is None else start
        if i + 1 == len(ordered) or ordered[i + 1] != ep + 1:
            parts.append(str(start) if start == ep else f"{start}-{ep}")
            start = None
    return ",".join(parts)


def parse_names(text: str) -> tuple[str, ...]:
    """``"agentview, robot0_eye_in_hand"`` -> ``("agentview", "robot0_eye_in_hand")``."""
    return tuple(name.strip() for name in text.split(",") if name.strip())


def parse_key_values(items: Sequence[str]) -> dict[str, Any]:
    """``["optimizer_lr=3e-4", "use_vae=false"]`` -> ``{"optimizer_lr": 3e-4, "use_vae":
    False}``: values parse as JSON (numbers, true/false, null, lists), else stay strings."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise OptionError(f"bad KEY=VALUE {item!r}: expected e.g. optimizer_lr=3e-4")
        try:
            out[key.strip()] = json.loads(text)
        except json.JSONDecodeError:
            out[key.strip()] = text
    return out


def render_key_values(values: Mapping[str, Any]) -> list[str]:
    """``{"optimizer_lr": 0.0003}`` -> ``["optimizer_lr=0.0003"]`` (values as JSON)."""
    return [f"{key}={json.dumps(value)}" for key, value in values.items()]


KEY_VALUES = Codec(parse_key_values, render_key_values, "KEY=VALUE", multiple=True)
EPISODES = Codec(parse_episode_spec, render_episode_spec, "EPISODES")
EPISODE_LIST = Codec(lambda text: parse_episode_spec(text) or [], render_episode_spec, "EPISODES")
NAMES = Codec(parse_names, ",".join, "A,B")
