"""Epsilon-greedy collection and evaluation (the PW-Net paper's 0.05) in a deterministic setting.

    python benchmarks/bench_epsilon.py      # about 3 minutes on 2 cores; rewrites benchmarks/epsilon.json and EPSILON.md

The setting: the CartPole example agent (examples/cartpole/agent.pt, greedy, 500 on every seeded episode) in
CartPole-v1 made deterministic: every reset starts from the state of seed 0, whatever the episode's seed, so greedy
episodes repeat exactly (what an ALE game with repeat_action_probability=0 and no no-op starts does, at a fraction of
the cost: the Breakout example alone wraps in about 10 minutes here, the whole benchmark must fit in less). The
example manifest is wrapped three times, changing only data.epsilon and evaluation.epsilon (and 100 evaluation
episodes instead of 30):

- greedy: data.epsilon 0, evaluation.epsilon 0 (pwconvert before exploration existed);
- greedy data, explored evaluation: data.epsilon 0, evaluation.epsilon 0.05;
- explored: data.epsilon 0.05, evaluation.epsilon 0.05.

For each: distinct episodes collected, held-out and on-policy fidelity, the bundle's and the black box's reward on
the evaluation seeds (both explore with the same seeded draws), the warnings wrap gave, and, as a check on what the
bundle learned, its greedy reward beside the black box's on ordinary CartPole-v1 (seeded random starts).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import gymnasium as gym
import yaml
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import EXAMPLES, machine, write_results  # noqa: E402

ENV_ID = "PWBenchFixedStartCartPole-v1"
AGENT = EXAMPLES / "cartpole" / "agent.pt"
SETTINGS = {
    "greedy": (0.0, 0.0),
    "greedy data, explored evaluation": (0.0, 0.05),
    "explored": (0.05, 0.05),
}
"""name -> (data.epsilon, evaluation.epsilon)."""
EVALUATION_EPISODES = 100
"""More than the example manifest's 30: under exploration the rewards vary, and the bundle and the black box are compared."""
ORDINARY_EPISODES = 30
ORDINARY_SEED = 3_000_000


class FixedStartCartPole(CartPoleEnv):
    """CartPole-v1 whose every reset is the reset of seed 0: a deterministic environment for a greedy agent."""

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        return super().reset(seed=0, options=options)


def register() -> None:
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point=FixedStartCartPole, max_episode_steps=500)


def manifest(folder: Path, name: str, data_epsilon: float, evaluation_epsilon: float) -> Path:
    raw = yaml.safe_load((EXAMPLES / "cartpole" / "manifest.yaml").read_text())
    raw["name"] = name
    raw["env"]["id"] = ENV_ID
    raw["data"]["epsilon"] = data_epsilon
    raw["evaluation"] = {**(raw.get("evaluation") or {}), "episodes": EVALUATION_EPISODES, "epsilon": evaluation_epsilon}
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def ordinary(bundle_path: Path) -> dict:
    """Greedy reward of the bundle and of the black box on ordinary CartPole-v1 (seeded random starts)."""
    from pwconvert.agents import load_black_box
    from pwconvert.manifest import AgentSpec, EnvSpec
    from pwconvert.pipeline.collect import labelled, run_episodes
    from pwconvert.runtime import Bundle

    bundle = Bundle.load(bundle_path)
    black_box = load_black_box(AGENT, AgentSpec.from_source(bundle.meta["source_agent"]), bundle.observation_space)
    actions = black_box.action_map(bundle.action_space)
    spec = EnvSpec("CartPole-v1")
    ours = run_episodes(spec, labelled(lambda obs: (bundle.run(obs)["action"], {}), black_box, actions), seed=ORDINARY_SEED,
                        episodes=ORDINARY_EPISODES, num_envs=16, keep_obs=False)
    theirs = run_episodes(spec, lambda obs: black_box.act(obs, actions), seed=ORDINARY_SEED, episodes=ORDINARY_EPISODES, num_envs=16, keep_obs=False)
    return {
        "episodes": ORDINARY_EPISODES,
        "seed": ORDINARY_SEED,
        "bundle_reward": ours.return_stats(),
        "black_box_reward": theirs.return_stats(),
        "accuracy_on_visited": bundle.action_space.fidelity(ours.actions, ours.extras["reference"]),
    }


def main() -> None:
    from pwconvert.pipeline.wrap import wrap

    register()
    started = time.perf_counter()
    results: dict = {
        "measured": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": machine(),
        "setting": f"{ENV_ID}: CartPole-v1 reset from seed 0's state every episode; agent examples/cartpole/agent.pt; examples/cartpole/manifest.yaml",
        "settings": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for index, (label, (data_epsilon, evaluation_epsilon)) in enumerate(SETTINGS.items()):
            print(f"{label} ...", flush=True)
            t = time.perf_counter()
            result = wrap(AGENT, manifest(folder, f"setting{index}", data_epsilon, evaluation_epsilon), folder / "out")
            seconds = time.perf_counter() - t
            meta = json.loads((result.bundle / "bundle.json").read_text())
            evaluation = meta["metrics"]["evaluation"]
            results["settings"][label] = {
                "data_epsilon": data_epsilon,
                "evaluation_epsilon": evaluation_epsilon,
                "episodes": meta["data"]["episodes"],
                "distinct_episodes": meta["data"]["distinct_episodes"],
                "explored_share": meta["data"]["explored_share"],
                "states": meta["data"]["states"],
                "held_out_accuracy": meta["metrics"]["fidelity"]["test"],
                "on_policy_accuracy": evaluation["on_policy"]["value"],
                "on_policy_states": evaluation["on_policy"]["states"],
                "evaluation_episodes": evaluation["episodes"],
                "bundle_reward": evaluation["pwnet"],
                "black_box_reward": evaluation["black_box"],
                "dagger_rounds": [r["value"] for r in meta["metrics"]["dagger"]["rounds"]],
                "warnings": meta["data"]["warnings"],
                "ordinary_cartpole": ordinary(result.bundle),
                "wrap_seconds": seconds,
            }
    results["seconds"] = time.perf_counter() - started
    print(write_results(HERE / "epsilon.json", results, report).read_text())


def _reward(stats: dict | None) -> str:
    return "n/a" if not stats else f"{stats['mean']:.1f} ± {stats['se']:.1f}"


def report(r: dict) -> str:
    m = r["machine"]
    lines = [
        "# Exploration: data.epsilon and evaluation.epsilon in a deterministic setting",
        "",
        f"Measured {r['measured']} on {m['cpu']} ({m['cores']} cores); rerun with `python benchmarks/bench_epsilon.py` "
        f"({r['seconds']:.0f} s this time). Setting: {r['setting']}. Every reset starts from the same state, so a greedy "
        "agent plays the same episode every time (as an ALE game without sticky actions or no-op starts does). Exploration "
        "executes a seeded uniform random action with probability epsilon at each step; the label trained on is always the "
        "black box's greedy action. Evaluation rewards: the bundle and the black box on the same seeds with the same "
        "random draws.",
        "",
        "| setting | data.epsilon | evaluation.epsilon | distinct episodes | held-out accuracy | on-policy accuracy | bundle reward | black box reward "
        "| CartPole-v1: bundle / black box reward, accuracy |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, s in r["settings"].items():
        o = s["ordinary_cartpole"]
        lines.append(
            f"| {label} | {s['data_epsilon']:g} | {s['evaluation_epsilon']:g} | {s['distinct_episodes']} of {s['episodes']} | "
            f"{100 * s['held_out_accuracy']:.2f}% | {100 * s['on_policy_accuracy']:.2f}% ({s['on_policy_states']} states) | "
            f"{_reward(s['bundle_reward'])} | {_reward(s['black_box_reward'])} | "
            f"{_reward(o['bundle_reward'])} / {_reward(o['black_box_reward'])}, {100 * o['accuracy_on_visited']:.2f}% |"
        )
    lines += [
        "",
        f"Rewards over {r['settings']['greedy']['evaluation_episodes']} evaluation episodes (mean ± standard error); the black "
        "box's is the same in every explored row because it meets the same seeded random actions. The last column: each "
        f"bundle and the black box, greedy, on {r['settings']['greedy']['ordinary_cartpole']['episodes']} episodes of ordinary "
        "CartPole-v1 (seeded random starts, never seen in any setting's data), and the bundle's accuracy against the black "
        "box on the states it visits there: how much of the agent the bundle learned beyond the states it was shown.",
        "",
        "Warnings `pwconvert wrap` gave (on stderr, and in bundle.json's `data.warnings`):",
        "",
    ]
    for label, s in r["settings"].items():
        lines += [f"- {label}: " + ("; ".join(s["warnings"]) if s["warnings"] else "none")]
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
