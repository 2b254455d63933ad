"""From a policy's output to what `env.step` takes, shared by the black box and the wrapper.

A continuous black box's head output y becomes an action in three steps: an optional squash (SB3's SAC and
TD3 apply tanh), an affine map from [-1, 1] onto the Box bounds (the same algorithms "unscale"), and a clip to
the bounds. The wrapper learns the black box's action *before* the affine map (its `normalized` action), so
its own activation (tanh, say) plays the squash's part, and the same affine map and clip follow it in the graph.
Discrete actions are argmax + start throughout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pwconvert.spaces import ActionSpace

SQUASHES = ("identity", "tanh")


@dataclass(frozen=True)
class ActionMap:
    space: ActionSpace
    squash: str = "identity"
    """Applied to the black box's head output before the affine map: identity or tanh."""
    rescale: bool = False
    """Map [-1, 1] onto the Box bounds (SB3 SAC/TD3 and squashed policies)."""

    def __post_init__(self) -> None:
        if self.squash not in SQUASHES:
            raise ValueError(f"unknown squash {self.squash!r}")
        if self.rescale and (self.space.discrete or not (np.isfinite(self.space.low).all() and np.isfinite(self.space.high).all())):
            raise ValueError("rescaling needs a Box action space with finite bounds")

    @property
    def offset(self) -> np.ndarray:
        if self.space.discrete or not self.rescale:
            return np.zeros(self.space.size, np.float32)
        return ((self.space.high + self.space.low) / 2).astype(np.float32)

    @property
    def scale(self) -> np.ndarray:
        if self.space.discrete or not self.rescale:
            return np.ones(self.space.size, np.float32)
        return ((self.space.high - self.space.low) / 2).astype(np.float32)

    def black_box_actions(self, outputs: np.ndarray) -> np.ndarray:
        """The black box's head outputs (B, M) -> env actions."""
        if self.space.discrete:
            return self.space.to_env(outputs)
        squashed = np.tanh(outputs) if self.squash == "tanh" else outputs
        return self.space.to_env(self.offset + self.scale * squashed)

    def normalized(self, actions: np.ndarray) -> np.ndarray:
        """Env actions -> what the wrapper learns: action indices (discrete) or actions before the affine map."""
        if self.space.discrete:
            return (actions - self.space.start).astype(np.int64)
        return ((actions - self.offset) / self.scale).astype(np.float32)

    def describe(self) -> dict[str, object]:
        """For bundle.json: how the exported graph turns activations into actions."""
        if self.space.discrete:
            return {"type": "argmax"}
        return {"type": "affine+clip", "squash_of_black_box": self.squash, "offset": self.offset.tolist(), "scale": self.scale.tolist()}
