"""`pwconvert wrap` on the named examples: the wrap result README's example table gives, with time and peak memory.

    python benchmarks/bench_examples.py pendulum                # about a minute
    python benchmarks/bench_examples.py breakout                # minutes (needs the atari extra)
    python benchmarks/bench_examples.py carracing               # the slowest: CarRacing renders every frame it steps

Each example is wrapped in a fresh process (bench_wrap.wrap_example, as `benchmarks/run.py` wraps CartPole and
LunarLander) into a temporary folder. Its entry in benchmarks/examples.json is replaced (the others are kept, each
with the time and machine it was measured on), and benchmarks/EXAMPLES.md is rewritten from all of them.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_wrap import wrap_example  # noqa: E402
from common import EXAMPLES, machine, write_results  # noqa: E402

RESULTS = HERE / "examples.json"


def agent_of(name: str) -> str:
    found = [p.name for p in (EXAMPLES / name).glob("agent.*")]
    if len(found) != 1:
        raise SystemExit(f"examples/{name}: expected one agent.* file, found {found or 'none'}")
    return found[0]


def main() -> None:
    names = sys.argv[1:]
    if not names:
        raise SystemExit(__doc__)
    results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    for name in names:
        print(f"{name} ...", flush=True)
        load_before = os.getloadavg()[0]
        with tempfile.TemporaryDirectory() as out:
            report = wrap_example(name, agent_of(name), Path(out))
        report.pop("bundle")  # a temporary path
        # the machine's 1-minute load average before and after: wall times on a shared machine depend on it
        report["load_average"] = [load_before, os.getloadavg()[0]]
        results[name] = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine(), **report}
    print(write_results(RESULTS, dict(sorted(results.items())), report_md).read_text())


def _fidelity(metric: str, value: float) -> str:
    return f"{100 * value:.2f}%" if metric == "accuracy" else f"{value:.2g}"


def _near_tie(score: dict) -> str:
    """A value-based agent's agreement up to near-ties, beside its exact agreement."""
    if "near_tie" not in score:
        return ""
    return f"; {100 * score['near_tie']:.2f}% within {100 * score['near_tie_margin']:g}% of the best action value"


def report_md(results: dict) -> str:
    lines = [
        "# The examples, wrapped",
        "",
        "Rows from `python benchmarks/bench_examples.py NAME ...` (each `pwconvert wrap examples/NAME/agent.* "
        "examples/NAME/manifest.yaml` in a fresh process); CartPole and LunarLander are also wrapped by "
        "`benchmarks/run.py` (RESULTS.md). Reward: mean ± standard error over the evaluation episodes, the black box "
        "on the same seeds.",
        "",
        "| example | measured | fidelity metric | held-out | on the states the bundle visits | reward (black box) | wrap wall time | peak memory | load before / after |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        e = r["evaluation"]
        lines.append(
            f"| {name} | {r['measured']}, {r['machine']['cores']} cores | {r['metric']} | {_fidelity(r['metric'], r['fidelity']['test'])} | "
            f"{_fidelity(r['metric'], e['on_policy']['value'])} ({e['on_policy']['states']} states{_near_tie(e['on_policy'])}) | "
            f"{e['pwnet']['mean']:.1f} ± {e['pwnet']['se']:.1f} ({e['black_box']['mean']:.1f} ± {e['black_box']['se']:.1f}; {e['episodes']} episodes) | "
            f"{r['wall_seconds']:.0f} s | {r['peak_rss_mb_process']:.0f} MB | {' / '.join(f'{x:.1f}' for x in r.get('load_average', ())) or '-'} |"
        )
    lines += ["", "Load: the machine's 1-minute load average before and after the wrap; wall times on a shared machine grow with it.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
