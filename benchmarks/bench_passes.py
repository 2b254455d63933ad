"""Passes over many states in row chunks sized by the heads, against the fixed 65,536-row chunks they replaced:

    python benchmarks/bench_passes.py     # about 6 minutes on 2 cores; writes passes.json and PASSES.md

Training makes full passes over many states besides its batches: the validation pass after each epoch, the polish's
loss and gradient on the states fitted worst (every L-BFGS evaluation), the loss on all training states after each
polish chunk, the final accuracies. pwconvert runs them in chunks of CHUNK_ELEMENTS // (P * D) rows
(pwconvert.pipeline.train.row_chunks); before, they ran in chunks of 65,536 rows, so the polish's gradient was one
pass up to that many rows. Both settings are measured in the same run, on the same synthetic latents (64
features, 4 actions, labels from a random linear map), one torch thread, as training uses:

- `passes`: seconds of one gradient pass (the polish's closure) and one evaluation pass over all the rows, median of
  3 after a warm-up;
- `fits`: one `train_pwnet` (1 epoch, then a 10-iteration polish) in a fresh process per setting: its seconds, its
  peak resident memory, and the training loss the polish reached (the two settings sum the same function in a
  different order, so they agree to float rounding, not to the bit).

A fit whose passes fit in one chunk either way (at most 65,536 rows and 2**21 // (P * D) rows) computes the same
numbers in both; that covers bench_fidelity's and bench_schedules' agents.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import machine, write_results  # noqa: E402

from pwconvert.pipeline import train as training  # noqa: E402

CHUNK = training.CHUNK_ELEMENTS
"""pwconvert's own value, kept before `_setting` changes the module's."""

FEATURES, ACTIONS = 64, 4
PREVIOUS_ROWS = 65_536
"""The fixed chunk of the passes before row_chunks."""
PASSES = [(20_000, 16, 50), (140_000, 16, 50), (42_000, 64, 50), (42_000, 4, 16)]
"""(rows, prototypes P, prototype size D) for the single passes."""
FITS = [(200_000, 16, 50), (60_000, 64, 50)]
"""(states, P, D) for the fits: 70% of the states train, 30% of those are the polish's."""
SETTINGS = ("row_chunks", "65536-row chunks")


def _setting(name: str, count: int, size: int) -> None:
    """Make pwconvert's passes run as `name` says."""
    training.CHUNK_ELEMENTS = CHUNK if name == "row_chunks" else PREVIOUS_ROWS * count * size


def _data(rows: int, count: int, size: int, seed: int = 0):
    from pwconvert.pipeline.model import PWNet

    rng = np.random.default_rng(seed)
    z = rng.normal(size=(rows, FEATURES)).astype(np.float32)
    labels = (z @ rng.normal(size=(FEATURES, ACTIONS))).argmax(1)
    weights = np.zeros((ACTIONS, count), np.float32)
    weights[np.arange(count) % ACTIONS, np.arange(count)] = 1.0
    prototypes = np.stack([z[labels == a][j // ACTIONS] for j, a in enumerate(np.arange(count) % ACTIONS)])
    torch.manual_seed(seed)
    return z, labels, prototypes, weights, PWNet(torch.as_tensor(prototypes), torch.as_tensor(weights), (), size, 1e-5)


def _seconds(fn) -> float:
    fn()
    times = []
    for _ in range(3):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def _passes(rows: int, count: int, size: int) -> dict:
    from pwconvert.pipeline.actions import ActionMap
    from pwconvert.spaces import ActionSpace

    z, labels, _, _, model = _data(rows, count, size)
    z, y = torch.as_tensor(z), torch.as_tensor(labels)
    actions = ActionMap(ActionSpace("discrete", ACTIONS))

    def gradient() -> None:
        model.zero_grad(set_to_none=True)
        training._backward_mean_loss(model, z, y, None, True)

    result = {"rows": rows, "prototypes": count, "prototype_size": size}
    for name in SETTINGS:
        _setting(name, count, size)
        result[name] = {"chunk_rows": len(training.row_chunks(model, rows)[0]), "gradient_seconds": _seconds(gradient),
                        "evaluation_seconds": _seconds(lambda: training.fidelity(model, z, y, actions))}
    return result


def _fit(states: int, count: int, size: int, name: str) -> dict:
    """One fit under setting `name` (run in a fresh process, for its own peak memory)."""
    from pwconvert.manifest import TrainingConfig
    from pwconvert.pipeline.actions import ActionMap
    from pwconvert.pipeline.wrap import peak_rss_mb
    from pwconvert.spaces import ActionSpace

    z, labels, prototypes, weights, _ = _data(states, count, size)
    splits = training.split_rows(np.repeat(np.arange(states // 1000), 1000), 0.2, 0.1, 0)
    _setting(name, count, size)
    before = peak_rss_mb()
    fit = training.train_pwnet(prototypes, weights, (), z, labels, splits, TrainingConfig(prototype_size=size, epochs=1, polish=10, seed=0),
                      ActionMap(ActionSpace("discrete", ACTIONS)))
    return {"seconds": fit.seconds, "epoch_seconds": fit.history[0]["seconds"], "peak_mb": peak_rss_mb(), "peak_mb_before_fit": before,
            "polish": fit.polish, "held_out": fit.fidelity["test"]}


def run() -> dict:
    results: dict = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine(),
                     "chunk_elements": CHUNK, "previous_rows": PREVIOUS_ROWS, "passes": [], "fits": []}
    torch.set_num_threads(1)
    for rows, count, size in PASSES:
        print(f"passes: {rows} rows, P={count}, D={size} ...", flush=True)
        results["passes"].append(_passes(rows, count, size))
    for states, count, size in FITS:
        entry: dict = {"states": states, "prototypes": count, "prototype_size": size}
        for name in SETTINGS:
            print(f"fit: {states} states, P={count}, D={size}, {name} ...", flush=True)
            done = subprocess.run([sys.executable, __file__, "--fit", str(states), str(count), str(size), name],
                                  capture_output=True, text=True, check=True)
            entry[name] = json.loads(done.stdout.strip().splitlines()[-1])
        results["fits"].append(entry)
    return results


def report(r: dict) -> str:
    m = r["machine"]
    new, old = SETTINGS
    lines = [
        "# Passes over many states: row chunks sized by the heads against 65,536-row chunks",
        "",
        f"Measured {r['measured']} on {m['cpu']} ({m['cores']} cores), torch {m['torch']}, one thread. Rerun with "
        f"`python benchmarks/bench_passes.py`. pwconvert's chunks hold {r['chunk_elements']:,} // (P * D) rows "
        f"(`row_chunks`); the baseline is the fixed {r['previous_rows']:,}-row chunk they replaced, measured in the same run. "
        "Synthetic latents: 64 features, 4 actions.",
        "",
        "## One pass (median of 3)",
        "",
        "| rows | P x D | chunk rows (ours / before) | gradient pass, ours | before | speed-up | evaluation pass, ours | before | speed-up |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for p in r["passes"]:
        a, b = p[new], p[old]
        lines.append(f"| {p['rows']:,} | {p['prototypes']} x {p['prototype_size']} | {a['chunk_rows']:,} / {b['chunk_rows']:,} | "
                     f"{a['gradient_seconds']:.3f} s | {b['gradient_seconds']:.3f} s | {b['gradient_seconds'] / a['gradient_seconds']:.2f}x | "
                     f"{a['evaluation_seconds']:.3f} s | {b['evaluation_seconds']:.3f} s | {b['evaluation_seconds'] / a['evaluation_seconds']:.2f}x |")
    lines += [
        "",
        "## One fit: 1 epoch, then a 10-iteration polish (a fresh process per setting)",
        "",
        "| states | P x D | polish rows | fit, ours | before | speed-up | of it the epoch, ours / before | peak memory, ours | before | "
        "training loss after the polish, ours / before | held-out accuracy, ours / before |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for f in r["fits"]:
        a, b = f[new], f[old]
        lines.append(f"| {f['states']:,} | {f['prototypes']} x {f['prototype_size']} | {a['polish']['rows']:,} | {a['seconds']:.1f} s | "
                     f"{b['seconds']:.1f} s | {b['seconds'] / a['seconds']:.2f}x | {a['epoch_seconds']:.1f} s / {b['epoch_seconds']:.1f} s | "
                     f"{a['peak_mb']:.0f} MB | {b['peak_mb']:.0f} MB | {a['polish']['train_loss_after']:.6f} / {b['polish']['train_loss_after']:.6f} | "
                     f"{100 * a['held_out']:.2f}% / {100 * b['held_out']:.2f}% |")
    before = ", ".join(f"{f[new]['peak_mb_before_fit']:.0f} / {f[old]['peak_mb_before_fit']:.0f} MB" for f in r["fits"])
    lines += ["", f"Peak memory is the process's peak resident set, data included; before each fit it was {before}."]
    return "\n".join(lines) + "\n"


def main() -> None:
    if sys.argv[1:2] == ["--fit"]:
        torch.set_num_threads(1)
        states, count, size, name = sys.argv[2:6]
        print(json.dumps(_fit(int(states), int(count), int(size), name)))
        return
    results = run()
    write_results(HERE / "passes.json", results, report)
    print(report(results))


if __name__ == "__main__":
    main()
