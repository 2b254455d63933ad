"""Train the LunarLander-v3 example agent with stable-baselines3 (DQN or PPO) and save it as `agent.zip`.

    pip install stable-baselines3==2.9.2 "gymnasium[box2d]"
    python examples/lunarlander/train_agent.py --algo ppo --steps 1000000

Hyperparameters are the RL Baselines3 Zoo's for LunarLander. The greedy policy is evaluated on 30 seeded episodes
every `--every` steps and the best checkpoint is kept; the script refuses to save an agent below 200 (the score
at which LunarLander counts as solved).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

SOLVED = 200.0


def greedy_return(model: DQN | PPO, episodes: int, seed: int) -> float:
    env = gym.make("LunarLander-v3")
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(int(action))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


class KeepBest(BaseCallback):
    """Every `every` steps: score the greedy policy and save it when it beats the best so far."""

    def __init__(self, out: Path, every: int) -> None:
        super().__init__()
        self.out, self.every, self.best = out, every, -np.inf
        self.started, self.next = time.time(), every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next:
            self.next += self.every
            score = greedy_return(self.model, 30, seed=10_000)
            print(f"steps {self.num_timesteps}  greedy return {score:.1f}  {time.time() - self.started:.0f}s", flush=True)
            if score > self.best:
                self.best = score
                self.model.save(self.out)
        return True


def make_model(algo: str, seed: int) -> DQN | PPO:
    if algo == "dqn":
        return DQN(
            "MlpPolicy", gym.make("LunarLander-v3"), learning_rate=6.3e-4, batch_size=128, buffer_size=50_000,
            learning_starts=0, gamma=0.99, target_update_interval=250, train_freq=4, gradient_steps=-1,
            exploration_fraction=0.12, exploration_final_eps=0.1, policy_kwargs={"net_arch": [256, 256]}, seed=seed, verbose=0,
        )
    return PPO(
        "MlpPolicy", make_vec_env("LunarLander-v3", n_envs=16, seed=seed), n_steps=1024, batch_size=64, gae_lambda=0.98,
        gamma=0.999, n_epochs=4, ent_coef=0.01, seed=seed, verbose=0,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=["dqn", "ppo"], default="ppo")
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("agent.zip"))
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--every", type=int, default=50_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)  # small networks: one thread is faster than two fighting over the batch
    model = make_model(args.algo, args.seed)
    keeper = KeepBest(args.out, every=args.every)
    model.learn(total_timesteps=args.steps, callback=keeper)
    if keeper.best < SOLVED:
        args.out.unlink(missing_ok=True)
        raise SystemExit(f"best greedy return {keeper.best:.1f} < {SOLVED}; not saved. Try more --steps or another --seed.")
    print(f"saved {args.out}: greedy return {keeper.best:.1f} on 30 evaluation episodes")


if __name__ == "__main__":
    main()
