"""Frames of a recorded state and its neighbours, by replaying its seeded episode (for pictures, not training)."""

from __future__ import annotations

import numpy as np

from pwconvert.manifest import EnvSpec
from pwconvert.pipeline.collect import Trajectories
from pwconvert.pipeline.envs import make_env


def replay_frame(spec: EnvSpec, data: Trajectories, row: int) -> np.ndarray | None:
    """The rendered frame of state `row`, by replaying its episode's actions; None if the replay diverges or the
    episode's seed is not known."""
    frames = replay_frames(spec, data, row, (0,))
    return None if frames is None else frames.get(0)


def replay_frames(spec: EnvSpec, data: Trajectories, row: int, offsets: tuple[int, ...]) -> dict[int, np.ndarray] | None:
    """Rendered frames `offset` steps from state `row` (those inside its episode), by one replay of the episode's
    actions; None if the replay diverges from the recorded state or the episode's seed is not known (a negative
    seed: a stored dataset's episode reset without one)."""
    episode, step = int(data.episode[row]), int(data.step[row])
    if data.episode_seeds[episode] < 0:
        return None
    actions = data.taken[data.episode == episode]  # rows are in step order
    wanted = {step + k: k for k in offsets if 0 <= step + k < len(actions)}
    frames: dict[int, np.ndarray] = {}
    if not wanted:
        return frames
    env = make_env(spec, render=True)
    try:
        obs, _ = env.reset(seed=int(data.episode_seeds[episode]))
        end = max(wanted)
        for t in range(end + 1):
            if t == step and not np.allclose(np.asarray(obs, np.float32), data.obs[row], rtol=1e-5, atol=1e-6):
                return None  # the environment is not deterministic under its seed
            frame = env.render() if t in wanted else None
            if frame is not None:
                frames[wanted[t]] = np.asarray(frame, dtype=np.uint8)
            if t < end:
                obs, *_ = env.step(actions[t].item() if actions.ndim == 1 else actions[t])
    finally:
        env.close()
    return frames
