"""Run a pwconvert bundle in an app: numpy and onnxruntime only, never torch.

    from pwconvert.runtime import Bundle
    bundle = Bundle.load("out/cartpole.pwnet")
    action = bundle.act(obs)                 # what env.step takes
    why = bundle.explain(obs)                # similarities, contributions W' * sim, deciding prototype
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from pwconvert.errors import BundleError
from pwconvert.runtime.contract import check_onnxruntime
from pwconvert.runtime.integrity import MODEL, read_meta, verify_bundle
from pwconvert.runtime.sessions import input_dtype, make_session
from pwconvert.spaces import ActionSpace, ObservationSpace

OUTPUTS = ("action", "action_values", "similarities", "contributions", "familiarity")
"""What model.onnx computes: the action and its explanation, so every runtime reads them off the graph."""


@dataclass(frozen=True)
class Prototype:
    index: int
    """Position in the `similarities` output."""
    name: str
    action: int
    """Index of the action (discrete) or action dimension (continuous) it drives."""
    action_name: str
    weight: float
    """W'[action, index]."""
    image: Path
    state: Path


@dataclass(frozen=True)
class Explanation:
    """Why the bundle acts as it does on one state, read straight off the network's own computation."""

    action: Any
    """What env.step takes: an int (discrete) or a float32 array (continuous)."""
    action_values: np.ndarray  # (M,) pre-activation a'
    similarities: np.ndarray  # (P,)
    contributions: np.ndarray  # (P,) W' * sim, each to its own action
    prototypes: tuple[Prototype, ...]
    most_similar: Prototype
    deciding: tuple[Prototype, ...]
    """Discrete: the chosen action's largest contributor. Continuous: one per action dimension, largest |W' * sim|."""
    action_name: str
    """Discrete: the chosen action's name; continuous: the action names joined."""
    familiarity: float
    """Mean similarity to the prototypes: low where the state is unlike what the black box was trained on."""
    unfamiliar: bool | None
    """familiarity below the bundle's calibrated threshold (None for a bundle without a calibration)."""


class Bundle:
    """A loaded `NAME.pwnet/` directory."""

    def __init__(self, path: Path, meta: dict[str, Any], session: ort.InferenceSession):
        self.path = path
        self.meta = meta
        self.session = session
        self.observation_space = ObservationSpace.from_json(meta["observation_space"])
        self.action_space = ActionSpace.from_json(meta["action_space"])
        self.action_names = [a["name"] for a in meta["actions"]]
        self.prototypes = tuple(
            Prototype(
                index=i,
                name=p["name"],
                action=int(p["action"]),
                action_name=self.action_names[int(p["action"])],
                weight=float(p["weight"]),
                image=path / p["image"],
                state=path / p["state"],
            )
            for i, p in enumerate(meta["prototypes"])
        )
        self._proto_action = np.array([p.action for p in self.prototypes])
        self.input_dtype = input_dtype(session)

    @classmethod
    def load(cls, path: str | Path, threads: int | None = None, verify: bool = True) -> Bundle:
        """Open a bundle with the session settings it records (`threads` overrides the thread count; 0: all).

        With `verify`, refuse a bundle whose bundle.json was edited or whose files differ from the hashes it records.
        """
        path = Path(path)
        meta = read_meta(path)
        if verify:
            verify_bundle(path, meta)
        check_onnxruntime(meta, ort.__version__)
        model_path = path / MODEL
        settings = dict(meta.get("runtime") or {})
        if threads is not None:
            settings["intra_op_num_threads"] = threads
        session = make_session(model_path, settings)
        missing = [name for name in OUTPUTS if name not in {o.name for o in session.get_outputs()}]
        if missing:
            raise BundleError(f"{model_path}: the graph has no {', '.join(missing)} output(s); it was made by an older pwconvert. Re-run `pwconvert wrap` to get a bundle this runtime reads.")
        return cls(path, meta, session)

    def batch(self, obs: Any) -> tuple[np.ndarray, bool]:
        """`obs` as the graph's input batch; a wrong shape, kind or value is refused, never silently turned into an action."""
        raw = np.asarray(obs)
        shape = self.observation_space.shape
        if raw.dtype.kind not in "biuf":
            raise ValueError(f"observation has dtype {raw.dtype}; this bundle takes numbers ({self.input_dtype.name}) of shape {shape} or a batch of them")
        if raw.shape != shape and raw.shape[1:] != shape:
            raise ValueError(f"observation has shape {raw.shape}; this bundle takes {shape} or a batch (B, {', '.join(map(str, shape))})")
        if self.input_dtype == np.uint8:
            if raw.dtype.kind == "f":
                raise ValueError(f"observation has dtype {raw.dtype}; this bundle takes uint8 frames exactly as the environment gives them "
                                 "(0..255, unscaled): the scaling the agent expects happens inside the graph")
            if raw.size and (raw.min() < 0 or raw.max() > 255):
                raise ValueError(f"observation values range over {raw.min()}..{raw.max()}; uint8 frames lie in 0..255")
        elif raw.dtype.kind == "f" and not np.isfinite(raw).all():
            bad = int(np.size(raw) - np.isfinite(raw).sum())
            raise ValueError(f"observation has {bad} NaN or infinite value(s); the bundle's action would be meaningless. Check the environment or the preprocessing")
        array = raw.astype(self.input_dtype, copy=False)
        return (array[None], True) if raw.shape == shape else (array, False)

    def run(self, obs: Any) -> dict[str, np.ndarray]:
        """Every output (OUTPUTS) for a batch (or one observation, as a batch of 1)."""
        batch, _ = self.batch(obs)
        return dict(zip(OUTPUTS, self.session.run(list(OUTPUTS), {"obs": batch})))

    def act(self, obs: Any) -> Any:
        """The action for one observation, or an array of actions for a batch."""
        batch, single = self.batch(obs)
        (action,) = self.session.run(["action"], {"obs": batch})
        if not single:
            return action
        return int(action[0]) if self.action_space.discrete else action[0]

    @property
    def familiarity_threshold(self) -> float | None:
        """Below this familiarity a state is unfamiliar (calibrated by `pwconvert wrap` on held-out states)."""
        calibration = self.meta.get("familiarity")
        return float(calibration["threshold"]) if calibration else None

    def unfamiliar(self, obs: Any) -> np.ndarray:
        """Per state of a batch: is it unfamiliar (far from every prototype and the training data)?"""
        threshold = self.familiarity_threshold
        if threshold is None:
            raise BundleError(f"{self.path}: this bundle has no familiarity calibration; re-wrap it with pwconvert >= 0.1.")
        batch, _ = self.batch(obs)
        (familiarity,) = self.session.run(["familiarity"], {"obs": batch})
        return familiarity < threshold

    def explain(self, obs: Any) -> Explanation:
        """The decision on one observation, with every prototype's similarity and contribution."""
        batch, single = self.batch(obs)
        if not single:
            raise ValueError("explain takes one observation; call it per state, or use run() for a batch")
        out = self.run(batch)
        sims, contributions = out["similarities"][0], out["contributions"][0]
        if self.action_space.discrete:
            chosen = int(out["action"][0]) - self.action_space.start
            own = np.flatnonzero(self._proto_action == chosen)
            deciding: tuple[Prototype, ...] = (self.prototypes[int(own[np.argmax(contributions[own])])],)
            action: Any = int(out["action"][0])
        else:
            deciding = tuple(
                self.prototypes[int(own[np.argmax(np.abs(contributions[own]))])]
                for own in (np.flatnonzero(self._proto_action == i) for i in range(self.action_space.size))
            )
            action = out["action"][0]
        score = float(out["familiarity"][0])
        threshold = self.familiarity_threshold
        return Explanation(
            action=action,
            action_values=out["action_values"][0],
            similarities=sims,
            contributions=contributions,
            prototypes=self.prototypes,
            most_similar=self.prototypes[int(np.argmax(sims))],
            deciding=deciding,
            action_name=self.action_names[action - self.action_space.start] if self.action_space.discrete else ", ".join(self.action_names),
            familiarity=score,
            unfamiliar=None if threshold is None else score < threshold,
        )
