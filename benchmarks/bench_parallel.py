"""Worker processes for the environments: an example's wrap with `data.processes: 1` and with the default (every core
for pixel observations), its wall time, stage times, the machine's load, and whether the two bundles are the same.

    python benchmarks/bench_parallel.py carracing     # two full CarRacing wraps: tens of minutes on 2 busy cores

Each wrap runs in a fresh process on a copy of examples/NAME/manifest.yaml that differs only in data.processes.
Writes benchmarks/parallel.json (the entry for NAME replaced) and benchmarks/PARALLEL.md, whose projection for a
10M-state collection is arithmetic on the measured per-core rate, labelled as projected.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_examples import agent_of  # noqa: E402
from bench_wrap import _CHILD  # noqa: E402
from common import EXAMPLES, machine  # noqa: E402

RESULTS = HERE / "parallel.json"
PROJECTED_STATES = 10_000_000
PROJECTED_CORES = (2, 16, 64, 256)
SETTINGS = {"one process": 1, "default (every core for pixels)": None}


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def wrap_with(name: str, processes: int | None, folder: Path) -> dict:
    """examples/NAME wrapped in a fresh process with data.processes set (None: the key left out)."""
    manifest = yaml.safe_load((EXAMPLES / name / "manifest.yaml").read_text())
    manifest.setdefault("data", {}).pop("processes", None)
    if processes is not None:
        manifest["data"]["processes"] = processes
    path = folder / f"manifest-{processes}.yaml"
    path.write_text(yaml.safe_dump(manifest, sort_keys=False))
    load_before = os.getloadavg()[0]
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", _CHILD, str(EXAMPLES / name / agent_of(name)), str(path), str(folder / f"out-{processes}")],
                          capture_output=True, text=True, check=True)
    report = json.loads(done.stdout.strip().splitlines()[-1])
    bundle = Path(report.pop("bundle"))
    meta = json.loads((bundle / "bundle.json").read_text())
    report.update({
        "processes": processes,
        "wall_seconds": time.perf_counter() - started,
        "load_average": [load_before, os.getloadavg()[0]],
        "states": meta["data"]["states"],
        "content_sha256": {f: _digest(bundle / f) for f in ("weights.safetensors", "test_vectors.npz")},
    })
    return report


def main() -> None:
    names = sys.argv[1:]
    if not names:
        raise SystemExit(__doc__)
    results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    for name in names:
        runs = {}
        with tempfile.TemporaryDirectory() as out:
            for label, processes in SETTINGS.items():
                print(f"{name}: {label} ...", flush=True)
                runs[label] = wrap_with(name, processes, Path(out))
        hashes = {json.dumps(r["content_sha256"], sort_keys=True) for r in runs.values()}
        results[name] = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine(), "cores_usable": len(os.sched_getaffinity(0)),
                         "same_bundle_content": len(hashes) == 1, "runs": runs}
    RESULTS.write_text(json.dumps(dict(sorted(results.items())), indent=2) + "\n")
    (HERE / "PARALLEL.md").write_text(report_md(results))
    print((HERE / "PARALLEL.md").read_text())


def report_md(results: dict) -> str:
    lines = [
        "# Environments in worker processes",
        "",
        "From `python benchmarks/bench_parallel.py NAME` (benchmarks/parallel.json): the example's wrap with `data.processes: 1` and "
        "with the default (every core for pixel observations), each in a fresh process. The load is the machine's 1-minute load "
        "average before and after each wrap: on a shared machine a load above its core count leaves no core free for the workers.",
        "",
        "| example | setting | wrap wall | collect | dagger | evaluate | load before / after | same bundle content |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, entry in results.items():
        for label, r in entry["runs"].items():
            s = r["stages"]
            lines.append(
                f"| {name} ({entry['measured']}, {entry['cores_usable']} cores) | {label} | {r['wall_seconds']:.0f} s | {s['collect']:.0f} s | "
                f"{s.get('dagger', 0):.0f} s | {s.get('evaluate', 0):.0f} s | {' / '.join(f'{x:.1f}' for x in r['load_average'])} | "
                f"{'yes' if entry['same_bundle_content'] else 'NO'} |"
            )
    lines += ["", "## Per-core rates, and a projection for 10M states", ""]
    for name, entry in results.items():
        one = entry["runs"]["one process"]
        rate = one["states"] / one["stages"]["collect"]
        lines.append(f"Measured ({name}, one process, load {one['load_average'][0]:.1f}): collection {rate:.0f} states/s "
                     f"({one['states']} states in {one['stages']['collect']:.0f} s, environment and black box together).")
        lines.append("")
        lines.append(f"**Projected, not measured**: {PROJECTED_STATES:,} states at that rate per core, if the workers scaled linearly "
                     "(the policy runs in the parent process, so it caps the scaling once it, not the environment, is the bottleneck):")
        lines.append("")
        lines.append("| cores | projected collection time |")
        lines.append("|---|---|")
        for cores in PROJECTED_CORES:
            lines.append(f"| {cores} | {PROJECTED_STATES / (rate * cores) / 3600:.1f} h |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
