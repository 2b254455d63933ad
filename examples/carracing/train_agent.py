"""Train the bundled CarRacing-v3 agent: a CNN that drives from raw pixels, saved as TorchScript (`agent.pt`).

    python examples/carracing/train_agent.py            # 13 minutes on 2 CPU cores (peak memory 3.4 GB)

RL from pixels is slow on CPUs (CarRacing renders ~150 frames/s), so the CNN learns by behaviour cloning with
DAgger from a scripted driver that reads the track geometry (pure pursuit on the track's centre line, a speed
target that drops before corners, braking when too fast). The driver is only the teacher: the black box pwconvert
wraps is the CNN alone, which sees nothing but the 96x96 RGB frame (the speed bar at the bottom included).

Round 0 lets the driver drive, with random steering disturbances so that the data holds recoveries; each later
round lets the CNN drive and the driver label what it sees (DAgger); the CNN is retrained on everything so far.
The checkpoint is written only if the CNN's mean reward over the evaluation episodes is at least 90% of the
driver's on the same seeds.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn

ENV_ID = "CarRacing-v3"


class CarRacingActor(nn.Module):
    """obs (B, 96, 96, 3), pixel values 0..255 -> [steering, gas, brake]; the latent is `body`'s 256-d output."""

    def __init__(self) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(3, 16, 8, stride=4), nn.ReLU(),
            nn.Conv2d(16, 32, 4, stride=2), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1), nn.ReLU(),
            nn.Flatten(), nn.Linear(32 * 8 * 8, 256), nn.ReLU(),
        )
        self.head = nn.Linear(256, 3)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(obs.permute(0, 3, 1, 2) / 255.0))


class TrackDriver:
    """The teacher: reads the car's pose and the track's centre line from the simulator, never the pixels."""

    def __init__(self, fast: float = 110.0, slow: float = 45.0, gas: float = 0.4, gain: float = 2.5) -> None:
        self.fast, self.slow, self.gas, self.gain = fast, slow, gas, gain

    def __call__(self, env: gym.Env) -> np.ndarray:
        world = env.unwrapped
        track = np.array([tile[2:4] for tile in world.track])
        hull = world.car.hull
        position = np.array(hull.position)
        speed = float(np.linalg.norm(np.array(hull.linearVelocity)))
        forward = np.array([-math.sin(hull.angle), math.cos(hull.angle)])
        right = np.array([math.cos(hull.angle), math.sin(hull.angle)])
        n = len(track)
        nearest = int(np.argmin(((track - position) ** 2).sum(1)))
        # pure pursuit: aim at a point further ahead the faster the car goes
        aim = track[(nearest + int(5 + speed / 12)) % n] - position
        error = math.atan2(float(aim @ right), float(aim @ forward))
        steer = float(np.clip(self.gain * error / (1 + speed / 60), -1, 1))
        # the sharpest heading change 6..24 points ahead sets the speed target
        def heading(k: int) -> float:
            step = track[(nearest + k + 1) % n] - track[(nearest + k) % n]
            return math.atan2(step[1], step[0])
        turn = max(abs((heading(k) - heading(0) + math.pi) % (2 * math.pi) - math.pi) for k in range(6, 25, 6))
        excess = speed - (self.fast - (self.fast - self.slow) * min(1.0, turn))
        gas = self.gas if excess < 0 else 0.0
        brake = float(np.clip(0.04 * excess, 0, 1)) if excess > 0 else 0.0
        return np.array([steer, gas, brake], np.float32)


def drive(job: tuple[int, dict | None, float, bool]) -> tuple[np.ndarray, np.ndarray, float]:
    """One episode (in a worker process): the frames seen, the driver's labels for them, the episode's reward.

    `weights` None lets the driver drive; otherwise the CNN drives and the driver takes over with probability
    `beta` per step. `disturb` adds random steering pushes of 5-15 steps (round 0's recoveries).
    """
    seed, weights, beta, disturb = job
    torch.set_num_threads(1)
    rng = np.random.default_rng(seed)
    actor = None
    if weights is not None:
        actor = CarRacingActor()
        actor.load_state_dict(weights)
        actor.eval()
    driver, env = TrackDriver(), gym.make(ENV_ID)
    obs, _ = env.reset(seed=seed)
    frames, labels, total, push, push_left = [], [], 0.0, 0.0, 0
    while True:
        label = driver(env)
        frames.append(obs)
        labels.append(label)
        action = label.copy()
        if actor is not None and rng.random() >= beta:
            with torch.no_grad():
                action = actor(torch.as_tensor(obs[None], dtype=torch.float32))[0].numpy()
        if disturb:
            if push_left == 0 and rng.random() < 0.02:
                push, push_left = float(rng.uniform(-0.8, 0.8)), int(rng.integers(5, 16))
            if push_left > 0:
                action[0], push_left = float(np.clip(action[0] + push, -1, 1)), push_left - 1
        obs, reward, terminated, truncated, _ = env.step(np.clip(action, [-1, 0, 0], [1, 1, 1]))
        total += float(reward)
        if terminated or truncated:
            return np.stack(frames), np.stack(labels), total


def run_round(pool, seeds: list[int], weights: dict | None, beta: float, disturb: bool) -> tuple[np.ndarray, np.ndarray, list[float]]:
    results = pool.map(drive, [(s, weights, beta, disturb) for s in seeds])
    return np.concatenate([r[0] for r in results]), np.concatenate([r[1] for r in results]), [r[2] for r in results]


def fit(actor: CarRacingActor, frames: np.ndarray, labels: np.ndarray, epochs: int, seed: int) -> float:
    """Mean-squared error on [steering, gas, brake], steering weighted x4 (it is what keeps the car on the road)."""
    torch.manual_seed(seed)
    optimizer = torch.optim.Adam(actor.parameters(), lr=5e-4)
    weight = torch.tensor([4.0, 1.0, 1.0])
    targets = torch.as_tensor(labels)
    actor.train()
    loss_sum = 0.0
    for _ in range(epochs):
        order = torch.randperm(len(frames))
        loss_sum, batches = 0.0, 0
        for start in range(0, len(order), 128):
            idx = order[start:start + 128]
            batch = torch.as_tensor(frames[idx.numpy()], dtype=torch.float32)
            loss = ((actor(batch) - targets[idx]) ** 2 * weight).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            loss_sum, batches = loss_sum + loss.item(), batches + 1
        loss_sum /= batches
    actor.eval()
    return loss_sum


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("agent.pt"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rounds", type=int, default=5, help="DAgger rounds after the driver's own round")
    parser.add_argument("--episodes", type=int, default=8, help="episodes per DAgger round (round 0 has twice as many)")
    parser.add_argument("--eval-episodes", type=int, default=10)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(2)
    started = time.time()
    actor = CarRacingActor()
    next_seed = 10_000 * (args.seed + 1)

    def seeds(count: int) -> list[int]:
        nonlocal next_seed
        next_seed += count
        return list(range(next_seed - count, next_seed))

    with multiprocessing.get_context("spawn").Pool(2) as pool:
        frames, labels, _ = run_round(pool, seeds(2 * args.episodes), None, 1.0, disturb=True)
        loss = fit(actor, frames, labels, epochs=8, seed=args.seed)
        print(f"round 0: {len(frames)} frames from the driver, loss {loss:.4f}, {time.time() - started:.0f} s", flush=True)
        for round_ in range(1, args.rounds + 1):
            beta = 0.5 if round_ == 1 else 0.0
            new_frames, new_labels, rewards = run_round(pool, seeds(args.episodes), actor.state_dict(), beta, disturb=False)
            frames, labels = np.concatenate([frames, new_frames]), np.concatenate([labels, new_labels])
            loss = fit(actor, frames, labels, epochs=4, seed=args.seed + round_)
            print(f"round {round_}: CNN drove (driver share {beta}) for mean reward {np.mean(rewards):.1f}; {len(frames)} frames, "
                  f"loss {loss:.4f}, {time.time() - started:.0f} s", flush=True)
        test = list(range(1_000_000, 1_000_000 + args.eval_episodes))
        _, _, driver_rewards = run_round(pool, test, None, 1.0, disturb=False)
        _, _, cnn_rewards = run_round(pool, test, actor.state_dict(), 0.0, disturb=False)
    print(f"evaluation on seeds {test[0]}..{test[-1]}: CNN {np.mean(cnn_rewards):.1f} (min {np.min(cnn_rewards):.1f}), "
          f"driver {np.mean(driver_rewards):.1f} (min {np.min(driver_rewards):.1f}); {time.time() - started:.0f} s in all")
    if np.mean(cnn_rewards) < 0.9 * np.mean(driver_rewards):
        raise SystemExit("the CNN drives worse than 90% of the driver; not saving")
    torch.jit.script(actor).save(str(args.out))
    print(f"saved {args.out} ({args.out.stat().st_size / 1e3:.0f} KB)")


if __name__ == "__main__":
    main()
