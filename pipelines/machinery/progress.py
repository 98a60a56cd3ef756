"""Rich progress bars and console output shared by every command."""

from __future__ import annotations

from collections.abc import Callable

from rich.console import Console, ConsoleDimensions
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

# Width where the output is not a terminal: wide enough that a table never squeezes a column.
PIPED_WIDTH = 1000


class OutputConsole(Console):
    """rich's ``Console``, except where its output is not a terminal (a pipe, a file, a test's
    capture): there it never breaks a line itself (soft wrap) and lays renderables out
    ``PIPED_WIDTH`` wide, so that a message stays one line, whatever paths it holds, and what
    a script reads does not depend on a terminal's width. Decided at each print: a test runner
    may swap stderr after import."""

    @property
    def soft_wrap(self) -> bool:
        return self._soft_wrap or not self.is_terminal

    @soft_wrap.setter
    def soft_wrap(self, value: bool) -> None:
        self._soft_wrap = value

    @property
    def size(self) -> ConsoleDimensions:
        size = Console.size.fget(self)
        if self.is_terminal:
            return size
        return ConsoleDimensions(max(size.width, PIPED_WIDTH), size.height)

    @size.setter
    def size(self, new_size: tuple[int, int]) -> None:
        Console.size.fset(self, new_size)


console = OutputConsole(stderr=True)
wide_console = OutputConsole(stderr=True, width=max(Console().width, 150))


def progress_bar() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[status]}"),
        console=console,
        transient=False,
    )


def run_with_progress[T](description: str, total: int | None, run: Callable[..., T]) -> T:
    """``run(tick)`` under a progress bar, where ``tick(n, successes=None, status=None)``
    advances it by ``n`` items (and counts successes, or shows ``status``, when given): the
    one bar of collect, augment, eval and train."""
    with progress_bar() as bar:
        task = bar.add_task(description, total=total, status="")
        wins: list[int] = []

        def tick(n: int, successes: int | None = None, status: str | None = None) -> None:
            if successes is not None:
                wins.append(successes)
            text = status if status is not None else (f"success {sum(wins)}" if wins else "")
            bar.update(task, advance=n, status=text)

        return run(tick)


def loss_ticker(tick: Callable[..., None]) -> Callable[[int, float | None], None]:
    """A training callback ``(steps, loss)`` that advances ``tick`` and shows the loss."""
    return lambda n, loss: tick(n, status=f"loss {loss:.4f}" if loss is not None else "")
