"""onnxruntime sessions for bundles and agents: CPU, quiet, with the thread setting a bundle records."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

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


POOL_FLOOR_MULTIPLY_ADDS = 2_000_000
"""Graphs with less work than this per batch-1 call keep one thread without a race: MLP policies, where the pool's
hand-offs cost more than they save. The floor is counted from the graph, not timed, so that load on the wrapping
machine cannot flip it (a timed floor did: a busy machine made an MLP look slow enough for the pool)."""
POOL_MARGIN = 1.2
"""Above the floor (CNNs), the pool when it is this much faster than one thread at batch 1. The choice is recorded in
bundle.json, and two wraps of the same inputs should give the same bundle: the margin sits far from 1, where timing
noise on a shared machine would flip it."""


def choose_threads(measured: dict[int, float], multiply_adds: int | None) -> int:
    """1, or 0 for onnxruntime's pool, from batch-1 latencies keyed by thread setting and the graph's work per call
    (None: not known, so the race alone decides)."""
    heavy = multiply_adds is None or multiply_adds >= POOL_FLOOR_MULTIPLY_ADDS
    return 0 if heavy and measured[1] > POOL_MARGIN * measured[0] else 1


def tune_session_options(model: bytes, obs_shape: tuple[int, ...], multiply_adds: int | None, seconds: float = 0.3) -> tuple[dict[str, Any], dict[str, float]]:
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
    return {**SESSION_OPTIONS, "intra_op_num_threads": choose_threads(measured, multiply_adds)}, {"1 thread": measured[1], "all threads": measured[0]}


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
