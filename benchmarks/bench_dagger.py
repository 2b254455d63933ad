"""How much wrap's headline varies with the training seed: the default pipeline (first fit, then DAgger) at several.

    python benchmarks/bench_dagger.py     # about 15 minutes on 2 cores; writes dagger.json and DAGGER.md

bench_fidelity.py runs DAgger at one training seed. Its outcome on a value-based agent moves from run to run
(which round is kept, how often the kept wrapper ends in a state the agent never visits), so one run cannot say
whether a bound is met by the method or by the draw. Here, per example, on the same collected data, split and
prototypes: the default first fit and DAgger rounds at each training seed, then the kept wrapper drives the 30
evaluation episodes (wrap's seeds) with the black box labelling every state it visits, beside the black box's own
reward on those seeds. The first seed is bench_fidelity's.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_fidelity import EPISODES, _drive, _pct, _reward, _train, _warm_up, seed_spread  # noqa: E402
from common import example_data, machine  # noqa: E402

SEEDS = 5
CASES = {"LunarLander-v3, DQN (SB3)": ("lunarlander_dqn", "agent.zip"), "LunarLander-v3, PPO (SB3)": ("lunarlander", "agent.zip")}
REWARD_BOUND = 0.05
"""The issue's bound: the wrapper's mean reward within 5% of the black box's."""


def _seed(data, seed: int) -> dict:
    from pwconvert.pipeline.dagger import dagger, wrapper_policy

    manifest = replace(data.manifest, training=replace(data.manifest.training, seed=seed))
    first = _train(data, manifest.training)
    rounds = dagger(first, data.prototype_latents, data.weights, (), data.latents, data.targets, data.splits, manifest, data.black_box, data.actions,
                    agent_values=data.agent_values)
    driven = _drive(wrapper_policy(rounds.trained.model, data.black_box, data.actions), data, manifest.evaluation.seed)
    return {"seed": seed, "kept_round": rounds.kept, "rounds": len(rounds.rounds), "held_out": rounds.trained.fidelity["test"],
            "seconds": first.seconds + sum(r.get("train_seconds", 0.0) for r in rounds.rounds), "on_policy": driven}


def run() -> dict:
    from pwconvert.pipeline.collect import run_episodes

    results: dict = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine(), "episodes": EPISODES, "cases": {}}
    _warm_up()
    for name, (example, agent) in CASES.items():
        data = example_data(example, agent)
        base = data.manifest.training.seed
        black_box = run_episodes(data.manifest.env, lambda obs: data.black_box.act(obs, data.actions), seed=data.manifest.evaluation.seed,
                                 episodes=EPISODES, num_envs=16, keep_obs=False)
        rows = []
        for k in range(SEEDS):
            print(f"{name}, training seed {base + k} ...", flush=True)
            rows.append(_seed(data, base + k))
        results["cases"][name] = over_seeds({"black_box_reward": black_box.return_stats(), "seeds": rows})
    return results


def over_seeds(case: dict) -> dict:
    """`case` with, per seed, whether its reward meets the bound, and the spread over seeds of each headline figure."""
    bb = case["black_box_reward"]["mean"]
    seeds = [{**s, "within_bound": s["on_policy"]["reward"]["mean"] >= bb - REWARD_BOUND * abs(bb)} for s in case["seeds"]]
    figures = {"on_policy": [s["on_policy"]["value"] for s in seeds], "reward": [s["on_policy"]["reward"]["mean"] for s in seeds]}
    if "near_tie" in seeds[0]["on_policy"]:
        figures["near_tie"] = [s["on_policy"]["near_tie"] for s in seeds]
    spread = {key: seed_spread(values, mean="mean") for key, values in figures.items()}
    return {**case, "seeds": seeds, "over_seeds": {"count": len(seeds), "within_bound": sum(s["within_bound"] for s in seeds), **spread}}


def _summary(spread: dict[str, float], show) -> str:
    """Mean ± standard error (min-max) over the seeds, each figure as `show` prints it."""
    return f"{show(spread['mean'])} ± {show(spread['standard_error'])} ({show(spread['min'])}-{show(spread['max'])})"


def report(r: dict) -> str:
    m = r["machine"]
    lines = [
        "# DAgger over training seeds: how much one wrap's headline varies",
        "",
        f"Measured {r['measured']} on {m['cpu']} ({m['cores']} cores), torch {m['torch']}. Rerun with `python benchmarks/bench_dagger.py`. "
        f"Per training seed: the default first fit and DAgger rounds on the same collected data, split and prototypes; the kept wrapper "
        f"then drives the {r['episodes']} evaluation episodes, beside the black box on the same seeds. A reward meets the bound when it "
        f"is at least {100 * (1 - REWARD_BOUND):.0f}% of the black box's mean (both are 30-episode means with the standard errors shown).",
    ]
    for name, c in r["cases"].items():
        bb = c["black_box_reward"]
        value_based = "near_tie" in c["seeds"][0]["on_policy"]
        lines += ["", f"## {name} (black box: reward {_reward(bb)})", "",
                  "| training seed | kept round of rounds run | held-out accuracy | on-policy accuracy | within 1% of best value | reward | within 5% | training time |",
                  "|---|---|---|---|---|---|---|---|"]
        for s in c["seeds"]:
            score = s["on_policy"]
            tie = _pct(score["near_tie"]) if value_based else "-"
            lines.append(f"| {s['seed']} | {s['kept_round']} of {s['rounds'] - 1} | {_pct(s['held_out'])} | {_pct(score['value'])} | {tie} | "
                         f"{_reward(score['reward'])} | {'yes' if s['within_bound'] else 'no'} | {s['seconds']:.1f} s |")
        spread = c["over_seeds"]
        summary = [f"on-policy accuracy {_summary(spread['on_policy'], _pct)}"]
        if value_based:
            summary.append(f"within 1% of the best value {_summary(spread['near_tie'], _pct)}")
        summary.append(f"reward {_summary(spread['reward'], lambda v: f'{v:.1f}')}")
        lines += ["", f"Over the {spread['count']} seeds (mean ± standard error, min-max): {', '.join(summary)}."]
    lines.append("")
    return "\n".join(lines)


def main() -> None:
    results = run()
    (HERE / "dagger.json").write_text(json.dumps(results, indent=2) + "\n")
    (HERE / "DAGGER.md").write_text(report(results))
    print(f"wrote {HERE / 'dagger.json'} and {HERE / 'DAGGER.md'}")


if __name__ == "__main__":
    main()
