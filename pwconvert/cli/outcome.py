"""What a command has already written: set by the commands, read by the interrupt handler (pwconvert.cli.console)
to say whether an interrupt cut short only the summary. Import-light: the handler loads it before anything heavy."""

from __future__ import annotations

_written: list[object] = []


def note_written(path: object) -> None:
    """A command's output is complete and in place: an interrupt from now on must not say nothing was written."""
    _written.append(path)


def last_written() -> object | None:
    return _written[-1] if _written else None
