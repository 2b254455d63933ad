"""Collection: steps per second of pwconvert's data collection against the environment's own speed.

Baselines measured in the same run: the environment stepped with random actions and nothing else (the limit),
and a naive loop that calls the black box's torch module on one observation per step.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from common import EXAMPLES

EPISODES = 30
REPEATS = 5  # this machine's timings wander by tens of percent: measurements are interleaved, the best kept
CASES = (("cartpole", "agent.pt"), ("lunarlander", "agent.zip"))


def _raw_env_speed(env_id: str, steps: int, seed: int = 0) -> float:
    import gymnasium as gym

    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    n = env.action_space.n
    started = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(n)))
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - started)


def _naive_torch_speed(env_id: str, module: torch.nn.Module, episodes: int, seed: int = 0) -> float:
    import gymnasium as gym

    env = gym.make(env_id)
    steps, started = 0, time.perf_counter()
    with torch.no_grad():
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            done = False
            while not done:
                action = int(module(torch.as_tensor(obs[None], dtype=torch.float32)).argmax())
                obs, _, terminated, truncated, _ = env.step(action)
                done, steps = terminated or truncated, steps + 1
    return steps / (time.perf_counter() - started)


def run() -> dict:
    from pwconvert.agents import load_black_box
    from pwconvert.agents.sb3 import rebuild
    from pwconvert.agents.torch_agents import load_torchscript
    from pwconvert.manifest import load_manifest
    from pwconvert.pipeline.collect import run_episodes
    from pwconvert.pipeline.envs import make_env, spaces_of

    results = {}
    for name, agent in CASES:
        manifest = load_manifest(EXAMPLES / name / "manifest.yaml")
        observation, space = spaces_of(make_env(manifest.env), manifest.env)
        black_box = load_black_box(EXAMPLES / name / agent, manifest.agent, observation)
        actions = black_box.action_map(space)
        black_box.act(np.zeros((1, *observation.shape), np.float32), actions)  # build the session outside the timing

        def collect(num_envs: int) -> float:
            started = time.perf_counter()
            data = run_episodes(manifest.env, lambda obs: black_box.act(obs, actions), seed=0, episodes=EPISODES, num_envs=num_envs)
            return len(data) / (time.perf_counter() - started)

        module = load_torchscript(EXAMPLES / name / agent) if agent.endswith(".pt") else rebuild(EXAMPLES / name / agent).actor
        measures = {
            "raw_env_random_actions": lambda: _raw_env_speed(manifest.env.id, 20_000 if name == "cartpole" else 10_000),
            "naive_torch_single_env": lambda: _naive_torch_speed(manifest.env.id, module, 5),
            **{f"pwconvert_{n}_envs": (lambda n=n: collect(n)) for n in (1, 8, 16)},
        }
        rounds = [{key: measure() for key, measure in measures.items()} for _ in range(REPEATS)]  # interleaved
        entry = {key: float(np.max([r[key] for r in rounds])) for key in measures}  # best of the rounds, for each
        for n in (8, 16):
            entry[f"ratio_to_raw_{n}_envs"] = entry[f"pwconvert_{n}_envs"] / entry["raw_env_random_actions"]
        entry["ratio_to_naive_16_envs"] = entry["pwconvert_16_envs"] / entry["naive_torch_single_env"]
        results[manifest.env.id] = entry
    return results


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
