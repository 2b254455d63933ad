"""Environments stepped in worker processes: the same data, the same bundle, and an environment's failure reported
with where it happened."""

from __future__ import annotations

import hashlib
import multiprocessing
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import EXAMPLE_AGENT, quick_manifest

from pwconvert.errors import EnvironmentSpecError
from pwconvert.manifest import EnvSpec
from pwconvert.pipeline.collect import random_policy, run_episodes
from pwconvert.pipeline.envpool import PIXELS, Processes, cores, env_pool, worker_count
from pwconvert.spaces import ActionSpace

FIELDS = ("obs", "actions", "executed", "explored", "episode", "step", "episode_seeds", "episode_returns", "episode_lengths", "rewards", "final_obs")


def test_workers_collect_exactly_what_one_process_does() -> None:
    """A pixel env registered in this test process (so the forked workers must inherit the registry), with exploration."""
    spec = EnvSpec("PWConvertDots-v0")
    runs = {p: run_episodes(spec, random_policy(ActionSpace("discrete", 5), 3), seed=11, episodes=9, num_envs=4, epsilon=0.2, processes=p) for p in (1, 3)}
    pool = env_pool(spec, 4, 3)
    pool.close()
    assert isinstance(pool, Processes)
    for field in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(runs[3], field)), np.asarray(getattr(runs[1], field)), err_msg=field)
    assert runs[1].explored.any() and len(runs[1]) > 9


def test_a_wrap_with_workers_writes_the_same_bundle(tmp_path: Path) -> None:
    from pwconvert.pipeline.wrap import wrap
    from pwconvert.runtime import Bundle

    contents = {}
    for processes in (1, 2):
        manifest = quick_manifest(tmp_path / f"m{processes}.yaml", data={"episodes": 6, "seed": 0, "num_envs": 4, "processes": processes},
                                  training={"prototype_size": 8, "epochs": 3, "seed": 0, "dagger": 1, "dagger_episodes": 4})
        bundle = wrap(EXAMPLE_AGENT, manifest, tmp_path / f"out{processes}").bundle
        vectors = np.load(bundle / "test_vectors.npz")
        meta = Bundle.load(bundle).meta
        contents[processes] = (
            hashlib.sha256((bundle / "weights.safetensors").read_bytes()).hexdigest(),
            {k: vectors[k].tobytes() for k in vectors.files},
            meta["metrics"]["evaluation"], meta["metrics"]["dagger"], meta["data"]["states"],
        )
    assert contents[1] == contents[2]


class _BreaksAtStep3(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        if self.t == 3:
            raise RuntimeError("the simulator lost its state")
        return np.zeros(2, np.float32), 1.0, False, False, {}


def test_a_failing_environment_in_a_worker_says_where_and_leaves_no_worker() -> None:
    if "PWConvertBreaks-v0" not in gym.registry:
        gym.register("PWConvertBreaks-v0", entry_point=_BreaksAtStep3)
    with pytest.raises(EnvironmentSpecError, match=r"raised RuntimeError: the simulator lost its state in step \(episode \d, step 2\)"):
        run_episodes(EnvSpec("PWConvertBreaks-v0"), random_policy(ActionSpace("discrete", 2), 0), seed=0, episodes=4, num_envs=4, processes=2)
    assert multiprocessing.active_children() == []


def test_worker_count_uses_every_core_for_pixels_only() -> None:
    assert worker_count(None, 16, PIXELS) == min(cores(), 16)
    assert worker_count(None, 16, 8) == 1
    assert worker_count(4, 2, 8) == 2 and worker_count(3, 16, 8) == 3
