"""End to end: `pwconvert wrap` on each example, wall time and peak memory, broken down by stage.

Each example runs in a fresh process (as a user runs it), so imports and the peak memory are counted as they
would be; the stage table is the one `pwconvert wrap` prints.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from common import EXAMPLES

CASES = (("cartpole", "agent.pt"), ("lunarlander", "agent.zip"))

_CHILD = """
import json, sys, time
started = time.perf_counter()
from pwconvert.pipeline.wrap import wrap
result = wrap(sys.argv[1], sys.argv[2], sys.argv[3])
print(json.dumps({"stages": result.timings, "peak_rss_mb": result.peak_rss_mb, "wall_in_process": time.perf_counter() - started,
                  "metric": result.metric, "fidelity": result.fidelity, "evaluation": result.evaluation, "bundle": str(result.bundle)}))
"""


def wrap_example(name: str, agent: str, out: Path) -> dict:
    """`pwconvert wrap` of examples/NAME/AGENT in a fresh process: its stage times, peak memory, fidelity and evaluation."""
    started = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, str(EXAMPLES / name / agent), str(EXAMPLES / name / "manifest.yaml"), str(out)],
        capture_output=True, text=True, check=True,
    )
    report = json.loads(done.stdout.strip().splitlines()[-1])
    report["wall_seconds"] = time.perf_counter() - started
    report["peak_rss_mb_process"] = max(report["peak_rss_mb"].values())
    return report


def run(out: Path) -> dict:
    return {name: wrap_example(name, agent, out) for name, agent in CASES}
