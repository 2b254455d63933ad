"""Observation and action spaces as plain data, shared by the converter, the bundle and the runtime.

Imports numpy only: the runtime reads these from `bundle.json` without gymnasium or torch.
JSON has no infinity, so an unbounded side of a Box is written as null. Observation bounds that are all equal
(pixels: 0 and 255) are written as one value instead of one per element; readers take either form.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


def _bounds_to_json(values: np.ndarray) -> list[Any]:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(values, dtype=np.float64).ravel()]


def _compact_bounds_to_json(values: np.ndarray) -> Any:
    """One value when every element is the same (null when all are unbounded), else the list."""
    flat = np.asarray(values, dtype=np.float64).ravel()
    if flat.size and np.all(flat == flat[0]):
        return None if not np.isfinite(flat[0]) else float(flat[0])
    return _bounds_to_json(flat)


def _bounds_from_json(values: list[Any] | float | None, fill: float, shape: tuple[int, ...]) -> np.ndarray:
    """A list of per-element bounds (older bundles write every one), or one value for them all; null: unbounded."""
    if values is None or isinstance(values, int | float):
        return np.full(shape, fill if values is None else values, dtype=np.float32)
    return np.array([fill if v is None else v for v in values], dtype=np.float32).reshape(shape)


@dataclass(frozen=True)
class ObservationSpace:
    shape: tuple[int, ...]
    low: np.ndarray
    high: np.ndarray
    dtype: str = "float32"
    """The environment's dtype: uint8 for pixels, which the bundle's graph then takes as they come (and casts inside)."""

    @property
    def is_image(self) -> bool:
        """Pixels as stable-baselines3 sees them: uint8, three dimensions, bounds 0 and 255."""
        return self.dtype == "uint8" and len(self.shape) == 3 and bool(np.all(self.low == 0) and np.all(self.high == 255))

    def channels_last_of_me(self, shape: tuple[int, ...]) -> bool:
        """Whether `shape` is this (C, H, W) space as (H, W, C): what SB3's VecTransposeImage undoes."""
        return len(self.shape) == 3 and tuple(shape) == (self.shape[1], self.shape[2], self.shape[0]) and tuple(shape) != self.shape

    def to_json(self) -> dict[str, Any]:
        return {"type": "box", "shape": list(self.shape), "dtype": self.dtype, "low": _compact_bounds_to_json(self.low), "high": _compact_bounds_to_json(self.high)}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ObservationSpace:
        shape = tuple(data["shape"])
        low, high = _bounds_from_json(data["low"], -np.inf, shape), _bounds_from_json(data["high"], np.inf, shape)
        return cls(shape, low, high, data.get("dtype", "float32"))


@dataclass(frozen=True)
class ActionSpace:
    """Discrete(n, start) or a 1-D Box(low, high); `size` is M, the number of PW-Net actions."""

    kind: str  # "discrete" | "box"
    size: int
    start: int = 0
    low: np.ndarray | None = None
    high: np.ndarray | None = None

    @property
    def discrete(self) -> bool:
        return self.kind == "discrete"

    def to_json(self) -> dict[str, Any]:
        if self.discrete:
            return {"type": "discrete", "n": self.size, "start": self.start}
        return {"type": "box", "shape": [self.size], "low": _bounds_to_json(self.low), "high": _bounds_to_json(self.high)}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ActionSpace:
        if data["type"] == "discrete":
            return cls("discrete", int(data["n"]), start=int(data.get("start", 0)))
        size = int(data["shape"][0])
        return cls("box", size, low=_bounds_from_json(data["low"], -np.inf, (size,)), high=_bounds_from_json(data["high"], np.inf, (size,)))

    def to_env(self, values: np.ndarray) -> np.ndarray:
        """Action values (B, M) -> what `env.step` takes: argmax (+ start) for discrete, clipped to the Box."""
        if self.discrete:
            return np.argmax(values, axis=-1).astype(np.int64) + self.start
        return np.clip(values, self.low, self.high).astype(np.float32)

    def fidelity(self, actions: np.ndarray, reference: np.ndarray) -> float:
        """How closely `actions` follow `reference` (the black box's): accuracy if discrete, else MSE."""
        return float(np.mean(self.fidelity_terms(actions, reference)))

    def fidelity_terms(self, actions: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """Each state's term of `fidelity` (N,): 1.0 where the actions agree (discrete), else the squared error."""
        if self.discrete:
            return (actions == reference).astype(np.float64)
        return np.mean((actions - reference) ** 2, axis=-1)

    def contains(self, actions: np.ndarray) -> np.ndarray:
        """Per-row: is this action one that `env.step` accepts?"""
        if self.discrete:
            return (actions >= self.start) & (actions < self.start + self.size)
        return np.all((actions >= self.low) & (actions <= self.high), axis=-1)
