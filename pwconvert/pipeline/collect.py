"""Run a policy in the manifest's environment: collect the black box's data, or score any policy.

Episode k is always reset with seed `seed + k`, whichever of the parallel environments runs it, so a dataset
is the same whatever `num_envs` is, and any recorded state can be reproduced later by replaying its episode's
recorded actions (that is how prototype frames are rendered without keeping every frame in memory).

Observations are kept in the environment's own dtype (uint8 pixels stay uint8). Large ones (pixels) go to a
memory-mapped file instead of memory, and a scoring run can skip them altogether (`keep_obs=False`), labelling the
states it visits as it goes (`labelled`).

Exploration (`epsilon`, the paper's 0.05): at every step of episode k a generator seeded from (seed + k) draws a
uniform number and a uniform random action, whether or not it is used, and the random action is executed when the
number is below epsilon. The draws depend only on the episode and the step, so they are the same whatever
`num_envs` is and for every policy run on the same seeds (the bundle and the black box explore alike). A continuous
action's random action is uniform over its Box (an unbounded side draws from [-1, 1], as `random_policy`). The
policy's own (greedy) action is what `Trajectories.actions` keeps, the label; what the environment was given is
`Trajectories.executed`.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pwconvert.manifest import EnvSpec
from pwconvert.pipeline.envpool import PIXELS, SlotFailure, env_pool
from pwconvert.pipeline.envs import make_env
from pwconvert.pipeline.leftovers import interrupts_held, remove_leftovers
from pwconvert.progress import Progress
from pwconvert.spaces import ActionSpace

Policy = Callable[[np.ndarray], tuple[np.ndarray, dict[str, np.ndarray]]]
"""obs batch (B, *obs_shape) -> (env actions (B, ...), per-row extras such as latents)."""


ON_DISK_ELEMENTS = PIXELS
"""Observations with at least this many elements (pixels) are stored in a memory-mapped file."""
EXPLORATION_STREAM = 0x65707369
"""Mixed into each episode's seed for its exploration draws, so they are a stream apart from the environment's."""


class Rows:
    """Read-only rows of an (N, ...) array kept on disk, in the order given: `rows[i]`, `rows[index_array]`.

    Indexing reads just the rows asked for into a new array (positional reads, not a memory map, so the process
    holds only what it asked for and its peak memory says so); the file goes when the object does.
    """

    def __init__(self, path: Path, dtype: np.dtype, shape: tuple[int, ...], order: np.ndarray, folder: Path) -> None:
        self._file = open(path, "rb")  # noqa: SIM115 - closed by the finalizer, with the folder
        self._order = order
        self.dtype, self.shape, self.ndim = np.dtype(dtype), (len(order), *shape[1:]), len(shape)
        self._row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * self.dtype.itemsize
        weakref.finalize(self, _close_and_remove, self._file, folder)

    def __len__(self) -> int:
        return len(self._order)

    def __getitem__(self, index):
        rows = self._order[index]
        single = np.ndim(rows) == 0
        rows = np.atleast_1d(rows)
        out = np.empty((len(rows), *self.shape[1:]), self.dtype)
        flat = out.reshape(len(rows), -1).view(np.uint8)
        for i, row in enumerate(rows):
            got = os.preadv(self._file.fileno(), [flat[i]], int(row) * self._row_bytes)
            if got != self._row_bytes:
                raise OSError(f"observation store {self._file.name}: row {int(row)} is short ({got} of {self._row_bytes} bytes)")
        return out[0] if single else out

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        """All rows in memory (np.asarray(rows)): for small data sets and tests, not for a whole pixel dataset."""
        return self[:] if dtype is None else self[:].astype(dtype)


def _close_and_remove(file, folder: Path) -> None:
    """A finalizer runs once: an interrupt inside it would stop the removal for good, so it waits until the end."""
    with interrupts_held():
        file.close()
        shutil.rmtree(folder, True)


STORE_PREFIX = "pwconvert-obs-"
"""Temporary observation stores are named STORE_PREFIX + pid + random, so a killed wrap's store can be found."""


class ObsStore:
    """Collects observation batches in memory, or appends large ones to a file, and returns them sorted."""

    def __init__(self) -> None:
        self.batches: list[np.ndarray] = []
        self.folder: Path | None = None
        self.file = None
        self.count, self.sample = 0, None

    def append(self, batch: np.ndarray) -> None:
        if self.sample is None:
            self.sample = batch[0]
            if batch[0].size >= ON_DISK_ELEMENTS:
                remove_leftovers(Path(tempfile.gettempdir()), STORE_PREFIX)  # stores of killed wraps
                with interrupts_held():  # the folder never exists without the finalizer that removes it
                    self.folder = Path(tempfile.mkdtemp(prefix=f"{STORE_PREFIX}{os.getpid()}."))
                    self.file = open(self.folder / "obs.bin", "wb")
                    self._cleanup = weakref.finalize(self, _close_and_remove, self.file, self.folder)
        if self.file is not None:
            self.file.write(np.ascontiguousarray(batch).tobytes())
        else:
            self.batches.append(batch)
        self.count += len(batch)

    def finish(self, order: np.ndarray) -> np.ndarray | Rows:
        if self.file is None:
            return np.concatenate(self.batches)[order]
        self.file.close()
        with interrupts_held():  # the Rows' own finalizer takes over the folder
            rows = Rows(self.folder / "obs.bin", self.sample.dtype, (self.count, *self.sample.shape), order, self.folder)
            self._cleanup.detach()
        return rows


@dataclass
class Trajectories:
    """Rows are states, ordered by (episode, step); `obs[i]` is the state in which `actions[i]` was taken."""

    obs: np.ndarray | Rows | None  # (N, *obs_shape) in the env's dtype; None when not kept
    actions: np.ndarray  # (N,) int64 or (N, M) float32
    episode: np.ndarray  # (N,) int32, index into the per-episode arrays
    step: np.ndarray  # (N,) int32
    extras: dict[str, np.ndarray]  # (N, ...) each, from the policy
    episode_seeds: np.ndarray  # (E,)
    episode_returns: np.ndarray  # (E,) float64
    episode_lengths: np.ndarray  # (E,)
    episode_complete: np.ndarray  # (E,) bool: ended by the env, not cut by a step budget
    executed: np.ndarray | None = None  # (N, ...) the actions env.step was given, when exploration replaced some
    explored: np.ndarray | None = None  # (N,) bool: the step executed a random action (epsilon > 0 only)
    epsilon: float = 0.0
    rewards: np.ndarray | None = None  # (N,) float64: the reward of each step (for writing the data as a dataset)
    final_obs: np.ndarray | None = None  # (E, *obs_shape): the observation after each episode's last step
    episode_terminated: np.ndarray | None = None  # (E,) bool: ended by termination (not truncation or the budget)

    @property
    def taken(self) -> np.ndarray:
        """The actions the environment executed (the labels `actions` unless exploring)."""
        return self.actions if self.executed is None else self.executed

    def distinct_episodes(self) -> int:
        """Episodes that differ in what was executed or what they returned (a deterministic env repeats itself)."""
        taken = self.taken
        signatures = set()
        for e in range(len(self.episode_seeds)):
            rows = self.episode == e
            signatures.add((int(self.episode_lengths[e]), float(self.episode_returns[e]), np.ascontiguousarray(taken[rows]).tobytes()))
        return len(signatures)

    def __len__(self) -> int:
        return len(self.actions)

    def return_stats(self) -> dict[str, float] | None:
        """Mean, standard error and standard deviation of the return over the complete episodes, and how many there
        were (None if none completed): the standard error for comparisons, the deviation for RL Zoo's results.json."""
        returns = self.episode_returns[self.episode_complete]
        if len(returns) == 0:
            return None
        mean, se, std = mean_se_std(returns)
        return {"mean": mean, "se": se, "std": std, "episodes": int(len(returns))}

    def return_difference(self, other: Trajectories) -> dict[str, float] | None:
        """Mean and standard error of this return minus `other`'s, paired by seed over the episodes both completed
        (None if none did). Two policies run on the same seeds start from the same states, so the pairs' spread
        leaves out how much the start alone moves a return: where returns spread widely from start to start, this
        standard error can tell two close policies apart when the two means' own cannot."""
        mine = {int(s): r for s, r, done in zip(self.episode_seeds, self.episode_returns, self.episode_complete) if done}
        pairs = [mine[int(s)] - r for s, r, done in zip(other.episode_seeds, other.episode_returns, other.episode_complete) if done and int(s) in mine]
        if not pairs:
            return None
        mean, se, _ = mean_se_std(pairs)
        return {"mean": mean, "se": se, "episodes": len(pairs)}


def mean_se_std(values: Any) -> tuple[float, float, float]:
    """Mean, standard error and sample standard deviation of independent values (both 0 for a single value)."""
    array = np.asarray(values, dtype=np.float64)
    std = float(array.std(ddof=1)) if len(array) > 1 else 0.0
    return float(array.mean()), std / float(np.sqrt(len(array))), std


def labelled(policy: Policy, black_box: object, actions: object) -> Policy:
    """`policy`, with the black box's own action (and output) on every state it meets kept as extras['reference']
    (and extras['reference_outputs'])."""

    def act(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        chosen, extras = policy(obs)
        reference, theirs = black_box.act(obs, actions)
        return chosen, {**extras, "reference": reference, "reference_outputs": theirs["outputs"]}

    return act


@dataclass
class _Slot:
    index: int  # the environment's place in the pool
    obs: np.ndarray | None = None  # as the env returned it
    episode: int = -1
    step: int = 0
    total: float = 0.0
    rng: np.random.Generator | None = None  # the episode's exploration draws


def explorer(space: Any) -> Callable[[np.random.Generator], Any]:
    """A uniform random action of a gymnasium Discrete or Box space, drawn from the given generator."""
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return lambda rng: int(space.start) + int(rng.integers(int(space.n)))
    low = np.where(np.isfinite(space.low), space.low, -1.0)
    high = np.where(np.isfinite(space.high), space.high, 1.0)
    return lambda rng: rng.uniform(low, high).astype(space.dtype)


def run_episodes(
    spec: EnvSpec,
    policy: Policy,
    seed: int,
    episodes: int | None = None,
    steps: int | None = None,
    num_envs: int = 8,
    progress: Progress | None = None,
    keep_obs: bool = True,
    epsilon: float = 0.0,
    processes: int | None = 1,
) -> Trajectories:
    """Run whole episodes (or until `steps` states), stepping up to `num_envs` environments per policy call; with
    `epsilon`, each step executes a seeded random action with that probability (the module's docstring).

    `processes` steps the environments in that many worker processes (None: every core for pixel observations,
    pipeline.envpool); the data is the same whatever it is."""
    if (episodes is None) == (steps is None):
        raise ValueError("give exactly one of episodes and steps")
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
    width = min(num_envs, episodes) if episodes is not None else num_envs
    pool = env_pool(spec, width, processes)
    try:
        return _run(spec, pool, policy, seed, episodes, steps, width, progress, keep_obs, epsilon)
    finally:
        pool.close()


def _run(spec, pool, policy, seed, episodes, steps, width, progress, keep_obs, epsilon) -> Trajectories:
    """run_episodes' loop on the pool's environments."""
    slots = [_Slot(i) for i in range(width)]
    explore = explorer(pool.action_space) if epsilon > 0 else None
    rows: dict[str, list[np.ndarray]] = {"actions": [], "episode": [], "step": [], "executed": [], "explored": [], "rewards": []}
    store = ObsStore() if keep_obs else None
    extras: dict[str, list[np.ndarray]] = {}
    seeds: list[int] = []
    returns: list[float] = []
    lengths: list[int] = []
    complete: list[bool] = []
    terminated_at, final = [], []  # per episode: ended by termination; the observation after its last step
    collected = 0

    def start(slot: _Slot) -> bool:
        if episodes is not None and len(seeds) >= episodes:
            return False
        if steps is not None and collected >= steps:
            return False
        slot.episode, slot.step, slot.total = len(seeds), 0, 0.0
        seeds.append(seed + slot.episode)
        if explore is not None:
            slot.rng = np.random.default_rng([EXPLORATION_STREAM, seeds[-1]])
        returns.append(0.0)
        lengths.append(0)
        complete.append(False)
        terminated_at.append(False)
        final.append(None)
        try:
            slot.obs = pool.reset(slot.index, seeds[-1])
        except SlotFailure as failure:
            raise failure.error(spec, "reset", slot.episode, slot.step) from failure.__cause__
        return True

    def _finish(slot: _Slot) -> None:
        returns[slot.episode], lengths[slot.episode] = float(slot.total), slot.step
        if keep_obs:
            final[slot.episode] = np.asarray(slot.obs)

    active = [s for s in slots if start(s)]
    while active:
        raw = np.stack([s.obs for s in active])  # the env's dtype: each policy casts to what its model takes
        actions, info = policy(raw)
        if store is not None:
            store.append(raw)
        rows["actions"].append(actions)
        rows["episode"].append(np.array([s.episode for s in active], np.int32))
        rows["step"].append(np.array([s.step for s in active], np.int32))
        for key, value in info.items():
            extras.setdefault(key, []).append(value)
        collected += len(active)
        executed = actions
        if explore is not None:  # every step draws both, used or not, so the streams stay aligned across policies
            draws = [(slot.rng.random(), explore(slot.rng)) for slot in active]
            chosen = np.array([u < epsilon for u, _ in draws])
            executed = actions.copy()
            for i in np.flatnonzero(chosen):
                executed[i] = draws[i][1]
            rows["executed"].append(executed)
            rows["explored"].append(chosen)
        still, step_rewards = [], []
        # Python ints for Discrete (what gymnasium expects), rows of the array for Box
        moves = [(slot.index, action) for slot, action in zip(active, executed.tolist() if executed.ndim == 1 else executed)]
        try:
            outcomes = pool.step(moves)
        except SlotFailure as failure:
            raise failure.error(spec, "step", slots[failure.index].episode, slots[failure.index].step) from failure.__cause__
        for slot, (slot.obs, reward, terminated, truncated) in zip(active, outcomes):
            slot.step += 1
            slot.total += reward
            step_rewards.append(float(reward))
            if terminated or truncated:
                complete[slot.episode], terminated_at[slot.episode] = True, bool(terminated)
                _finish(slot)
                if progress is not None and episodes is not None:
                    progress.advance(1)
                if start(slot):
                    still.append(slot)
            elif steps is None or collected < steps:
                still.append(slot)
            else:
                _finish(slot)  # cut by the step budget
        rows["rewards"].append(np.array(step_rewards, np.float64))
        if progress is not None and steps is not None:
            progress.advance(len(active))
        active = still
    episode = np.concatenate(rows["episode"])
    step = np.concatenate(rows["step"])
    order = np.lexsort((step, episode))
    return Trajectories(
        obs=store.finish(order) if store is not None else None,
        actions=np.concatenate(rows["actions"])[order],
        episode=episode[order],
        step=step[order],
        extras={k: np.concatenate(v)[order] for k, v in extras.items()},
        episode_seeds=np.array(seeds, np.int64),
        episode_returns=np.array(returns, np.float64),
        episode_lengths=np.array(lengths, np.int64),
        episode_complete=np.array(complete, bool),
        executed=np.concatenate(rows["executed"])[order] if explore is not None else None,
        explored=np.concatenate(rows["explored"])[order] if explore is not None else None,
        epsilon=float(epsilon),
        rewards=np.concatenate(rows["rewards"])[order],
        final_obs=np.stack(final) if keep_obs else None,
        episode_terminated=np.array(terminated_at, bool),
    )


def continue_episode(spec: EnvSpec, policy: Policy, seed: int, prefix: np.ndarray, epsilon: float = 0.0) -> tuple[float, np.ndarray]:
    """One episode reset with `seed` whose first len(prefix) steps execute `prefix`, after which `policy` acts, with
    the exploration draws run_episodes makes for that seed (drawn on the prefix steps too, so the streams stay
    aligned). Returns (the episode's return, the prefix steps' rewards): the rewards let the caller check that the
    replay repeated a recorded episode. One environment, one state per policy call."""
    from gymnasium import spaces as gym_spaces

    env = make_env(spec)
    try:
        explore = explorer(env.action_space) if epsilon > 0 else None
        discrete = isinstance(env.action_space, gym_spaces.Discrete)
        rng = np.random.default_rng([EXPLORATION_STREAM, seed]) if explore is not None else None
        obs, _ = env.reset(seed=int(seed))
        total, rewards, t, done = 0.0, [], 0, False
        while not done:
            draw = (rng.random(), explore(rng)) if rng is not None else None
            if t < len(prefix):
                action = prefix[t]
            else:
                action = policy(np.asarray(obs)[None])[0][0]
                if draw is not None and draw[0] < epsilon:
                    action = draw[1]
            obs, reward, terminated, truncated, _ = env.step(int(action) if discrete else np.asarray(action))
            if t < len(prefix):
                rewards.append(float(reward))
            total, t, done = total + float(reward), t + 1, terminated or truncated
        return total, np.array(rewards, np.float64)
    finally:
        env.close()


def random_policy(action_space: ActionSpace, seed: int) -> Policy:
    """Uniformly random actions, seeded; an unbounded side of a Box draws from [-1, 1] instead."""
    rng = np.random.default_rng(seed)

    def act(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        if action_space.discrete:
            return rng.integers(action_space.start, action_space.start + action_space.size, len(obs)), {}
        low, high = action_space.low, action_space.high
        draw = rng.uniform(np.where(np.isfinite(low), low, -1), np.where(np.isfinite(high), high, 1), (len(obs), action_space.size))
        return draw.astype(np.float32), {}

    return act
