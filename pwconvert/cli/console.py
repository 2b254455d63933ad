"""The `pwconvert` console script: interrupt handling first, then the CLI (whose imports take a few tenths of a
second, during which a Ctrl-C would otherwise end in a traceback)."""

from __future__ import annotations

import signal
import sys
from typing import Any

from pwconvert.cli.outcome import last_written


def _importing(frame: Any) -> bool:
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def _interrupt(signum: int, frame: Any) -> None:
    """Ctrl-C and SIGTERM (a CI job cancelled, `kill`) raise KeyboardInterrupt, but never inside an import.

    An interrupt that lands while an extension module initialises (torch, onnxruntime) can leave it half made:
    the process then crashed (SIGSEGV, 1 in 60 interrupts between 0.2 and 2.5 s) or failed later. Such an
    interrupt is retried every 20 ms (SIGALRM) until the import is done.
    """
    if _importing(frame) and hasattr(signal, "setitimer"):
        signal.setitimer(signal.ITIMER_REAL, 0.02)
        return
    raise KeyboardInterrupt


def _unraisable(unraisable: Any) -> None:
    """An interrupt raised inside a finalizer called from C is printed and dropped by Python ("Exception ignored
    in: ..."; seen once in 50 interrupted wraps, in jsonschema's rpds maps): raise it again 20 ms later instead."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt) and hasattr(signal, "setitimer"):
        signal.setitimer(signal.ITIMER_REAL, 0.02)
        return
    sys.__unraisablehook__(unraisable)


def _interrupted() -> None:
    """One line and exit 130; plain writes, flushed, since this runs wherever the interrupt landed."""
    sys.stdout.flush()
    written = last_written()
    if written is not None:
        sys.stderr.write(f"interrupted: {written} was already written and validated; only the summary was cut short.\n")
    else:
        sys.stderr.write("interrupted: stopped before finishing; nothing was written (an existing bundle is untouched).\n")
    sys.stderr.flush()
    sys.exit(130)


def _caused_by_interrupt(exc: BaseException | None) -> bool:
    """Ctrl-C while a C extension initialises surfaces as "ImportError: initialization failed" chained to it
    (where SIGALRM is missing, so the interrupt could not wait for the import)."""
    while exc is not None:
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def entry() -> None:
    """The `pwconvert` command: Ctrl-C or SIGTERM at any point, imports included, gives one line and exit 130."""
    for sig in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGALRM", None)):
        if sig is not None:
            signal.signal(sig, _interrupt)
    sys.unraisablehook = _unraisable
    try:
        from pwconvert.cli.app import app

        app()
    except (KeyboardInterrupt, ImportError) as exc:  # an interrupt before Typer runs the command
        if _caused_by_interrupt(exc):
            _interrupted()
        raise
    except SystemExit as exc:  # Typer turns an interrupt while it runs a command into a silent exit 130
        if exc.code == 130:
            _interrupted()
        raise
