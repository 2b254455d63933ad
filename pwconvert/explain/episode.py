"""One episode driven by a bundle, step by step: the scene, the explanation, the reward.

Shared by `pwconvert explain --episode` (GIF or MP4), the replay `wrap` records for `viewer.html` and `replay.mp4`.
The scene is the environment's rendered frame, or, for an environment that cannot render, the agent's own view of
the observation (a chart of a state vector), so that every bundle has an episode to show.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from pwconvert.explain.views import agent_input, observation_view
from pwconvert.manifest import EnvSpec
from pwconvert.runtime import Bundle, Explanation


@dataclass(frozen=True)
class Step:
    index: int
    obs: np.ndarray
    """The observation the bundle acted on."""
    scene: np.ndarray  # (H, W, 3) uint8
    why: Explanation
    reward: float
    last: bool
    """The episode ended here (terminated or truncated by the environment)."""


class Episode:
    """Iterate for the steps: reset with `seed`, then act with the bundle until the episode ends or `max_steps` steps."""

    def __init__(self, bundle: Bundle, spec: EnvSpec, seed: int, max_steps: int | None = None):
        from pwconvert.pipeline.envs import can_render, make_env

        self.bundle, self.spec, self.seed, self.max_steps = bundle, spec, seed, max_steps
        self.env = make_env(spec, render=True)
        self.rendered = can_render(self.env)
        """Scenes are the environment's frames (else the agent's view of the observation)."""
        self.fps = int(self.env.metadata.get("render_fps") or 30)
        limits = [n for n in (max_steps, getattr(self.env.spec, "max_episode_steps", None)) if n is not None]
        self.limit = min(limits) if limits else None
        """The most steps the episode can take, for a progress bar."""

    def __iter__(self) -> Iterator[Step]:
        env, labels = self.env, list(self.spec.observation_labels) or None
        try:
            obs, _ = env.reset(seed=self.seed)
            index = 0
            while self.max_steps is None or index < self.max_steps:
                why = self.bundle.explain(obs)
                if self.rendered:
                    scene = env.render()
                else:
                    scene = observation_view(agent_input(self.spec, obs), f"step {index}", labels).convert("RGB")
                seen = np.asarray(obs)
                obs, reward, terminated, truncated, _ = env.step(why.action)
                last = bool(terminated or truncated)
                yield Step(index, seen, np.asarray(scene, dtype=np.uint8), why, float(reward), last)
                if last:
                    return
                index += 1
        finally:
            env.close()
