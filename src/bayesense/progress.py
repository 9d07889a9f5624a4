"""Progress reporting: library functions take an optional callback; the CLI renders it with rich.

The callback is ``advance(n)``. A long job made of stages of different kinds (training: collect the
recordings, fit each sparse-GP kind, fit the noise model) also announces each stage with
:func:`stage`; the bar given by :func:`progress_bar` then shows one line per stage, each with its own
total, instead of one bar whose units mean different amounts of time. A plain callable is only
ever advanced.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

ProgressFn = Callable[[int], None]


def stage(progress: ProgressFn | None, description: str, total: int | None) -> None:
    """Start a new stage of ``total`` units on ``progress`` if it shows stages; else do nothing."""
    start = getattr(progress, "stage", None)
    if callable(start):
        start(description, total)


class _Bar:
    """``advance(n)`` on the current line; ``stage(description, total)`` starts a new line."""

    def __init__(self, prog, task) -> None:
        self._prog, self._task, self._staged = prog, task, False

    def __call__(self, n: int = 1) -> None:
        self._prog.advance(self._task, n)

    def stage(self, description: str, total: int | None) -> None:
        self.finish_stage()
        if not self._staged and self._current().completed == 0:
            self._prog.remove_task(self._task)  # the job's placeholder line, replaced by its first stage
        self._task = self._prog.add_task(description, total=total)
        self._staged = True

    def finish_stage(self) -> None:
        """A stage that ended before its total (early stopping, a skipped step) is shown complete."""
        if self._staged:
            t = self._current()
            end = t.total if t.total is not None else t.completed
            self._prog.update(self._task, total=end, completed=end)

    def _current(self):
        return next(t for t in self._prog.tasks if t.id == self._task)


@contextmanager
def progress_bar(description: str, total: int | None, enabled: bool = True) -> Iterator[ProgressFn]:
    """Yield ``advance(n)`` (with ``.stage``); shows a rich progress bar on stderr when ``enabled``."""
    if not enabled:
        yield lambda n=1: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(file=sys.stderr)
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console, transient=False) as prog:
        bar = _Bar(prog, prog.add_task(description, total=total))
        try:
            yield bar
        except BaseException:
            # a failed job leaves no stale bar above its one-line error: erased on a terminal,
            # and nothing more written to a file or pipe
            prog.live.transient = True
            if not console.is_terminal:
                console.quiet = True
            raise
        bar.finish_stage()
