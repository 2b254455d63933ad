"""Small stable-baselines3 agents trained once per test session: every supported algorithm and policy.

They are trained for a few hundred steps only: the tests check that pwconvert reproduces what SB3 itself
does with a checkpoint, which needs real zips, not competent agents.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pixel_envs


@dataclass(frozen=True)
class Zoo:
    path: Path
    env_id: str
    algorithm: str
    policy: str


# name: (algorithm, policy, env id, constructor options, training steps)
SPECS = {
    "ppo": ("PPO", "MlpPolicy", "CartPole-v1", {"n_steps": 64, "batch_size": 32, "n_epochs": 1}, 64),
    "a2c": ("A2C", "MlpPolicy", "CartPole-v1", {"n_steps": 8}, 64),
    "dqn": ("DQN", "MlpPolicy", "CartPole-v1", {"learning_starts": 50, "buffer_size": 1000}, 200),
    "ppo-box": ("PPO", "MlpPolicy", "Pendulum-v1", {"n_steps": 64, "batch_size": 32, "n_epochs": 1}, 64),
    "a2c-box": ("A2C", "MlpPolicy", "Pendulum-v1", {"n_steps": 8}, 64),
    "sac": ("SAC", "MlpPolicy", "Pendulum-v1", {"learning_starts": 50, "buffer_size": 1000}, 150),
    "td3": ("TD3", "MlpPolicy", "Pendulum-v1", {"learning_starts": 50, "buffer_size": 1000, "policy_kwargs": {"net_arch": [32, 32], "activation_fn": "Tanh"}}, 150),
    "ppo-cnn": ("PPO", "CnnPolicy", "PWConvertDots-v0", {"n_steps": 32, "batch_size": 16, "n_epochs": 1}, 32),
    "dqn-cnn": ("DQN", "CnnPolicy", "PWConvertDots-v0", {"learning_starts": 20, "buffer_size": 200}, 60),
    "sac-cnn": ("SAC", "CnnPolicy", "PWConvertDotsContinuous-v0", {"learning_starts": 20, "buffer_size": 200}, 40),
    "td3-cnn": ("TD3", "CnnPolicy", "PWConvertDotsContinuous-v0", {"learning_starts": 20, "buffer_size": 200}, 40),
    "ppo-stacked": ("PPO", "CnnPolicy", "PWConvertDots-v0", {"n_steps": 32, "batch_size": 16, "n_epochs": 1}, 32),
}
WRAPPERS = {"ppo-stacked": (("GrayscaleObservation", {}), ("FrameStackObservation", {"stack_size": 4}))}
"""Agents trained on a wrapped env: the manifest declares the same wrappers (env.wrappers)."""


def train(name: str, folder: Path) -> Zoo:
    import stable_baselines3 as sb3
    import torch

    pixel_envs.register()
    algorithm, policy, env_id, options, steps = SPECS[name]
    options = dict(options)
    if "policy_kwargs" in options and isinstance(options["policy_kwargs"].get("activation_fn"), str):
        options["policy_kwargs"] = {**options["policy_kwargs"], "activation_fn": getattr(torch.nn, options["policy_kwargs"]["activation_fn"])}
    from pwconvert.manifest import EnvSpec
    from pwconvert.pipeline.envs import make_env

    env = make_env(EnvSpec(env_id, wrappers=WRAPPERS.get(name, ())))
    model = getattr(sb3, algorithm)(policy, env, seed=0, verbose=0, **options)
    model.learn(total_timesteps=steps)
    path = folder / f"{name}.zip"
    model.save(path)
    return Zoo(path, env_id, algorithm, policy)


def rewrite_zip(source: Path, target: Path, change) -> Path:
    """Copy an SB3 zip, passing each member's bytes through `change(name, content)`."""
    import zipfile

    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for item in old.namelist():
            new.writestr(item, change(item, old.read(item)))
    return target


def evil_pickle(marker: Path) -> bytes:
    """A pickle that creates `marker` when (and only when) it is unpickled."""
    import os
    import pickle

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    return pickle.dumps(Evil())
