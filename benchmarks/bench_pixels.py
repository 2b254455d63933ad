"""Inference of the pixel examples' bundles against their black boxes alone, in one run.

    pwconvert wrap examples/carracing/agent.pt examples/carracing/manifest.yaml -o out/
    pwconvert wrap examples/breakout/agent.pt examples/breakout/manifest.yaml -o out/
    python benchmarks/bench_pixels.py out/            # about a minute; rewrites benchmarks/pixels.json and PIXELS.md

Wrapping a pixel example takes minutes (CarRacing renders ~150 frames/s), so this script takes the bundles
`pwconvert wrap` wrote instead of wrapping them itself; latency does not depend on how well the heads were
trained. Both graphs get the same uint8 frames (random pixels) under the same session settings; the black box
alone is its encoder plus its own head (see bench_inference.black_box_graph) with the same uint8 input and cast.
"""

from __future__ import annotations

import json
import sys
from datetime import datetime, timezone
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_inference  # noqa: E402
from common import EXAMPLES, machine  # noqa: E402

CASES = {"carracing": "agent.pt", "breakout": "agent.pt"}
BOUND = 1.25
"""The issue's bound on the bundle's batch-1 latency over the black box's."""


def main() -> None:
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    out = Path(sys.argv[1])
    results: dict = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine()}
    for name, agent in CASES.items():
        bundle = out / f"{name}.pwnet"
        if not (bundle / "bundle.json").is_file():
            raise SystemExit(f"{bundle} is not a bundle: run `pwconvert wrap examples/{name}/{agent} examples/{name}/manifest.yaml -o {out}` first")
        print(f"{name} ...", flush=True)
        results[name] = bench_inference.measure(EXAMPLES / name / agent, bundle)
    (HERE / "pixels.json").write_text(json.dumps(results, indent=2) + "\n")
    (HERE / "PIXELS.md").write_text(report(results))
    print((HERE / "PIXELS.md").read_text())


def report(r: dict) -> str:
    m = r["machine"]
    lines = [
        "# Pixel examples: bundle latency against the black box",
        "",
        f"Measured {r['measured']} on {m['cpu']} ({m['cores']} cores), onnxruntime {m['onnxruntime']}; rerun with "
        "`python benchmarks/bench_pixels.py out/` after wrapping both examples. Best of repeated blocks, both graphs in "
        "the same process with the thread setting `pwconvert wrap` recorded in the bundle.",
        "",
        "| example | batch | black box ONNX (us) | bundle ONNX (us) | bundle / black box | bound |",
        "|---|---|---|---|---|---|",
    ]
    for name in CASES:
        for batch in (1, 1024):
            row = r[name][f"batch_{batch}"]
            bound = (f"<= {BOUND} {'met' if row['overhead_vs_black_box_onnx'] <= BOUND else 'MISSED'}") if batch == 1 else ""
            lines.append(f"| {name} | {batch} | {row['black_box_onnx_chosen_us']:.0f} | {row['bundle_onnx_chosen_us']:.0f} | "
                         f"{row['overhead_vs_black_box_onnx']:.3f}x | {bound} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
