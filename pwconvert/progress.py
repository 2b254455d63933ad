"""Progress on stderr for the long steps: a bar where the count is known (collection, training, episodes), a
spinner with the elapsed time for a stage with none (loading, exporting); silent when disabled.

The CLI enables them only when stderr is a terminal and --no-progress is not given, so piped output stays clean.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from types import TracebackType

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.progress import Progress as _RichProgress


class Progress:
    """One bar: `with Progress("training", total=30) as bar: bar.advance(1, status="loss 0.1")`.

    `total=None` (a count not known in advance) shows a pulsing bar and the count so far.
    """

    def __init__(self, description: str, total: int | None, enabled: bool = True) -> None:
        self._bar = None
        if enabled:
            self._bar = _RichProgress(
                TextColumn("{task.description:<12}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("{task.fields[status]}"),
                console=Console(stderr=True),
                transient=False,
            )
            self._task = self._bar.add_task(description, total=total, status="")

    def __enter__(self) -> Progress:
        if self._bar is not None:
            self._bar.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if self._bar is not None:
            self._bar.stop()

    def advance(self, n: int = 1, status: str | None = None) -> None:
        if self._bar is not None:
            fields = {"status": status} if status is not None else {}
            self._bar.update(self._task, advance=n, **fields)

    def finish(self) -> None:
        """The work ended before the total (an episode that terminated early): show the bar complete at its count."""
        if self._bar is not None:
            self._bar.update(self._task, total=self._bar.tasks[0].completed)


@contextlib.contextmanager
def status(description: str, enabled: bool = True) -> Iterator[None]:
    """A spinner and the elapsed time while a stage with no count runs (`with status("loading the agent", on):`);
    the line stays, marked done, when the stage succeeds."""
    if not enabled:
        yield
        return
    line = _RichProgress(
        SpinnerColumn(finished_text="[green]done[/]"),
        TextColumn("{task.description}"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=False,
    )
    task = line.add_task(description, total=None)
    with line:
        yield
        line.update(task, total=1, completed=1)
