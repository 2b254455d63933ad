"""Train the BipedalWalker-v3 example agent with stable-baselines3 SAC and save it as `agent.zip` beside this file.

    python examples/bipedalwalker/train_agent.py                 # 500k steps; resumes from checkpoints/ if present,
                                                                 # else from agent.zip (an empty replay buffer)
    python examples/bipedalwalker/train_agent.py --steps 800000  # train on from the last checkpoint

Hyperparameters are the RL Baselines3 Zoo's for BipedalWalker-v3 (SAC with state-dependent exploration). The run
is meant for the background: every `--every` steps it saves a checkpoint (model and replay buffer) under
`checkpoints/`, scores the greedy policy on 10 seeded episodes, keeps the best as `agent.zip` and rewrites
`training.json` with the figures so far. The figures in `training.json` are the ones reported for this agent.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback

HERE = Path(__file__).resolve().parent
ENV_ID = "BipedalWalker-v3"
GOAL = 280.0  # mean greedy return over 10 episodes asked of this example
EVAL_SEED = 10_000


def greedy_returns(model: SAC, episodes: int, seed: int) -> list[float]:
    env = gym.make(ENV_ID)
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


class Checkpoint(BaseCallback):
    """Every `every` steps: save model and replay buffer, score the greedy policy, keep the best, write the log."""

    def __init__(self, out: Path, ckpt: Path, log: Path, every: int, history: list[dict]) -> None:
        super().__init__()
        self.out, self.ckpt, self.log, self.every, self.history = out, ckpt, log, every, history
        self.best = max((h["mean_return"] for h in history), default=-np.inf)
        self.started = time.time()
        self.next = 0

    def _on_training_start(self) -> None:
        self.next = (self.num_timesteps // self.every + 1) * self.every

    def _on_step(self) -> bool:
        if self.num_timesteps < self.next:
            return True
        self.next += self.every
        self.ckpt.mkdir(parents=True, exist_ok=True)
        self.model.save(self.ckpt / "model.zip")
        self.model.save_replay_buffer(self.ckpt / "replay_buffer.pkl")
        returns = greedy_returns(self.model, 10, seed=EVAL_SEED)
        entry = {
            "steps": int(self.num_timesteps),
            "mean_return": float(np.mean(returns)),
            "std_return": float(np.std(returns)),
            "min_return": float(np.min(returns)),
            "seconds_this_run": round(time.time() - self.started, 1),
        }
        self.history.append(entry)
        if entry["mean_return"] > self.best:
            self.best = entry["mean_return"]
            self.model.save(self.out)
        self.log.write_text(json.dumps(summary(self.history), indent=2) + "\n")
        print(f"steps {entry['steps']}  greedy return {entry['mean_return']:.1f} +- {entry['std_return']:.1f}", flush=True)
        return True


def summary(history: list[dict]) -> dict:
    best = max(history, key=lambda h: h["mean_return"]) if history else None
    return {
        "env": ENV_ID,
        "algorithm": "SAC (stable-baselines3, RL Baselines3 Zoo hyperparameters)",
        "evaluation": f"greedy policy, 10 episodes, seeds {EVAL_SEED}..{EVAL_SEED + 9}",
        "goal_mean_return": GOAL,
        "best": best,
        "goal_met": bool(best and best["mean_return"] >= GOAL),
        "history": history,
    }


def make_model(seed: int) -> SAC:
    return SAC(
        "MlpPolicy", gym.make(ENV_ID), learning_rate=7.3e-4, buffer_size=300_000, batch_size=256, ent_coef="auto",
        gamma=0.98, tau=0.02, train_freq=64, gradient_steps=64, learning_starts=10_000, use_sde=True,
        policy_kwargs={"log_std_init": -3, "net_arch": [400, 300]}, seed=seed, verbose=0,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=500_000, help="total environment steps, counting resumed ones")
    parser.add_argument("--every", type=int, default=25_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=HERE / "agent.zip")
    args = parser.parse_args()
    torch.set_num_threads(1)
    ckpt, log = HERE / "checkpoints", HERE / "training.json"
    history = json.loads(log.read_text())["history"] if log.exists() else []
    if (ckpt / "model.zip").exists():
        model = SAC.load(ckpt / "model.zip", env=gym.make(ENV_ID))
        model.load_replay_buffer(ckpt / "replay_buffer.pkl")
        print(f"resumed at step {model.num_timesteps}", flush=True)
    elif args.out.exists() and history:
        # checkpoints/ is not committed: a fresh checkout keeps only the best agent. Its weights and optimizer go on
        # learning; the replay buffer starts empty, so the first `learning_starts` steps only collect.
        model = SAC.load(args.out, env=gym.make(ENV_ID))
        model.learning_starts = model.num_timesteps + model.learning_starts
        print(f"resumed from {args.out.name} at step {model.num_timesteps}, replay buffer empty", flush=True)
    else:
        model = make_model(args.seed)
    remaining = args.steps - model.num_timesteps
    if remaining > 0:
        keeper = Checkpoint(args.out, ckpt, log, args.every, history)
        model.learn(total_timesteps=remaining, callback=keeper, reset_num_timesteps=False)
    result = summary(history)
    log.write_text(json.dumps(result, indent=2) + "\n")
    best = result["best"]
    print(f"best greedy return {best['mean_return']:.1f} at step {best['steps']}; goal {GOAL}: "
          f"{'met' if result['goal_met'] else 'NOT met'}")


if __name__ == "__main__":
    main()
