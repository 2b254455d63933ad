"""Where a wrap's states come from: the seam between the pipeline and whatever steps the environment.

A data source yields whole episodes (or a step budget) of observations with the policy's actions and extras (the
black box's latents and outputs), episode k seeded `seed + k`, large observations kept on disk (see
pipeline.collect). The training data of `wrap` and `compare` comes from `data_source(manifest)`; a backend is a class
with `collect` and an entry in SOURCES: `local` (this machine, environments in worker processes: pipeline.envpool),
`ray` (episodes sharded by seed over Ray tasks: pipeline.ray_source). `minari` is a stored dataset
(pipeline.minari_data), chosen by `data.minari`: its states come from the dataset, relabelled by the black box.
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
    """The manifest's environment, `num_envs` at a time (one batched policy call per step, in this process; the
    environments in `processes` workers, pipeline.envpool); `epsilon` explores (pipeline.collect: seeded per episode,
    the label stays the policy's greedy action)."""

    env: EnvSpec
    num_envs: int
    epsilon: float = 0.0
    processes: int | None = 1

    def collect(self, policy: Policy, seed: int, episodes: int | None = None, steps: int | None = None, progress: Progress | None = None) -> Trajectories:
        return run_episodes(self.env, policy, seed=seed, episodes=episodes, steps=steps, num_envs=self.num_envs, progress=progress, epsilon=self.epsilon,
                            processes=self.processes)


def _minari(manifest: Manifest) -> DataSource:
    from pwconvert.pipeline.minari_data import MinariSource

    return MinariSource(manifest.data.minari, manifest.path, manifest.env)


def _ray(manifest: Manifest) -> DataSource:
    from pwconvert.pipeline.ray_source import RaySource

    spec = manifest.data
    return RaySource(manifest.env, spec.num_envs, spec.epsilon, spec.ray_address, spec.processes)


SOURCES: dict[str, Callable[[Manifest], DataSource]] = {
    "local": lambda manifest: LiveEnv(manifest.env, manifest.data.num_envs, manifest.data.epsilon, manifest.data.processes),
    "ray": _ray,
    "minari": _minari,
}


def data_source(manifest: Manifest, backend: str | None = None) -> DataSource:
    """The manifest's source: `data.minari` when given, else `data.backend` (or `backend`, when named)."""
    return SOURCES[backend or ("minari" if manifest.data.minari else manifest.data.backend)](manifest)


def collect_black_box(black_box, manifest: Manifest, actions, show_progress: bool) -> Trajectories:
    """The training data: the black box drives, every state labelled with its action, latent and output."""
    spec = manifest.data
    total = spec.episodes if spec.episodes is not None else spec.steps
    policy = lambda obs: black_box.act(obs, actions)  # noqa: E731
    if spec.backend == "ray" and not spec.minari:  # the actors rebuild the black box from its graph
        from pwconvert.pipeline.ray_source import GraphPolicy

        policy = GraphPolicy(black_box.split.graph.SerializeToString(), actions)
    with Progress("collecting", total=total, enabled=show_progress) as bar:
        return data_source(manifest).collect(policy, seed=spec.seed, episodes=spec.episodes, steps=spec.steps, progress=bar)
