"""Leftovers of killed wraps: directories named PREFIX<pid>.*, removed once their process is gone.

A wrap stopped by SIGKILL runs no cleanup, so its staging directory (beside the bundle) and its temporary
observation store stay behind; the next wrap finds them by the dead process id in their names.
"""

from __future__ import annotations

import os
import shutil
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
