"""Commands derived from configs: a config class's option declarations (``demoforge.options``)
become a Typer command's parameters, and a command line parses back into the config.

Typer stays the command-line library (it is what the CLI already used, its help is readable and
it parses with click underneath); draccus, lerobot's, would give ``--env.image_size`` style
flags and no positional arguments. The derivation is this module: a ``inspect.Signature`` built
from the config's fields, which Typer reads as it reads any function's.
"""

from __future__ import annotations

import enum
import inspect
import shlex
import types
import typing
from collections.abc import Callable
from dataclasses import MISSING
from typing import Annotated, Any

import typer

from demoforge.options import Param, build, default_of, params


class Command:
    """One derived command: its words (``"eval sim"``), config class and run function."""

    def __init__(self, words: str, config: type, run: Callable[[Any], None]):
        self.words, self.config, self.run = words, config, run

    def callback(self) -> Callable[..., None]:
        """The Typer callback: keyword parameters named after the options, building the config
        and running it."""
        ps = params(self.config)

        def callback(**values: Any) -> None:
            self.run(build(self.config, {p.name: from_cli(p, values[p.name]) for p in ps}))

        callback.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
            [_parameter(p) for p in _ordered(ps)]
        )
        callback.__doc__ = self.run.__doc__
        callback.__name__ = self.run.__name__
        return callback


COMMANDS: dict[str, Command] = {}  # every derived command, by its words


def command(
    group: typer.Typer, words: str, config: type, name: str | None = None, **typer_kwargs: Any
):
    """Decorator: register ``run(cfg)`` as the command ``words`` (on ``group`` under ``name``,
    default its last word), with the parameters of ``config``."""

    def register(run: Callable[[Any], None]) -> Callable[[Any], None]:
        cmd = Command(words, config, run)
        COMMANDS[words] = cmd
        group.command(name or words.split()[-1], **typer_kwargs)(cmd.callback())
        return run

    return register


def _ordered(ps: list[Param]) -> list[Param]:
    """Positional parameters first (in field order), then the options."""
    return [p for p in ps if p.option.positional] + [p for p in ps if not p.option.positional]


def _cli_type(p: Param) -> Any:
    """The type Typer parses: an Enum of the choices (read from the registry that owns them),
    text for codecs, else the field's own."""
    choices = _choices(p)
    if choices is not None:
        kind = enum.Enum(p.name, {c: c for c in choices}, type=str)
        return kind | None if default_of(p) is None else kind
    if p.option.codec is not None and p.option.codec.multiple:
        return list[str] | None
    if p.option.codec is not None:
        return str | None if default_of(p) is None else str
    return p.annotation


def _parameter(p: Param) -> inspect.Parameter:
    default = default_of(p)
    info_kwargs: dict[str, Any] = {"help": p.option.help or None}
    if p.annotation in (bool, bool | None) and p.option.codec is None:
        info_kwargs["metavar"] = ""  # a flag takes no value: no ``<bool>`` beside it
    if p.option.minimum is not None:
        info_kwargs["min"] = p.option.minimum
    if p.option.codec is not None:
        info_kwargs["metavar"] = p.option.codec.metavar
        default = None if default is None else p.option.codec.render(default)
        default = default or None  # an empty list: no default shown
    if isinstance(default, tuple | list) and p.option.codec is None:
        default = list(default) or None
    decls = [f"{p.flag}/{p.off_flag}"] if p.option.off_flag else []
    if p.option.short:
        decls = [p.flag, f"-{p.option.short}"]
    info = (
        typer.Argument(**info_kwargs)
        if p.option.positional
        else typer.Option(*decls, **info_kwargs)
    )
    return inspect.Parameter(
        p.name,
        inspect.Parameter.KEYWORD_ONLY,
        default=inspect.Parameter.empty if default is MISSING else default,
        annotation=Annotated[_cli_type(p), info],
    )


def _choices(p: Param) -> list[str] | None:
    if p.option.variants:
        return list(p.option.variants)
    return list(p.option.choices()) if p.option.choices else None


def from_cli(p: Param, value: Any) -> Any:
    """A parsed command-line value as the config's field takes it."""
    if value is None:  # an option not given that Typer reports as None: the field's default
        default = default_of(p)
        return None if default is MISSING else default
    if isinstance(value, enum.Enum):
        return value.value
    codec = p.option.codec
    if codec is not None and codec.multiple:
        return codec.parse(value or [])
    if codec is not None and isinstance(value, str):
        return codec.parse(value)
    if value is not None and _is_tuple(p.annotation):
        return tuple(value)
    return value


def _is_tuple(annotation: Any) -> bool:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return any(_is_tuple(a) for a in typing.get_args(annotation))
    return origin is tuple


def parse_command_line(app: typer.Typer, line: str) -> Any:
    """The config that the command line ``line`` (``demoforge eval sim ...``) builds, parsed by
    the real command line of ``app``, without running it."""
    words = shlex.split(line)[1:]
    for n in range(len(words), 0, -1):
        key = " ".join(words[:n])
        if key in COMMANDS:
            cmd, args = COMMANDS[key], words[n:]
            break
    else:
        raise KeyError(f"no derived command in {line!r}")
    click_cmd = _click_command(app, cmd.words)
    ctx = click_cmd.make_context(cmd.words, args)
    ps = params(cmd.config)
    return build(cmd.config, {p.name: from_cli(p, ctx.params[p.name]) for p in ps})


def _click_command(app: typer.Typer, words: str) -> Any:
    """The click command object of ``words`` in ``app``."""
    node = typer.main.get_command(app)
    for word in words.split():
        node = node.commands[word]
    if hasattr(node, "commands"):  # ``label``: the hidden ``run`` command
        node = node.commands["run"]
    return node


def unwrap(doc: str | None) -> str | None:
    """A docstring with its paragraphs' hard line breaks removed, so that the help reflows them
    to the terminal's width instead of breaking lines raggedly; indented lines (examples) and
    blank lines between paragraphs are kept."""
    if not doc:
        return doc
    paragraphs = []
    for block in inspect.cleandoc(doc).split("\n\n"):
        lines = block.splitlines()
        if any(line.startswith(" ") for line in lines):
            paragraphs.append(block)
        else:
            paragraphs.append(" ".join(line.strip() for line in lines))
    return "\n\n".join(paragraphs)


def readable_help(group: typer.Typer) -> None:
    """Give every command of ``group`` (and of its sub-groups) its docstring unwrapped as help."""
    for info in group.registered_commands:
        info.help = unwrap(info.help or (info.callback.__doc__ if info.callback else None))
    for sub in group.registered_groups:
        if sub.typer_instance is not None:
            readable_help(sub.typer_instance)
