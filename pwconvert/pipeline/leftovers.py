"""Leftovers of killed wraps: directories named PREFIX<pid>.*, removed once their process is gone.

A wrap stopped by SIGKILL runs no cleanup, so its staging directory (beside the bundle) and its temporary
observation store stay behind; the next wrap finds them by the dead process id in their names.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import threading
from collections.abc import Iterator
from pathlib import Path


def remove_leftovers(folder: Path, prefix: str) -> list[Path]:
    """Delete the directories `folder/PREFIX<pid>.*` whose process no longer exists (a SIGKILL skips all cleanup)."""
    removed = []
    for path in folder.glob(f"{prefix}*"):
        pid = path.name[len(prefix):].split(".", 1)[0]
        if path.is_dir() and pid.isdigit() and not alive(int(pid)):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def alive(pid: int) -> bool:
    """Whether a process with this id exists (a staging directory or observation store may still be in use)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def interrupts_held() -> Iterator[None]:
    """Hold the signals that raise KeyboardInterrupt in a wrap (delivered when the block ends), so that an interrupt
    cannot fall between creating a temporary folder and registering what removes it.

    SIGALRM is among them: the console script re-raises an interrupt that landed inside an import 20 ms later by
    SIGALRM (pwconvert.cli.console), and that retry can fall due inside the block.
    """
    held = {signal.SIGINT, signal.SIGTERM, *([signal.SIGALRM] if hasattr(signal, "SIGALRM") else [])}
    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not threading.main_thread():
        yield
        return
    try:
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    except BaseException:  # an interrupt that came just before is raised by the call itself, after masking
        signal.pthread_sigmask(signal.SIG_UNBLOCK, held)
        raise
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
