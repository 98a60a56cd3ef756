"""Rich progress bars and console output shared by every command."""

from __future__ import annotations

import time
from collections.abc import Callable

from rich.console import Console, ConsoleDimensions
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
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


LOG_EVERY_S = 30.0  # where the output is a log: a progress line at least this often


class LoggedProgress(Progress):
    """rich's ``Progress``. Where the console is not a terminal (output sent to a log file)
    rich draws nothing until the end, so this also prints one line per task at each tenth of
    its total, and at least every ``LOG_EVERY_S`` seconds while it moves."""

    def __init__(self, *columns, **kwargs) -> None:
        super().__init__(*columns, **kwargs)
        self._logged: dict[TaskID, tuple[int, float]] = {}  # task -> (tenth, time) last logged

    def update(self, task_id: TaskID, **kwargs) -> None:
        super().update(task_id, **kwargs)
        if not self.console.is_terminal:
            self._log_line(task_id)

    def _log_line(self, task_id: TaskID) -> None:
        task, now = self._tasks[task_id], time.monotonic()
        tenth = int(10 * task.completed / task.total) if task.total else 0
        last_tenth, last_time = self._logged.setdefault(task_id, (0, now))
        if tenth > last_tenth or now - last_time >= LOG_EVERY_S:
            self._logged[task_id] = (tenth, now)
            total = f"/{task.total:.0f}" if task.total else ""
            status = task.fields.get("status", "")
            line = f"{task.description}: {task.completed:.0f}{total}, {task.elapsed or 0:.0f} s"
            self.console.print(line + (f", {status}" if status else ""), markup=False)


def progress_bar() -> Progress:
    return LoggedProgress(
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
