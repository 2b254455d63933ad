"""Run a pwconvert bundle in an app: numpy and onnxruntime only, never torch.

    from pwconvert.runtime import Bundle
    bundle = Bundle.load("out/cartpole.pwnet")
    action = bundle.act(obs)                 # what env.step takes
    why = bundle.explain(obs)                # similarities, contributions W' * sim, deciding prototype
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from pwconvert.errors import BundleError
from pwconvert.spaces import ActionSpace, ObservationSpace

OUTPUTS = ("action", "action_values", "similarities")


SESSION_OPTIONS = {"intra_op_num_threads": 1, "inter_op_num_threads": 1, "execution_mode": "sequential", "graph_optimization_level": "all"}
"""The default: one thread beats onnxruntime's thread pool for small (MLP) graphs at batch 1 and 1024 alike
(benchmarks/RESULTS.md); `tune_session_options` picks per bundle, since convolutions do gain from more threads."""

_LEVELS = {"all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL, "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
           "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC, "none": ort.GraphOptimizationLevel.ORT_DISABLE_ALL}
_MODES = {"sequential": ort.ExecutionMode.ORT_SEQUENTIAL, "parallel": ort.ExecutionMode.ORT_PARALLEL}


def make_session(model: bytes | str | Path, settings: dict[str, Any] | None = None) -> ort.InferenceSession:
    """A CPU inference session with the given settings (SESSION_OPTIONS by default) and quiet logging."""
    settings = {**SESSION_OPTIONS, **{k: v for k, v in (settings or {}).items() if k in SESSION_OPTIONS}}
    options = ort.SessionOptions()
    options.graph_optimization_level = _LEVELS[settings["graph_optimization_level"]]
    options.execution_mode = _MODES[settings["execution_mode"]]
    options.intra_op_num_threads = int(settings["intra_op_num_threads"])  # 0: onnxruntime's default pool
    options.inter_op_num_threads = int(settings["inter_op_num_threads"])
    options.log_severity_level = 3
    source = str(model) if isinstance(model, Path) else model
    return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])


POOL_FLOOR_US = 50.0
"""Graphs faster than this on one thread keep one thread (MLP policies take 5-20 us, where the pool's hand-offs
cost more than they save); slower ones (CNNs: 100-250 us here) take the pool when it is POOL_MARGIN faster."""
POOL_MARGIN = 1.1
"""The choice is recorded in bundle.json, and two wraps of the same inputs must give the same bundle: both tests
sit far from where timing noise on a shared machine (+-30% here) could flip them (CNN bundles measure 1.4-1.6x)."""


def choose_threads(measured: dict[int, float]) -> int:
    """1, or 0 for onnxruntime's pool, from batch-1 latencies keyed by thread setting."""
    return 0 if measured[1] > POOL_FLOOR_US and measured[1] > POOL_MARGIN * measured[0] else 1


def tune_session_options(model: bytes, obs_shape: tuple[int, ...], seconds: float = 0.3) -> tuple[dict[str, Any], dict[str, float]]:
    """SESSION_OPTIONS with the thread count (1, or onnxruntime's pool) for this graph, and the batch-1 latencies (us).

    One thread wins for small (MLP) graphs; the pool wins clearly for CNNs (see choose_threads). Each session is
    warmed up first (a pool's first calls are slower), and the two are timed in alternating blocks, so load that
    comes and goes falls on both.
    """
    sessions = {threads: make_session(model, {"intra_op_num_threads": threads}) for threads in (1, 0)}
    feed = {"obs": np.zeros((1, *obs_shape), input_dtype(sessions[1]))}

    def block(session: ort.InferenceSession, length: float) -> float:
        time.sleep(0.01)  # the pool's workers spin a while after a call; on 2 cores they would slow the other session
        calls, started = 0, time.perf_counter()
        while time.perf_counter() - started < length:
            session.run(None, feed)
            calls += 1
        return (time.perf_counter() - started) / calls * 1e6

    for session in sessions.values():
        block(session, seconds / 6)
    rounds, measured = 5, {threads: math.inf for threads in sessions}
    for _ in range(rounds):  # the fastest block of each: other work on the machine only ever adds time
        for threads, session in sessions.items():
            measured[threads] = min(measured[threads], block(session, seconds / (3 * rounds)))
    return {**SESSION_OPTIONS, "intra_op_num_threads": choose_threads(measured)}, {"1 thread": measured[1], "all threads": measured[0]}


def input_dtype(session: ort.InferenceSession) -> np.dtype:
    """What the graph's `obs` input takes: uint8 for pixel bundles, float32 otherwise."""
    return np.dtype(np.uint8) if session.get_inputs()[0].type == "tensor(uint8)" else np.dtype(np.float32)


CHUNK_ELEMENTS = 1 << 22
"""Observation elements per onnxruntime call when a large batch is pushed through a graph (checks, calibration):
a CNN's float copies and feature maps of thousands of frames at once would take gigabytes."""


def run_chunked(session: ort.InferenceSession, outputs: list[str], obs: np.ndarray) -> list[np.ndarray]:
    """`session.run(outputs, {"obs": obs})` in row chunks of at most CHUNK_ELEMENTS input elements, concatenated."""
    dtype = input_dtype(session)
    rows = max(1, CHUNK_ELEMENTS // max(1, int(np.prod(obs.shape[1:]))))
    if len(obs) <= rows:
        return session.run(outputs, {"obs": np.ascontiguousarray(obs, dtype=dtype)})
    parts = [session.run(outputs, {"obs": np.ascontiguousarray(obs[i:i + rows], dtype=dtype)}) for i in range(0, len(obs), rows)]
    return [np.concatenate([part[k] for part in parts]) for k in range(len(outputs))]


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def read_meta(path: Path) -> dict[str, Any]:
    """bundle.json of the bundle directory `path`, parsed but not validated."""
    meta_path = path / "bundle.json"
    if not meta_path.is_file():
        raise BundleError(f"{path}: not a pwconvert bundle (no bundle.json). Pass the NAME.pwnet directory that `pwconvert wrap` wrote.")
    try:
        return json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BundleError(f"{meta_path}: not valid JSON ({exc}); the bundle is corrupted. Re-run `pwconvert wrap`.") from None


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


def familiarity_scores(similarities: np.ndarray) -> np.ndarray:
    """(B, P) similarities -> (B,) familiarity: the mean similarity to the prototypes."""
    return similarities.mean(axis=-1)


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
        self._proto_weight = np.array([p.weight for p in self.prototypes], dtype=np.float32)

    @classmethod
    def load(cls, path: str | Path, threads: int | None = None, verify: bool = True) -> "Bundle":
        """Open a bundle with the session settings it records (`threads` overrides the thread count; 0: all).

        With `verify`, refuse a model.onnx whose sha256 differs from bundle.json's.
        """
        path = Path(path)
        meta = read_meta(path)
        model_path = path / "model.onnx"
        if verify:
            expected = meta.get("files", {}).get("model.onnx")
            if not model_path.is_file() or sha256_file(model_path) != expected:
                raise BundleError(
                    f"{model_path}: missing or different from the sha256 recorded in bundle.json; the bundle was "
                    "modified or corrupted. Run `pwconvert validate` on it, or re-run `pwconvert wrap`."
                )
        settings = dict(meta.get("runtime") or {})
        if threads is not None:
            settings["intra_op_num_threads"] = threads
        return cls(path, meta, make_session(model_path, settings))

    def _batch(self, obs: Any) -> tuple[np.ndarray, bool]:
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
        """All three outputs for a batch (or one observation, as a batch of 1)."""
        batch, _ = self._batch(obs)
        return dict(zip(OUTPUTS, self.session.run(list(OUTPUTS), {"obs": batch})))

    def act(self, obs: Any) -> Any:
        """The action for one observation, or an array of actions for a batch."""
        batch, single = self._batch(obs)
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
        return familiarity_scores(self.run(obs)["similarities"]) < threshold

    def explain(self, obs: Any) -> Explanation:
        """The decision on one observation, with every prototype's similarity and contribution."""
        batch, single = self._batch(obs)
        if not single:
            raise ValueError("explain takes one observation; call it per state, or use run() for a batch")
        out = self.run(batch)
        sims = out["similarities"][0]
        contributions = self._proto_weight * sims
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
        score = float(familiarity_scores(sims))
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
