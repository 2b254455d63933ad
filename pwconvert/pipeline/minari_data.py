"""Minari datasets in and out: an offline dataset as a wrap's data source, and a wrap's data written as one.

In: the dataset's observations are what the wrapper learns from, but its actions may come from any policy (a
replay buffer, a human, an older agent), so the black box relabels every state and its action is the label;
the dataset's own actions are kept as what was executed (`Trajectories.executed`), which is what replaying an
episode needs. An episode whose reset seed the dataset recorded can be replayed for its rendered frames; one
without gets a negative seed, and its prototype pictures are the agent's observation view alone.

Out: the collected episodes with the actions executed, the rewards and the endings, and the black box's latents and
outputs (and its greedy action, where exploration executed another) as per-step `infos` (Minari keeps one info per
observation, so the final observation repeats the last step's), stored without JPEG compression so that the
observations come back exactly.
"""

from __future__ import annotations

import sys
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from pwconvert.errors import EnvironmentSpecError, ManifestError
from pwconvert.manifest import EnvSpec, Manifest
from pwconvert.pipeline.collect import ObsStore, Policy, Trajectories
from pwconvert.progress import Progress
from pwconvert.spaces import ActionSpace, ObservationSpace

BATCH = 1024
"""States per black-box call when relabelling a stored episode."""
INSTALL = "pip install 'pwconvert[minari]' (or pip install 'minari[hdf5]')"


def import_minari(field: str) -> Any:
    """The minari package, or an error naming the field that needs it and the install line."""
    try:
        import minari
    except ImportError as exc:
        raise ManifestError(f"{field} needs the minari package, which is not installed: {INSTALL}.") from exc
    return minari


def open_dataset(name: str, base: Path, manifest: Path) -> Any:
    """`name` as a directory (relative to the manifest's), else as a dataset id in the local Minari root."""
    minari = import_minari(f"{manifest}: data.minari")
    from minari.storage.datasets_root_dir import get_dataset_path

    candidate = base / name
    for folder in (candidate / "data", candidate):
        if (folder / "metadata.json").is_file():
            return _read(minari, folder, name, manifest)
    root = get_dataset_path()
    if (root / name / "data" / "metadata.json").is_file():
        return _read(minari, root / name / "data", name, manifest)
    raise ManifestError(
        f"{manifest}: data.minari '{name}' is neither a dataset directory ({candidate} has no data/metadata.json) nor a "
        f"dataset in the local Minari root ({root}; set MINARI_DATASETS_PATH to use another). List the local ones with "
        f"`minari list local`, download one with `minari download {name}`, or give the dataset's directory."
    )


def _read(minari: Any, folder: Path, name: str, manifest: Path) -> Any:
    try:
        return minari.MinariDataset(folder)
    except Exception as exc:  # noqa: BLE001 - whatever minari or its storage library says about a bad dataset
        raise ManifestError(
            f"{manifest}: data.minari '{name}': minari cannot read {folder} ({type(exc).__name__}: {exc}). Check that it is "
            f"a complete Minari dataset written by a minari version this one reads, and that its storage extra is installed ({INSTALL})."
        ) from exc


def check_spaces(dataset: Any, name: str, manifest: Path, env: EnvSpec, observation: ObservationSpace, action_space: ActionSpace) -> None:
    """The dataset's observation and action spaces are the environment's (the ones the agent was checked against)."""
    from gymnasium import spaces

    obs, act = dataset.observation_space, dataset.action_space
    problems = []
    if not isinstance(obs, spaces.Box) or tuple(obs.shape) != tuple(observation.shape) or obs.dtype.name != observation.dtype:
        problems.append(f"its observations are {obs} but env '{env.id}' (as the manifest wraps it) and the agent take {observation.dtype} {observation.shape}")
    if action_space.discrete:
        if not isinstance(act, spaces.Discrete) or int(act.n) != action_space.size:
            problems.append(f"its actions are {act} but the environment's are Discrete({action_space.size})")
    elif not isinstance(act, spaces.Box) or tuple(act.shape) != (action_space.size,):
        problems.append(f"its actions are {act} but the environment's are a Box of {action_space.size}")
    if problems:
        raise ManifestError(
            f"{manifest}: data.minari '{name}' does not fit the agent: " + "; ".join(problems) + ". Point data.minari at a "
            "dataset recorded in this environment with the same env.wrappers, or change env to the one the dataset was recorded in."
        )


def env_or_dataset(manifest: Manifest) -> tuple[Manifest, Any, list[str]]:
    """The manifest's environment, made; or, where it cannot be made here and data.minari is given, the dataset in
    its place (its spaces), with the DAgger rounds and the evaluation off, and the warning that says so."""
    from pwconvert.pipeline.envs import make_env

    try:
        return manifest, make_env(manifest.env), []
    except EnvironmentSpecError as exc:
        if not manifest.data.minari:
            raise
        dataset = open_dataset(manifest.data.minari, manifest.path.parent, manifest)
        warning = (
            f"env '{manifest.env.id}' cannot be made here ({exc}), so this wrap learns from data.minari alone: no DAgger rounds, "
            "no evaluation episodes, and prototype pictures from the observation view; install the environment to have them"
        )
        sys.stderr.write(f"pwconvert: warning: {warning}\n")
        offline = replace(manifest, training=replace(manifest.training, dagger=0), evaluation=replace(manifest.evaluation, episodes=0))
        return offline, dataset, [warning]


def first_states(manifest: Manifest, count: int) -> np.ndarray:
    """Up to `count` observations from the start of the manifest's dataset (the split check's states when offline)."""
    dataset = open_dataset(manifest.data.minari, manifest.path.parent, manifest)
    found, total = [], 0
    for episode in dataset.iterate_episodes():
        found.append(np.asarray(episode.observations[:-1])[: count - total])
        total += len(found[-1])
        if total >= count:
            break
    return np.concatenate(found)


@dataclass(frozen=True)
class MinariSource:
    """A stored Minari dataset, relabelled by the policy; `episodes` or `steps` take the first ones (None: all).

    The dataset's episode order is the data's, so the `seed` of `collect` does not apply (data.seed still seeds the
    split and training)."""

    name: str
    manifest: Path
    env: EnvSpec

    def collect(self, policy: Policy, seed: int, episodes: int | None = None, steps: int | None = None, progress: Progress | None = None) -> Trajectories:
        from pwconvert.pipeline.envs import make_env, spaces_of

        dataset = open_dataset(self.name, self.manifest.parent, self.manifest)
        try:
            built = make_env(self.env)
        except EnvironmentSpecError:  # offline (env_or_dataset): the agent was checked against the dataset's spaces
            built = dataset
        observation, action_space = spaces_of(built, self.env)
        if built is not dataset:
            built.close()
            check_spaces(dataset, self.name, self.manifest, self.env, observation, action_space)
        metadata = list(dataset.storage.get_episode_metadata(dataset.episode_indices))
        store, parts, per_episode = ObsStore(), [], []
        collected = 0
        for number, episode in enumerate(dataset.iterate_episodes()):
            if (episodes is not None and number >= episodes) or (steps is not None and collected >= steps):
                break
            length = len(episode) if steps is None else min(len(episode), steps - collected)
            observations = np.asarray(episode.observations, dtype=observation.dtype)  # (T + 1, *obs_shape)
            labels, extras = _relabel(policy, observations[:length])
            store.append(observations[:length])
            parts.append((labels, extras, np.asarray(episode.actions)[:length], np.asarray(episode.rewards, np.float64)[:length], number))
            ended = length == len(episode)
            seed_of = metadata[number].get("seed")
            per_episode.append((
                -1 if seed_of is None else int(seed_of), float(np.sum(episode.rewards[:length])), length,
                ended and bool(episode.terminations[-1] or episode.truncations[-1]), ended and bool(episode.terminations[-1]),
                observations[length],
            ))
            collected += length
            if progress is not None:
                progress.advance(1 if steps is None else length)
        if not parts:
            raise ManifestError(f"{self.manifest}: data.minari '{self.name}' holds no episodes. Record some, or point data.minari at another dataset.")
        return _trajectories(store, parts, per_episode, action_space)


def _relabel(policy: Policy, obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The policy's actions and extras on `obs`, BATCH states per call."""
    chunks = [policy(obs[i : i + BATCH]) for i in range(0, len(obs), BATCH)]
    return np.concatenate([a for a, _ in chunks]), {k: np.concatenate([e[k] for _, e in chunks]) for k in chunks[0][1]}


def _trajectories(store: ObsStore, parts: list, per_episode: list, action_space: ActionSpace) -> Trajectories:
    seeds, returns, lengths, complete, terminated, final = zip(*per_episode)
    executed = np.concatenate([taken for _, _, taken, _, _ in parts])
    executed = executed.astype(np.int64).reshape(-1) if action_space.discrete else executed.astype(np.float32).reshape(len(executed), -1)
    obs = store.finish(np.arange(sum(len(p[0]) for p in parts)))
    return Trajectories(
        obs=obs,
        actions=np.concatenate([labels for labels, _, _, _, _ in parts]),
        episode=np.concatenate([np.full(len(p[0]), p[4], np.int32) for p in parts]),
        step=np.concatenate([np.arange(len(p[0]), dtype=np.int32) for p in parts]),
        extras={k: np.concatenate([p[1][k] for p in parts]) for k in parts[0][1]},
        episode_seeds=np.array(seeds, np.int64),
        episode_returns=np.array(returns, np.float64),
        episode_lengths=np.array(lengths, np.int64),
        episode_complete=np.array(complete, bool),
        executed=executed,
        rewards=np.concatenate([r for _, _, _, r, _ in parts]),
        final_obs=np.stack(final),
        episode_terminated=np.array(terminated, bool),
    )


def check_new_dataset(dataset_id: str) -> Path:
    """Where `write_dataset` will put `dataset_id`: refused (before any work) when it exists or is not an id."""
    import_minari("--minari-out")
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.storage.datasets_root_dir import get_dataset_path

    try:
        parse_dataset_id(dataset_id)
    except ValueError as exc:
        raise ManifestError(f"--minari-out '{dataset_id}' is not a Minari dataset id: give one like 'cartpole/pwconvert-v0' (NAME-vN, optionally under a namespace).") from exc
    path = get_dataset_path(dataset_id)
    if path.exists():
        raise ManifestError(f"--minari-out '{dataset_id}': {path} already exists. Give a new id (raise its -vN), or remove it with `minari delete {dataset_id}`.")
    return path


def write_dataset(dataset_id: str, data: Trajectories, env: EnvSpec, description: str) -> Path:
    """`data` as the Minari dataset `dataset_id` in the local root: the policy's actions, the black box's extras in infos."""
    import_minari("--minari-out")
    from minari import create_dataset_from_buffers
    from minari.data_collector import EpisodeBuffer

    from pwconvert.pipeline.envs import make_env

    if data.obs is None or data.final_obs is None or data.rewards is None:
        raise ValueError("write_dataset needs trajectories collected with their observations and rewards")
    built = make_env(env)
    buffers = []
    for e in range(len(data.episode_seeds)):
        rows = np.flatnonzero(data.episode == e)
        observations = np.concatenate([np.asarray(data.obs[rows]), data.final_obs[e][None]])  # (T + 1, *obs_shape)
        end = np.zeros(len(rows), bool)
        terminations, truncations = end.copy(), end.copy()
        terminations[-1] = bool(data.episode_terminated[e])
        truncations[-1] = not terminations[-1]  # truncated by the env, or cut by the step budget
        labels = {**data.extras, "black_box_action": data.actions} if data.executed is not None else data.extras
        infos = {key: np.concatenate([value[rows], value[rows[-1:]]]) for key, value in labels.items()}
        seed = int(data.episode_seeds[e])
        buffers.append(EpisodeBuffer(
            id=e, seed=seed if seed >= 0 else None, observations=observations, actions=data.taken[rows], rewards=list(data.rewards[rows]),
            terminations=list(terminations), truncations=list(truncations), infos=infos,
        ))
    try:
        with warnings.catch_warnings():  # minari asks for an author, a code link and an eval env: the user's to add
            warnings.simplefilter("ignore", UserWarning)
            create_dataset_from_buffers(
                dataset_id, buffers, env=built, algorithm_name="pwconvert black box", description=description, jpeg_encoding=False,
            )
    finally:
        built.close()
    from minari.storage.datasets_root_dir import get_dataset_path

    return get_dataset_path(dataset_id)
