"""One source of truth: every command's options come from its config's fields. For every
derived command, the provenance command of a config with every option away from its default
parses back, through the real command line, to that config; the resume fingerprint covers
every option but the execution ones."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest
import typer.main

from demoforge.options import (
    EPISODE_LIST,
    EPISODES,
    KEY_VALUES,
    NAMES,
    Param,
    build,
    command_line,
    default_of,
    options_fingerprint,
    params,
    value_of,
)
from demoforge.pipelines.cli import app
from demoforge.pipelines.cli.derive import COMMANDS, parse_command_line
from demoforge.pipelines.machinery.memory import MEMORY

# option values that the configs refuse together (the cabinet has no latch and no Door texture;
# view shows in one place at a time; a followed video has no state for the IDM)
COMPATIBLE = {
    ("collect", "cabinet"): {"use_latch": False, "visual_shift": "light"},
    ("view", None): {"spawn": False, "serve": None, "web": False},
    ("idm train", None): {"with_state": False},
}
# execution options: a valid value away from the default (with what it needs)
EXECUTION = {
    "executor": {"executor": "ray"},
    "ray_address": {"executor": "ray", "ray_address": "127.0.0.1:6379"},
}


def _codec_value(p: Param) -> Any:
    codec = p.option.codec
    if codec in (EPISODES, EPISODE_LIST):
        return [1, 2, 5]
    if codec is NAMES:
        return ("cam one", "two")
    if codec is MEMORY:
        return 3 * 2**30
    if codec is KEY_VALUES:
        return {"optimizer_lr": 0.0003, "note": "it's [x]", "use_vae": False, "dims": [1, 2]}
    raise AssertionError(f"{p.flag}: no sample value for its codec")


def _away(p: Param, default: Any) -> Any:
    """A value of the parameter that is not its default."""
    if p.option.variants or p.option.choices:
        names = list(p.option.variants or p.option.choices())
        return next(n for n in reversed(names) if n != default)
    if p.option.codec is not None:
        return _codec_value(p)
    kind = p.annotation
    if kind in (bool, bool | None):
        return default is not True
    if kind in (int, int | None):
        return (default if default is not None else p.option.minimum or 0) + 3
    if kind in (float, float | None):
        return (default or 0.0) + 0.25
    if kind in (Path, Path | None):
        return Path(f"/tmp/a dir/{p.name} it's [x]")
    if kind == list[Path]:
        return [Path("/tmp/one"), Path(f"/tmp/a dir/{p.name} it's [x]")]
    if kind in (str, str | None):
        return f'{p.name} it\'s [x] "q"'
    raise AssertionError(f"{p.flag}: no sample value for type {kind}")


def _samples(words: str) -> list[tuple[Any, list[Param]]]:
    """Configs of the command with every non-execution option away from its default (one per
    variant of a variants option), each with the parameters that were set."""
    cls = COMMANDS[words].config
    ps = params(cls)
    variant_params = [p for p in ps if p.option.variants]
    variants = list(variant_params[0].option.variants) if variant_params else [None]
    samples = []
    for variant in variants:
        values, moved = {}, []
        for p in ps:
            if p.option.execution:
                continue
            if p.option.variants:
                values[p.name] = variant
                if variant == default_of(p):
                    continue  # the other variants' samples move it
            else:
                values[p.name] = _away(p, default_of(p))
            moved.append(p)
        values |= COMPATIBLE.get((words, variant), {})
        moved = [p for p in moved if p.name not in COMPATIBLE.get((words, variant), {})]
        samples.append((build(cls, values), moved))
    return samples


@pytest.mark.parametrize("words", sorted(COMMANDS))
def test_provenance_command_parses_back_to_the_config(words):
    for cfg, moved in _samples(words):
        for p in moved:  # the sample really has each option away from its default
            assert value_of(cfg, p) != default_of(p), p.flag
        line = command_line(words, cfg)
        assert line.startswith(f"demoforge {words} ")
        assert parse_command_line(app, line) == cfg, line


def test_every_command_of_the_cli_is_derived_from_a_config():
    """The command registry (what ``demoforge --help`` lists) and the derived commands agree:
    no command declares its options by hand."""

    def leaves(group, prefix=()):
        for name, command in group.commands.items():
            words = (*prefix, name)
            if hasattr(command, "commands"):
                yield from leaves(command, words)
            else:
                yield " ".join(w for w in words if w != "run")

    assert set(leaves(typer.main.get_command(app))) == set(COMMANDS)


RESUMABLE = sorted(w for w, c in COMMANDS.items() if "resume" in {p.name for p in params(c.config)})


def test_the_sharded_commands_resume():
    assert {"collect", "augment", "label", "track", "eval sim"} <= set(RESUMABLE)


@pytest.mark.parametrize("words", RESUMABLE)
def test_fingerprint_covers_every_option_but_execution_and_paths(words):
    cls = COMMANDS[words].config
    required = {
        p.name: Path(f"/tmp/{p.name}") for p in params(cls) if default_of(p) is dataclasses.MISSING
    }
    base = build(cls, required)
    before = options_fingerprint(base)
    assert before["options_version"] >= 1
    for p in params(cls):
        if p.option.variants:
            continue
        moved = EXECUTION.get(p.name) or {p.name: _away(p, default_of(p))}
        changed = build(cls, required | moved)
        after = options_fingerprint(changed)
        is_path = p.field.metadata.get("role") is not None
        if p.option.execution or is_path or not p.option.fingerprinted:
            assert after == before, p.flag
        else:
            assert after != before, p.flag


def test_the_reference_docs_are_generated_from_the_configs_and_registries():
    from demoforge.pipelines.cli.reference import BEGIN, END, cli_reference, plugins_reference
    from demoforge.pipelines.sources import FEATURE_SOURCES

    docs = Path(__file__).resolve().parents[1] / "docs"
    for name, expected in (("cli.md", cli_reference()), ("extending.md", plugins_reference())):
        text = (docs / name).read_text(encoding="utf-8")
        assert text.count(BEGIN) == 1 and text.count(END) == 1, name
        generated = text.partition(BEGIN)[2].partition(END)[0].strip()
        assert generated == expected.strip(), f"{name}: run make docs"
    for words in COMMANDS:
        assert f"### demoforge {words}" in cli_reference()
    for name in FEATURE_SOURCES:
        assert f"- `{name}`: " in plugins_reference()
