"""Train the bundled CartPole-v1 agent with PPO and save its actor as TorchScript (`agent.pt`).

    python examples/cartpole/train_agent.py            # about 1-2 minutes on 2 CPU cores

The actor is the black box pwconvert wraps: `head(body(obs))`, logits over the two actions, where `head` is
the final nn.Linear. Training stops as soon as the deterministic (argmax) policy scores the maximum, 500, on
every one of 30 seeded evaluation episodes, and only then is the checkpoint written.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn


class CartPoleActor(nn.Module):
    """obs (B, 4) -> logits (B, 2); the latent pwconvert uses is `body`'s 64-d output."""

    def __init__(self) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Linear(4, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh())
        self.head = nn.Linear(64, 2)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(obs))


def _critic() -> nn.Module:
    return nn.Sequential(nn.Linear(4, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 1))


def evaluate(actor: nn.Module, episodes: int, seed: int) -> float:
    """Mean return of the greedy policy over `episodes` episodes seeded seed, seed+1, ..."""
    env = gym.make("CartPole-v1")
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            with torch.no_grad():
                action = int(actor(torch.as_tensor(obs[None], dtype=torch.float32)).argmax())
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def train(out: Path, seed: int, max_steps: int, num_envs: int = 8, horizon: int = 128) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(num_envs)])
    actor, critic = CartPoleActor(), _critic()
    params = list(actor.parameters()) + list(critic.parameters())
    optimizer = torch.optim.Adam(params, lr=2.5e-4, eps=1e-5)
    gamma, lam, clip, epochs, minibatches = 0.99, 0.95, 0.2, 4, 4
    obs, _ = envs.reset(seed=seed)
    updates = max_steps // (num_envs * horizon)
    started = time.time()
    for update in range(1, updates + 1):
        for group in optimizer.param_groups:
            group["lr"] = 2.5e-4 * (1.0 - (update - 1) / updates)
        buf_obs = np.zeros((horizon, num_envs, 4), np.float32)
        buf_act = np.zeros((horizon, num_envs), np.int64)
        buf_logp = np.zeros((horizon, num_envs), np.float32)
        buf_rew = np.zeros((horizon, num_envs), np.float32)
        buf_done = np.zeros((horizon, num_envs), np.float32)
        buf_val = np.zeros((horizon + 1, num_envs), np.float32)
        for t in range(horizon):
            with torch.no_grad():
                x = torch.as_tensor(obs, dtype=torch.float32)
                dist = torch.distributions.Categorical(logits=actor(x))
                action = dist.sample()
                buf_val[t] = critic(x).squeeze(-1).numpy()
            buf_obs[t], buf_act[t], buf_logp[t] = obs, action.numpy(), dist.log_prob(action).numpy()
            obs, reward, terminated, truncated, _ = envs.step(action.numpy())
            buf_rew[t], buf_done[t] = reward, np.logical_or(terminated, truncated)
        with torch.no_grad():
            buf_val[horizon] = critic(torch.as_tensor(obs, dtype=torch.float32)).squeeze(-1).numpy()
        # Generalised advantage estimation; the vector env resets a finished episode on the next step.
        advantages = np.zeros((horizon, num_envs), np.float32)
        running = np.zeros(num_envs, np.float32)
        for t in reversed(range(horizon)):
            alive = 1.0 - buf_done[t]
            delta = buf_rew[t] + gamma * buf_val[t + 1] * alive - buf_val[t]
            running = delta + gamma * lam * alive * running
            advantages[t] = running
        returns = advantages + buf_val[:horizon]
        b_obs = torch.as_tensor(buf_obs.reshape(-1, 4))
        b_act = torch.as_tensor(buf_act.reshape(-1))
        b_logp = torch.as_tensor(buf_logp.reshape(-1))
        b_adv = torch.as_tensor(advantages.reshape(-1))
        b_ret = torch.as_tensor(returns.reshape(-1))
        size = len(b_obs)
        for _ in range(epochs):
            order = torch.randperm(size)
            for chunk in order.split(size // minibatches):
                dist = torch.distributions.Categorical(logits=actor(b_obs[chunk]))
                ratio = (dist.log_prob(b_act[chunk]) - b_logp[chunk]).exp()
                adv = (b_adv[chunk] - b_adv[chunk].mean()) / (b_adv[chunk].std() + 1e-8)
                policy_loss = -torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv).mean()
                value_loss = 0.5 * (critic(b_obs[chunk]).squeeze(-1) - b_ret[chunk]).pow(2).mean()
                loss = policy_loss + 0.5 * value_loss - 0.01 * dist.entropy().mean()
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(params, 0.5)
                optimizer.step()
        if update % 5 == 0:
            score = evaluate(actor.eval(), 30, seed=10_000)
            actor.train()
            print(f"update {update}/{updates}  steps {update * num_envs * horizon}  greedy return {score:.1f}  {time.time() - started:.0f}s")
            if score >= 500.0:
                torch.jit.script(actor.eval()).save(str(out))
                print(f"saved {out}: greedy return 500 on 30 evaluation episodes")
                return
    raise SystemExit("did not reach a greedy return of 500; try another --seed or more --max-steps")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("agent.pt"))
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--max-steps", type=int, default=400_000)
    args = parser.parse_args()
    train(args.out, args.seed, args.max_steps)


if __name__ == "__main__":
    main()
