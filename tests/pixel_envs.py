"""A tiny pixel environment for CnnPolicy tests: 36x36 RGB frames (NatureCNN's smallest input)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

SIZE = 36


class DotsEnv(gym.Env):
    """Move a red dot towards the green centre; discrete (left, stay, right, up, down) or continuous (dx, dy)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, continuous: bool = False, render_mode: str | None = None) -> None:
        self.continuous = continuous
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32) if continuous else gym.spaces.Discrete(5)
        self.position = np.zeros(2)

    def _frame(self) -> np.ndarray:
        frame = np.full((SIZE, SIZE, 3), 30, np.uint8)
        frame[SIZE // 2 - 2 : SIZE // 2 + 2, SIZE // 2 - 2 : SIZE // 2 + 2] = (0, 200, 0)
        y, x = np.clip(self.position.astype(int), 2, SIZE - 3)
        frame[y - 2 : y + 2, x - 2 : x + 2] = (220, 0, 0)
        return frame

    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.position = self.np_random.uniform(3, SIZE - 3, 2)
        return self._frame(), {}

    def step(self, action):
        if self.continuous:
            move = np.clip(np.asarray(action, np.float64), -1, 1) * 3
        else:
            move = np.array([(0, -3), (0, 0), (0, 3), (-3, 0), (3, 0)][int(action)], np.float64)[::-1]
        self.position = np.clip(self.position + move, 2, SIZE - 3)
        distance = float(np.linalg.norm(self.position - SIZE / 2))
        return self._frame(), -distance / SIZE, distance < 2.5, False, {}

    def render(self):
        return np.kron(self._frame(), np.ones((4, 4, 1), np.uint8))


def register() -> None:
    for env_id, continuous in (("PWConvertDots-v0", False), ("PWConvertDotsContinuous-v0", True)):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=DotsEnv, kwargs={"continuous": continuous}, max_episode_steps=25)
