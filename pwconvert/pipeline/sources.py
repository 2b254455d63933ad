"""Where a wrap's states come from: the seam between the pipeline and whatever steps the environment.

A data source yields whole episodes (or a step budget) of observations with the policy's actions and extras (the
black box's latents and outputs), episode k seeded `seed + k`, large observations kept on disk (see
pipeline.collect). The training data of `wrap` and `compare` comes from `data_source(manifest)`; a new backend (parallel
processes, Ray actors, a stored dataset) is a class with `collect` and an entry in SOURCES (the names are the
manifest's `data.backend` values to come: `local`, `ray`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from pwconvert.manifest import EnvSpec, Manifest
from pwconvert.pipeline.collect import Policy, Trajectories, run_episodes
from pwconvert.progress import Progress


class DataSource(Protocol):
    def collect(self, policy: Policy, seed: int, episodes: int | None = None, steps: int | None = None, progress: Progress | None = None) -> Trajectories:
        """Episodes `seed`, `seed + 1`, ... (or `steps` states) driven by `policy`, in (episode, step) order."""
        ...


@dataclass(frozen=True)
class LiveEnv:
    """The manifest's environment stepped in this process, `num_envs` at a time (one batched policy call per step);
    `epsilon` explores (pipeline.collect: seeded per episode, the label stays the policy's greedy action)."""

    env: EnvSpec
    num_envs: int
    epsilon: float = 0.0

    def collect(self, policy: Policy, seed: int, episodes: int | None = None, steps: int | None = None, progress: Progress | None = None) -> Trajectories:
        return run_episodes(self.env, policy, seed=seed, episodes=episodes, steps=steps, num_envs=self.num_envs, progress=progress, epsilon=self.epsilon)


SOURCES: dict[str, Callable[[Manifest], DataSource]] = {
    "local": lambda manifest: LiveEnv(manifest.env, manifest.data.num_envs, manifest.data.epsilon),
}


def data_source(manifest: Manifest, backend: str = "local") -> DataSource:
    return SOURCES[backend](manifest)


def collect_black_box(black_box, manifest: Manifest, actions, show_progress: bool) -> Trajectories:
    """The training data: the black box drives, every state labelled with its action, latent and output."""
    spec = manifest.data
    total = spec.episodes if spec.episodes is not None else spec.steps
    with Progress("collecting", total=total, enabled=show_progress) as bar:
        return data_source(manifest).collect(lambda obs: black_box.act(obs, actions), seed=spec.seed, episodes=spec.episodes, steps=spec.steps, progress=bar)
