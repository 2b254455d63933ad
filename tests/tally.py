"""Counts of what the reliability tests tried, printed at the end of the test run (and saved as an artifact).

Each test adds what it tried and what went wrong (tracebacks, partial bundles, undetected tamperings), so the
summary shows that the zeros are zeros of many attempts, not of none. Under pytest-xdist each worker counts its
own tests; the controller merges the workers' counts before it prints them (tests/conftest.py).
"""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

TRIED: Counter[str] = Counter()
FAILURES: Counter[str] = Counter()


def tried(kind: str, count: int = 1) -> None:
    TRIED[kind] += count


def failed(kind: str, count: int = 1) -> None:
    FAILURES[kind] += count


def counts() -> dict[str, dict[str, int]]:
    return {"tried": dict(TRIED), "mishandled": dict(FAILURES)}


def merge(other: dict[str, dict[str, int]]) -> None:
    """Add a worker's `counts()`."""
    TRIED.update(other["tried"])
    FAILURES.update(other["mishandled"])


def summary_lines() -> list[str]:
    lines = [f"{kind}: {TRIED[kind]} tried, {FAILURES[kind]} mishandled" for kind in sorted(TRIED)]
    folder = os.environ.get("PWCONVERT_TEST_ARTIFACTS")
    if folder and TRIED:
        Path(folder).mkdir(parents=True, exist_ok=True)
        (Path(folder) / "reliability-counts.json").write_text(json.dumps(counts(), indent=2) + "\n")
    return lines
