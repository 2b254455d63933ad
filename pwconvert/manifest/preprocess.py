"""Declared preprocessing (`env.preprocess`, `env.stack`): what an agent's own code did to each frame, as data.

Many published agents preprocess their frames in their own Python (cv2 greyscale, crops, resizes, scaling, a deque
of frames) rather than with gymnasium's wrappers. A manifest declares those steps; pwconvert puts them inside the
bundle's ONNX graph, so the bundle still takes what `env.step` returns.

Order of application (the rule the bundle's input contract follows):

1. `gymnasium.make(env.id, **env.kwargs)`, then `env.wrappers` in the order given.
2. `env.stack` (frame stacking is stateful, so it stays in the environment): gymnasium's FrameStackObservation with
   `stack_size: frames` (padding `reset` repeats the first frame, `zero` pads with zeros). The observation is then
   `(frames, *frame)`, oldest frame first: this is what `env.step` returns and what the bundle's `obs` takes.
3. Inside the graph, each frame (each entry of the stack axis; without `env.stack`, the whole observation is one
   frame) goes through the `env.preprocess` steps in the order listed.
4. With `order: newest_first` the stack axis is reversed last (the newest frame becomes index 0).

The agent sees `(frames, *preprocessed frame)` (without `env.stack`: the preprocessed frame).

Frames are laid out as numpy/cv2 images: `(height, width)` or `(height, width, channels)`. `grayscale` takes the
last axis (3 channels, weights in R, G, B order: cv2's BGR2GRAY applied to RGB frames is `[0.114, 0.587, 0.299]`)
and removes it; `crop` and `resize` act on the first two axes; `reshape` (numpy's C order) and `transpose` act on the
whole frame; `scale` multiplies. While a uint8 environment's frame has not yet been scaled, `grayscale` and
`resize` round to the nearest integer in [0, 255], as cv2 does on uint8 frames (`scale: 1` first computes in float
throughout). `resize` matches cv2.resize: `bilinear` INTER_LINEAR (half-pixel centres, no antialiasing), `area`
INTER_AREA (shrinking only), `nearest` INTER_NEAREST.

This module is plain Python and numpy; the graph is built by `pwconvert.agents.preprocess`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pwconvert.errors import ManifestError
from pwconvert.spaces import ObservationSpace

STEPS = ("grayscale", "crop", "resize", "reshape", "scale", "transpose")
RESIZE_METHODS = ("bilinear", "area", "nearest")
ORDERS = ("newest_first", "oldest_first")
PADDINGS = ("reset", "zero")
MAX_SIZE = 4096
"""The largest resize height or width (the resampling matrices are dense)."""


@dataclass(frozen=True)
class StackSpec:
    frames: int
    """How many frames FrameStackObservation keeps (the bundle's observation is (frames, *frame))."""
    order: str
    """newest_first | oldest_first: the order of the stack axis the agent sees (gymnasium's is oldest first)."""
    padding: str = "reset"
    """reset: the first frame fills the stack at reset; zero: zeros do."""

    def to_json(self) -> dict[str, Any]:
        return {"frames": self.frames, "order": self.order, "padding": self.padding}

    @classmethod
    def from_json(cls, data: dict[str, Any] | None) -> StackSpec | None:
        if not data:
            return None
        return cls(int(data["frames"]), str(data["order"]), str(data.get("padding", "reset")))


def parse_steps(raw: list[dict[str, Any]] | None) -> tuple[tuple[str, Any], ...]:
    """`[{grayscale: {...}}, {scale: 0.5}]` (already schema-checked) -> `(("grayscale", {...}), ("scale", 0.5))`."""
    return tuple(next(iter(item.items())) for item in raw or ())


def steps_to_json(steps: tuple[tuple[str, Any], ...]) -> list[dict[str, Any]]:
    return [{kind: value} for kind, value in steps]


@dataclass(frozen=True)
class PlannedStep:
    index: int
    kind: str
    value: Any
    before: tuple[int, ...]
    """The frame's shape before the step."""
    after: tuple[int, ...]
    rounds: bool
    """Whether the step's result is rounded to integers in [0, 255] (a uint8 frame not yet scaled)."""

    @property
    def field(self) -> str:
        return f"env.preprocess[{self.index}] ({self.kind})"


@dataclass(frozen=True)
class Plan:
    """The declared preprocessing checked against the environment's observations: shapes step by step."""

    raw: ObservationSpace
    """What env.step returns (after env.wrappers and env.stack): the bundle's input."""
    stack: StackSpec | None
    steps: tuple[PlannedStep, ...]
    view: ObservationSpace
    """What the agent sees: dtype uint8 while the frames are still integers in [0, 255] (so an SB3 agent scales them
    as it would the environment's pixels), float32 after a scale."""

    @property
    def frame(self) -> tuple[int, ...]:
        return self.raw.shape[1:] if self.stack is not None else self.raw.shape

    def describe(self) -> str:
        """`stack of 4 (newest first); grayscale -> (210, 160); crop -> (190, 160); ...`, for inspect and bundle.json."""
        parts = [f"stack of {self.stack.frames} ({self.stack.order.replace('_', ' ')})"] if self.stack else []
        parts += [f"{s.kind} -> {s.after}" for s in self.steps]
        return "; ".join(parts) + f": the agent sees {self.view.shape} {self.view.dtype}"


def plan(steps: tuple[tuple[str, Any], ...], stack: StackSpec | None, raw: ObservationSpace) -> Plan | None:
    """The plan for these steps on `raw` observations, or None when nothing is declared; ManifestError naming the
    field when a step does not fit the frame it gets."""
    if not steps and stack is None:
        return None
    if stack is not None and (not raw.shape or raw.shape[0] != stack.frames):
        raise ManifestError(
            f"env.stack: {stack.frames} frames are declared, but the environment's observations have shape {raw.shape} "
            "(the stack should be their first axis). Remove a FrameStackObservation from env.wrappers when env.stack stacks."
        )
    shape = raw.shape[1:] if stack is not None else raw.shape
    integer = raw.dtype == "uint8"
    low, high = _interval(raw)
    planned = []
    for index, (kind, value) in enumerate(steps):
        field = f"env.preprocess[{index}] ({kind})"
        after, low, high = _apply_shape(kind, value, shape, field, low, high)
        rounds = integer and kind in ("grayscale", "resize")
        if rounds:
            low, high = max(0.0, min(255.0, low)), max(0.0, min(255.0, high))
        if kind == "scale":
            integer = False
        planned.append(PlannedStep(index, kind, value, shape, after, rounds))
        shape = after
    view_shape = ((stack.frames,) if stack is not None else ()) + shape
    dtype = "uint8" if integer and raw.dtype == "uint8" else "float32"
    view = ObservationSpace(view_shape, np.full(view_shape, low, np.float32), np.full(view_shape, high, np.float32), dtype)
    return Plan(raw, stack, tuple(planned), view)


def _interval(raw: ObservationSpace) -> tuple[float, float]:
    low, high = np.asarray(raw.low, np.float64), np.asarray(raw.high, np.float64)
    return (float(low.min()) if low.size else -math.inf), (float(high.max()) if high.size else math.inf)


def _frame_text(shape: tuple[int, ...]) -> str:
    return f"frames of shape {shape}"


def _apply_shape(kind: str, value: Any, shape: tuple[int, ...], field: str, low: float, high: float) -> tuple[tuple[int, ...], float, float]:
    """The frame's shape (and value interval) after one step; ManifestError when the step cannot apply."""
    if kind == "grayscale":
        weights = [float(w) for w in value["weights"]]
        if len(weights) != 3:
            raise ManifestError(f"{field}: weights must be 3 numbers (R, G, B), found {len(weights)}. cv2's BGR2GRAY applied to RGB frames is [0.114, 0.587, 0.299]; its RGB2GRAY is [0.299, 0.587, 0.114].")
        if len(shape) < 1 or shape[-1] != 3:
            raise ManifestError(f"{field}: needs colour frames whose last axis has 3 channels (height, width, 3), but it gets {_frame_text(shape)}. Remove the step if the frames are grey already (a GrayscaleObservation wrapper), or move it before the step that changed the layout.")
        pos, neg = sum(w for w in weights if w > 0), sum(w for w in weights if w < 0)
        return shape[:-1], low * pos + high * neg, high * pos + low * neg
    if kind == "crop":
        if len(shape) < 2:
            raise ManifestError(f"{field}: crops the first two axes (height, width), but it gets {_frame_text(shape)}.")
        top, bottom, left, right = (int(value.get(k, 0)) for k in ("top", "bottom", "left", "right"))
        if top + bottom >= shape[0] or left + right >= shape[1]:
            raise ManifestError(
                f"{field}: removes {top} + {bottom} of {shape[0]} rows and {left} + {right} of {shape[1]} columns, "
                f"which leaves nothing of {_frame_text(shape)}. Crop less (top, bottom, left, right count rows and columns removed from each side)."
            )
        return (shape[0] - top - bottom, shape[1] - left - right, *shape[2:]), low, high
    if kind == "resize":
        if len(shape) not in (2, 3):
            raise ManifestError(f"{field}: resizes (height, width) or (height, width, channels) frames, but it gets {_frame_text(shape)}.")
        height, width, method = int(value["height"]), int(value["width"]), value.get("method", "bilinear")
        if not (1 <= height <= MAX_SIZE and 1 <= width <= MAX_SIZE):
            raise ManifestError(f"{field}: height and width must be between 1 and {MAX_SIZE}, found {height} x {width}.")
        if method == "area" and (height > shape[0] or width > shape[1]):
            raise ManifestError(f"{field}: method area matches cv2's INTER_AREA when shrinking only, but it enlarges {shape[:2]} to {(height, width)}. Use method bilinear to enlarge.")
        return (height, width, *shape[2:]), low, high
    if kind == "reshape":
        target = [int(d) for d in value]
        size = math.prod(shape)
        unknown = [d for d in target if d == -1]
        known = math.prod(d for d in target if d != -1)
        bad = any(d == 0 or d < -1 for d in target) or len(unknown) > 1
        if bad or (not unknown and known != size) or (unknown and (known == 0 or size % known)):
            raise ManifestError(
                f"{field}: {target} cannot hold {_frame_text(shape)} ({size} values; the target has "
                f"{known if not unknown else f'a multiple of {known}'}). Give positive sizes whose product is {size} (at most one -1)."
            )
        return tuple(d if d != -1 else size // known for d in target), low, high
    if kind == "transpose":
        axes = [int(a) for a in value]
        if sorted(axes) != list(range(len(shape))):
            raise ManifestError(f"{field}: {axes} is not an order of the axes 0..{len(shape) - 1} of {_frame_text(shape)}. List each axis of the frame once.")
        return tuple(shape[a] for a in axes), low, high
    if kind == "scale":
        s = float(value)
        return shape, min(low * s, high * s), max(low * s, high * s)
    raise ManifestError(f"env.preprocess: unknown step '{kind}'; the steps are {', '.join(STEPS)}.")


# Resampling matrices with cv2.resize's semantics: out = Rh @ frame @ Rw.T (per channel).

def resize_matrix(source: int, target: int, method: str) -> np.ndarray:
    """(target, source) weights of one axis of cv2.resize (INTER_LINEAR, INTER_AREA when shrinking, INTER_NEAREST)."""
    matrix = np.zeros((target, source), np.float64)
    scale = 1.0 / (target / source)  # cv2: scale_x = 1 / inv_scale_x, inv_scale_x = dsize / ssize
    if method == "nearest":
        for d in range(target):  # cv2: floor(dx * ifx), ifx = 1 / inv_scale_x
            matrix[d, min(int(math.floor(d * scale)), source - 1)] = 1.0
    elif method == "bilinear":
        for d in range(target):
            fx = float(np.float32((d + 0.5) * scale - 0.5))  # cv2 keeps fx in single precision
            sx = math.floor(fx)
            fx -= sx
            if sx < 0:
                sx, fx = 0, 0.0
            if sx >= source - 1:
                sx, fx = source - 1, 0.0
            matrix[d, sx] += 1.0 - fx
            if fx:
                matrix[d, sx + 1] += fx
    elif method == "area":
        for d in range(target):  # cv2's computeResizeAreaTab: the overlap of each source cell, by area
            fsx1 = d * scale
            fsx2 = fsx1 + scale
            cell = min(scale, source - fsx1)
            sx1, sx2 = math.ceil(fsx1), math.floor(fsx2)
            sx2 = min(sx2, source - 1)
            sx1 = min(sx1, sx2)
            if sx1 - fsx1 > 1e-3:
                matrix[d, sx1 - 1] += (sx1 - fsx1) / cell
            for sx in range(sx1, sx2):
                matrix[d, sx] += 1.0 / cell
            if fsx2 - sx2 > 1e-3:
                matrix[d, sx2] += min(min(fsx2 - sx2, 1.0), cell) / cell
    else:
        raise ValueError(method)
    return matrix
