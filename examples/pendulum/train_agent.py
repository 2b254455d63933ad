"""Train the Pendulum-v1 example agent (continuous torque) with stable-baselines3 SAC and save it as `agent.zip`.

    python examples/pendulum/train_agent.py            # 20k steps, about 2 minutes on 2 CPU cores

The continuous-control domain of benchmarks/reproduce/. The paper used Bipedal Walker with TD3; a competent
Bipedal Walker agent needs around a million steps, many hours on this machine, so Pendulum stands in. The greedy
policy is scored on 30 seeded episodes at the end; the script refuses to save an agent below -200 (swing-up solved).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC

COMPETENT = -200.0


def greedy_return(model: SAC, episodes: int, seed: int) -> float:
    env = gym.make("Pendulum-v1")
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
    return float(np.mean(returns))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("agent.zip"))
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = SAC("MlpPolicy", gym.make("Pendulum-v1"), learning_rate=1e-3, buffer_size=50_000, policy_kwargs={"net_arch": [64, 64]}, seed=args.seed, verbose=0)
    model.learn(total_timesteps=args.steps)
    score = greedy_return(model, 30, seed=10_000)
    if score < COMPETENT:
        raise SystemExit(f"greedy return {score:.1f} < {COMPETENT}; not saved. Try more --steps or another --seed.")
    model.save(args.out, exclude=["replay_buffer"])
    print(f"saved {args.out}: greedy return {score:.1f} on 30 evaluation episodes")


if __name__ == "__main__":
    main()
