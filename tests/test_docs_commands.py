"""Every ``demoforge`` command line written in README.md and docs/ names a real command and
only options it has: the docs are checked against the command line derived from the configs."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import typer.main

from demoforge.pipelines.cli import app

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"```(?:bash|console|sh)?\n(.*?)```", re.S)


def documented_commands(path: Path) -> list[str]:
    """The ``demoforge ...`` lines of the fenced code blocks of ``path``, continuation lines
    joined, prompts and comments removed."""
    lines = []
    for block in FENCE.findall(path.read_text(encoding="utf-8")):
        joined = re.sub(r"\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = line.split(" #")[0].strip().removeprefix("$ ").strip()
            if line.startswith("demoforge "):
                lines.append(line)
    return lines


def resolve(words: list[str]):
    """The click command that ``words`` (after ``demoforge``) name, and the words left."""
    command = typer.main.get_command(app)
    while hasattr(command, "commands"):
        if words and words[0] in command.commands:
            command, words = command.commands[words[0]], words[1:]
        elif "run" in command.commands:  # ``label SOURCE OUT``: the group's hidden default
            command = command.commands["run"]
        else:
            break
    return command, words


def option_names(command) -> set[str]:
    return {name for p in command.params for name in (*p.opts, *p.secondary_opts)}


CASES = [(path, line) for path in DOCS for line in documented_commands(path)]


def test_the_docs_hold_command_lines():
    assert len(CASES) > 30 and {p.name for p, _ in CASES} >= {"README.md", "labeling.md"}


@pytest.mark.parametrize(
    ("path", "line"), CASES, ids=[f"{p.name}:{i}" for i, (p, _) in enumerate(CASES)]
)
def test_documented_options_exist(path, line):
    command, rest = resolve(line.split()[1:])
    assert not hasattr(command, "commands"), f"{path.name}: {line!r} names no command"
    known = option_names(command)
    used = {w.split("=")[0].strip("[]|") for w in rest if w.lstrip("[").startswith("--")}
    assert used <= known, (
        f"{path.name}: {line!r} uses options {sorted(used - known)} that do not exist"
    )


def test_a_wrong_option_is_caught():
    command, rest = resolve("collect --out door --keep drop".split())
    assert command.name == "collect" and rest[-2:] == ["--keep", "drop"]
    assert "--drop-failed" in option_names(command) and "--keep" not in option_names(command)
    assert resolve("label held labeled --idm m".split())[0].name == "run"
    assert resolve("label score labeled".split())[0].name == "score"
