"""Training schedules: pwconvert's default fit against its nearest alternatives, over ten training seeds.

    python benchmarks/bench_schedules.py     # about 12 minutes on 2 cores; writes schedules.json and SCHEDULES.md

On the agents of bench_fidelity.py (same latents, split and prototypes), each schedule is one change to the
manifest's `training` section: a lower learning rate, a faster decay, more or less patience, a smaller
batch, no L-BFGS polish after the epochs. Each is fitted at the same ten training seeds; the held-out accuracy's mean and standard error decide, since
one fit's accuracy varies from seed to seed by about as much as schedules differ. The authors' loop's mean over its
seeds is read from fidelity.json (bench_fidelity.py, same latents) when that file is there.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))

from bench_fidelity import _cases, _pct, _train, _warm_up, seed_spread  # noqa: E402
from common import example_data, machine, write_results  # noqa: E402

SEEDS = 10
SCHEDULES: dict[str, dict] = {
    "default": {},
    "lr 0.01": {"lr": 0.01},
    "lr 0.01, decay 0.88": {"lr": 0.01, "lr_decay": 0.88},
    "decay 0.85": {"lr_decay": 0.85},
    "patience 12": {"patience": 12},
    "patience 5": {"patience": 5},
    "batch 128": {"batch_size": 128},
    "no polish": {"polish": 0},
}
"""name -> changes to the manifest's training section."""


def run() -> dict:
    results: dict = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine(), "seeds": SEEDS,
                     "warm_up_seconds": _warm_up(), "schedules": SCHEDULES, "cases": {}}
    fidelity = HERE / "fidelity.json"
    authors = json.loads(fidelity.read_text()) if fidelity.is_file() else None
    if authors is not None:
        results["authors_loop_from"] = {"file": "fidelity.json", "measured": authors["measured"]}
    with tempfile.TemporaryDirectory() as folder:
        for name, (example, agent, manifest, agent_path) in _cases(Path(folder)).items():
            print(name, "...", flush=True)
            data = example_data(example, agent, manifest, agent_path)
            case: dict = {"states": int(len(data.latents)), "train": int(len(data.splits.train)), "schedules": {}}
            for label, changes in SCHEDULES.items():
                fits = [_train(data, replace(data.manifest.training, seed=seed, **changes)) for seed in range(SEEDS)]
                scores = [fit.fidelity["test"] for fit in fits]
                case["schedules"][label] = {
                    **seed_spread(scores), "per_seed": scores,
                    "seconds": statistics.mean(fit.seconds for fit in fits), "steps": statistics.mean(fit.steps for fit in fits),
                }
                print(f"  {label}: {100 * case['schedules'][label]['held_out']:.2f}%", flush=True)
            if authors is not None and name in authors["cases"]:
                seeds = authors["cases"][name]["seeds"]
                case["authors_loop"] = {"seeds": seeds["seeds"], **seeds["authors_loop_mean"]}
            results["cases"][name] = case
    return results


def report(r: dict) -> str:
    m = r["machine"]
    lines = [
        "# Training schedules: the default fit against its nearest alternatives",
        "",
        f"Measured {r['measured']} on {m['cpu']} ({m['cores']} cores), torch {m['torch']}. Rerun with "
        f"`python benchmarks/bench_schedules.py`. Held-out accuracy of the first fit (no DAgger), mean ± standard error over "
        f"training seeds 0-{r['seeds'] - 1}, with the fit's mean time and optimizer steps; one thread.",
        "The dueling net carries the CartPole example's encoder and action head (tests/agents_for_tests.py), so its "
        "latents and actions are the example's and its fits repeat the example's; it is here for the `agent.latent` path.",
    ]
    if "authors_loop_from" in r:
        lines.append(f"The authors' loop's row is its mean over the seeds listed, from {r['authors_loop_from']['file']} "
                     f"(measured {r['authors_loop_from']['measured']}, same latents and split).")
    for name, case in r["cases"].items():
        lines += ["", f"## {name} ({case['train']} training states)", "", "| schedule | held-out accuracy | min-max | mean time | mean steps |", "|---|---|---|---|---|"]
        for label, s in case["schedules"].items():
            lines.append(f"| {label} | {_pct(s['held_out'])} ± {_pct(s['standard_error'])} | {_pct(s['min'])}-{_pct(s['max'])} | {s['seconds']:.2f} s | {s['steps']:.0f} |")
        if "authors_loop" in case:
            a = case["authors_loop"]
            lines.append(f"| authors' loop (seeds {', '.join(map(str, a['seeds']))}) | {_pct(a['held_out'])} ± {_pct(a['standard_error'])} | "
                         f"{_pct(a['min'])}-{_pct(a['max'])} | {a['seconds']:.1f} s | - |")
    return "\n".join(lines) + "\n"


def main() -> None:
    results = run()
    write_results(HERE / "schedules.json", results, report)
    print(report(results))


if __name__ == "__main__":
    main()
