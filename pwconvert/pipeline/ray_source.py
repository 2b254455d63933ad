"""`data.backend: ray`: the collection's episodes sharded by seed over Ray actors, on a cluster or a local instance.

Actor j runs a contiguous range of episode numbers with pipeline.collect (episode k is still seeded `seed + k`, and
its exploration draws come from that seed), driving the black box's own ONNX graph in onnxruntime, the graph and
session settings the local backend runs; the shards come back in episode order and are joined into one
Trajectories, the same data the local backend collects. The environment id must be makeable on every Ray worker
(registered by gymnasium or by a package the workers import).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from pwconvert.errors import ManifestError, PWConvertError
from pwconvert.manifest import EnvSpec
from pwconvert.pipeline.actions import ActionMap
from pwconvert.pipeline.collect import ObsStore, Policy, Trajectories, run_episodes
from pwconvert.progress import Progress

INSTALL = "pip install 'pwconvert[ray]' (or pip install ray)"


@dataclass
class GraphPolicy:
    """The black box as a policy that travels: its ONNX graph's bytes and its action map; the onnxruntime session is
    made where it first runs (BlackBox.act's computation: the same graph, session settings and chunking)."""

    graph: bytes
    actions: ActionMap
    _session: Any = None

    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        from pwconvert.agents.blackbox import HEAD_OUTPUT
        from pwconvert.agents.onnx_graph import LATENT
        from pwconvert.runtime.sessions import make_session, run_chunked

        if self._session is None:
            self._session = make_session(self.graph)
        z, y = run_chunked(self._session, [LATENT, HEAD_OUTPUT], obs)
        return self.actions.black_box_actions(y), {"latents": z, "outputs": y}

    def __getstate__(self) -> dict[str, Any]:
        return {"graph": self.graph, "actions": self.actions, "_session": None}


def import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ManifestError(f"data.backend: ray needs the ray package, which is not installed: {INSTALL}; or set data.backend: local.") from exc
    return ray


def shards(episodes: int, workers: int) -> list[tuple[int, int]]:
    """(first episode, count) per worker: contiguous, in order, sizes differing by at most one."""
    base, extra = divmod(episodes, workers)
    bounds = np.cumsum([0] + [base + (w < extra) for w in range(workers)])
    return [(int(bounds[w]), int(bounds[w + 1] - bounds[w])) for w in range(workers) if bounds[w + 1] > bounds[w]]


def _collect_shard(env: EnvSpec, policy: GraphPolicy, seed: int, episodes: int, num_envs: int, epsilon: float) -> Trajectories:
    """One actor's share, with its observations in memory (a Rows file does not travel)."""
    data = run_episodes(env, policy, seed=seed, episodes=episodes, num_envs=num_envs, epsilon=epsilon)
    return replace(data, obs=np.asarray(data.obs))


def join(parts: list[Trajectories]) -> Trajectories:
    """Shards in episode order as one Trajectories (episode numbers offset; large observations go to disk again)."""
    store = ObsStore()
    for part in parts:
        store.append(part.obs)
    offsets = np.cumsum([0] + [len(p.episode_seeds) for p in parts])
    cat = lambda name: np.concatenate([getattr(p, name) for p in parts])  # noqa: E731 - a local shorthand
    explored = parts[0].explored is not None
    return Trajectories(
        obs=store.finish(np.arange(sum(len(p) for p in parts))),
        actions=cat("actions"),
        episode=np.concatenate([p.episode + offset for p, offset in zip(parts, offsets)]).astype(np.int32),
        step=cat("step"),
        extras={k: np.concatenate([p.extras[k] for p in parts]) for k in parts[0].extras},
        episode_seeds=cat("episode_seeds"), episode_returns=cat("episode_returns"), episode_lengths=cat("episode_lengths"),
        episode_complete=cat("episode_complete"),
        executed=cat("executed") if explored else None, explored=cat("explored") if explored else None, epsilon=parts[0].epsilon,
        rewards=cat("rewards"), final_obs=cat("final_obs"), episode_terminated=cat("episode_terminated"),
    )


@dataclass(frozen=True)
class RaySource:
    """Episodes over Ray actors (one CPU each, as many as the cluster's CPUs or `workers`, at most one per episode)."""

    env: EnvSpec
    num_envs: int
    epsilon: float = 0.0
    address: str | None = None
    """A Ray cluster's address (`ray://host:10001`, `auto`); None: a new local Ray instance, ended afterwards."""
    workers: int | None = None

    def collect(self, policy: Policy, seed: int, episodes: int | None = None, steps: int | None = None, progress: Progress | None = None) -> Trajectories:
        if episodes is None:
            raise ManifestError("data.backend: ray shards whole episodes by seed: give data.episodes instead of data.steps, or set data.backend: local.")
        if not isinstance(policy, GraphPolicy):
            raise TypeError("RaySource collects with a GraphPolicy (the black box's ONNX graph), which can travel to the actors")
        ray = import_ray()
        ray.init(address=self.address or "local", include_dashboard=False, log_to_driver=False, configure_logging=False)
        try:
            return self._collect(ray, policy, seed, episodes, progress)
        finally:
            ray.shutdown()

    def _collect(self, ray: Any, policy: GraphPolicy, seed: int, episodes: int, progress: Progress | None) -> Trajectories:
        workers = self.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        task = ray.remote(num_cpus=1)(_collect_shard)
        shared = ray.put(policy)
        pending = [(count, task.remote(self.env, shared, seed + first, count, self.num_envs, self.epsilon)) for first, count in shards(episodes, workers)]
        parts = []
        for count, ref in pending:
            try:
                parts.append(ray.get(ref))
            except ray.exceptions.RayTaskError as exc:
                cause = getattr(exc, "cause", None)
                if isinstance(cause, PWConvertError):
                    raise cause from exc
                raise ManifestError(f"data.backend: ray: a Ray task failed ({exc}). Check that env '{self.env.id}' can be made on every Ray worker.") from exc
            if progress is not None:
                progress.advance(count)
        return join(parts)
