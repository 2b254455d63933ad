"""What "within 1% of the best action value" says about behaviour: the black box itself, breaking near-ties at random.

    python benchmarks/bench_near_ties.py     # about a minute on 2 cores; writes near_ties.json and NEAR_TIES.md

wrap reports, for a value-based agent, the share of visited states where the black box values the wrapper's action
within NEAR_TIE of its best action's value, beside exact agreement: near-tied values are not disagreements about
behaviour, the issue's argument goes. This measures how far that holds. A policy that takes, on every state, an
action drawn at random (seeded) among those the black box values within a margin of its best scores 100% on the
near-tie measure at that margin by construction; its exact agreement and its reward, beside the black box's on the
same LONG_RUN episodes (wrap's evaluation seeds, then more), say what a near-tie costs when the policy drives.
"""

from __future__ import annotations

import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_dagger import LONG_RUN, _difference, long_run, within_bound  # noqa: E402
from bench_fidelity import _pct, _reward  # noqa: E402
from common import EXAMPLES, machine, write_results  # noqa: E402

CASES = {"LunarLander-v3, DQN (SB3)": ("lunarlander_dqn", "agent.zip")}
DRAW_SEED = 0
"""Seeds the draws among near-tied actions."""


def near_tie_policy(black_box, space, margin: float, rng: np.random.Generator):
    """On each state, an action drawn uniformly among those the black box values within `margin` (relative) of its
    best action's value."""

    def act(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        values = black_box.outputs(obs)
        best = values.max(axis=1, keepdims=True)
        allowed = values >= best - margin * np.abs(best)
        pick = np.argmax(rng.random(values.shape) * allowed, axis=1)  # the best action is always allowed
        return pick.astype(np.int64) + space.start, {}

    return act


def _case(example: str, agent: str) -> dict:
    from pwconvert.agents import load_black_box
    from pwconvert.manifest import load_manifest
    from pwconvert.pipeline.collect import labelled
    from pwconvert.pipeline.envs import make_env, spaces_of
    from pwconvert.pipeline.fidelity import NEAR_TIE, on_policy

    manifest = load_manifest(EXAMPLES / example / "manifest.yaml")
    observation, space = spaces_of(make_env(manifest.env), manifest.env)
    black_box = load_black_box(EXAMPLES / example / agent, manifest.agent, observation)
    actions = black_box.action_map(space)
    theirs = long_run(lambda obs: black_box.act(obs, actions), manifest)
    black_box_reward = theirs.return_stats()
    rows = []
    for margin in (NEAR_TIE, NEAR_TIE / 10):
        print(f"{example}: near-ties within {100 * margin:g}% broken at random ...", flush=True)
        visited = long_run(labelled(near_tie_policy(black_box, space, margin, np.random.default_rng(DRAW_SEED)), black_box, actions), manifest)
        score = on_policy(space, visited.actions, visited.extras["reference"], visited.extras["reference_outputs"], black_box.q_values, visited.episode)
        reward = visited.return_stats()
        rows.append({"margin": margin, **score, "reward": reward, "reward_difference": visited.return_difference(theirs),
                     "within_bound": within_bound(reward, black_box_reward)})
    return {"black_box_reward": black_box_reward, "near_tie_margin": NEAR_TIE, "policies": rows}


def run() -> dict:
    return {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine(), "long_run": LONG_RUN, "draw_seed": DRAW_SEED,
            "cases": {name: _case(*where) for name, where in CASES.items()}}


def report(r: dict) -> str:
    m = r["machine"]
    lines = [
        "# Near-ties broken at random: what the near-tie agreement says about behaviour",
        "",
        f"Measured {r['measured']} on {m['cpu']} ({m['cores']} cores), torch {m['torch']}. Rerun with `python benchmarks/bench_near_ties.py`. "
        f"The black box, taking on each state an action drawn at random (seed {r['draw_seed']}) among those it values within the margin of "
        f"its best action's value, drives {r['long_run']} episodes from wrap's evaluation seed, beside the black box itself on the same seeds. "
        "Agreement is with the black box's own action on the states the drawing policy visits (standard errors with episodes as the units); "
        "\"minus the black box\" is its return less the black box's, paired by seed.",
    ]
    for name, c in r["cases"].items():
        lines += ["", f"## {name} (black box: reward {_reward(c['black_box_reward'])})", "",
                  f"| near-ties within | exact agreement | within {100 * c['near_tie_margin']:g}% of the best value | reward | minus the black box | within 5% |",
                  "|---|---|---|---|---|---|"]
        for p in c["policies"]:
            lines.append(f"| {100 * p['margin']:g}% | {_pct(p['value'])} ± {_pct(p['se'])} | {_pct(p['near_tie'])} | {_reward(p['reward'])} | "
                         f"{_difference(p['reward_difference'])} | {'yes' if p['within_bound'] else 'no'} |")
    lines.append("")
    return "\n".join(lines)


def main() -> None:
    results = run()
    write_results(HERE / "near_ties.json", results, report)
    print(f"wrote {HERE / 'near_ties.json'} and {HERE / 'NEAR_TIES.md'}")


if __name__ == "__main__":
    main()
