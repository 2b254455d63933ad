"""Progress bars on stderr for the long stages (collection, training); silent when disabled or not a terminal."""

from __future__ import annotations

from types import TracebackType

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
from rich.progress import Progress as _RichProgress


class Progress:
    """One bar: `with Progress("training", total=30) as bar: bar.advance(1, status="loss 0.1")`."""

    def __init__(self, description: str, total: int, enabled: bool = True) -> None:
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

    def __enter__(self) -> "Progress":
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
