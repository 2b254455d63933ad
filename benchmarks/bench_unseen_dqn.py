"""A value-based agent that is not one of the examples, wrapped as a new user would: SB3 DQN on CartPole-v1.

    python benchmarks/bench_unseen_dqn.py     # about 5 minutes on 2 cores; writes unseen_dqn.json and UNSEEN_DQN.md

The agent is trained here with the RL Baselines3 Zoo's CartPole DQN settings (the best greedy checkpoint of every
5,000 steps kept), then `pwconvert init` writes the manifest and `pwconvert wrap` runs with every default. A second
wrap gives each action three more prototypes (seeded random states) beside init's one: the wrapper's capacity, not
its training, is what one prototype per action limits on this agent.
"""

from __future__ import annotations

import json
import sys
import tempfile
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import machine  # noqa: E402

STEPS = 80_000


def train(out: Path) -> float:
    """Train and save the best greedy checkpoint; its mean return over 10 seeded episodes."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)

    def greedy(model) -> float:
        env, returns = gym.make("CartPole-v1"), []
        for k in range(10):
            obs, _ = env.reset(seed=100 + k)
            done, total = False, 0.0
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                obs, reward, terminated, truncated, _ = env.step(int(action))
                total, done = total + float(reward), terminated or truncated
            returns.append(total)
        return float(np.mean(returns))

    class KeepBest(BaseCallback):
        best = -np.inf

        def _on_step(self) -> bool:
            if self.num_timesteps % 5000 == 0:
                score = greedy(self.model)
                if score > self.best:
                    self.best = score
                    self.model.save(out)
            return True

    model = DQN("MlpPolicy", gym.make("CartPole-v1"), learning_rate=2.3e-3, batch_size=64, buffer_size=100_000, learning_starts=1000,
                gamma=0.99, target_update_interval=10, train_freq=256, gradient_steps=128, exploration_fraction=0.16,
                exploration_final_eps=0.04, policy_kwargs={"net_arch": [256, 256]}, seed=0, verbose=0)
    keeper = KeepBest()
    model.learn(STEPS, callback=keeper)
    return keeper.best


def run() -> dict:
    import yaml

    from pwconvert.manifest.starter import starter_manifest
    from pwconvert.pipeline.wrap import wrap

    results: dict = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine(), "training_steps": STEPS, "wraps": {}}
    with tempfile.TemporaryDirectory() as folder:
        agent = Path(folder) / "dqn.zip"
        results["agent_greedy_return"] = train(agent)
        starter = yaml.safe_load(starter_manifest(agent, "CartPole-v1"))
        more = yaml.safe_load(starter_manifest(agent, "CartPole-v1"))
        for action in more["actions"]:
            action["prototypes"] += [{"name": f"{action['name']}, random state {k}", "weight": 1.0, "state": {"select": "random"}} for k in range(3)]
        for name, manifest in (("init's manifest (1 prototype per action)", starter), ("4 prototypes per action", more)):
            path = Path(folder) / "manifest.yaml"
            path.write_text(yaml.safe_dump(manifest, sort_keys=False))
            result = wrap(agent, path, Path(folder) / "out", force=True)
            meta = json.loads((result.bundle / "bundle.json").read_text())
            results["wraps"][name] = {
                "fidelity": meta["metrics"]["fidelity"], "evaluation": meta["metrics"]["evaluation"], "dagger": meta["metrics"]["dagger"],
                "seconds": sum(result.timings.values()), "training": {k: meta["training"][k] for k in ("epochs_run", "stopped", "prototype_size")},
            }
    return results


def report(r: dict) -> str:
    lines = [
        "# An unseen value-based agent: SB3 DQN on CartPole-v1, wrapped with every default",
        "",
        f"Measured {r['measured']}; rerun with `python benchmarks/bench_unseen_dqn.py`. The agent ({r['training_steps']} DQN steps, "
        f"best greedy checkpoint: {r['agent_greedy_return']:.1f} over 10 episodes) is wrapped from `pwconvert init`'s manifest, "
        "and again with three more prototypes per action.",
        "",
        "| manifest | on-policy accuracy | within 1% of best Q | held-out / training accuracy | reward (black box, same seeds) | DAgger rounds | wrap time |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, w in r["wraps"].items():
        fid, ev = w["fidelity"], w["evaluation"]
        rounds = " -> ".join(f"{100 * x['value']:.2f}%" for x in w["dagger"]["rounds"])
        lines.append(
            f"| {name} | {100 * fid['on_policy']:.2f}% ({ev['on_policy']['states']} states) | {100 * fid['on_policy_near_tie']:.2f}% | "
            f"{100 * fid['test']:.2f}% / {100 * fid['train']:.2f}% | {ev['pwnet']['mean']:.1f} ± {ev['pwnet']['se']:.1f} "
            f"({ev['black_box']['mean']:.1f} ± {ev['black_box']['se']:.1f}) | {rounds} (kept {w['dagger']['kept_round']}) | {w['seconds']:.0f} s |"
        )
    return "\n".join([*lines, ""])


def main() -> None:
    results = run()
    (HERE / "unseen_dqn.json").write_text(json.dumps(results, indent=2) + "\n")
    (HERE / "UNSEEN_DQN.md").write_text(report(results))
    print(report(results))


if __name__ == "__main__":
    main()
