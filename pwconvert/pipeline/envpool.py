"""The environments a collection steps: in this process, or spread over worker processes so that stepping uses
every core (a pixel environment renders each frame it steps, and that, not the policy, is most of a pixel wrap).

The policy always runs in the calling process, one batched call per step, and environment i is always reset with
the seed the caller gives it, so the data is the same whichever pool steps it and however many workers it has.
Workers are forked where the platform can (environments registered in this process stay registered there) and
leave by `os._exit`, so nothing of this process (its temporary folders, its finalizers) runs in them.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Sequence
from typing import Any

import numpy as np

from pwconvert.errors import EnvironmentSpecError
from pwconvert.manifest import EnvSpec
from pwconvert.pipeline.envs import make_env

Outcome = tuple[Any, float, bool, bool]
"""What env.step gave: (observation, reward, terminated, truncated)."""
PIXELS = 4096
"""Observations with at least this many elements are pixels: `processes=None` uses every core for them, and
pipeline.collect keeps them on disk."""


class SlotFailure(Exception):
    """Environment `index` raised `kind: text` (the original exception is the cause where it was raised here)."""

    def __init__(self, index: int, kind: str, text: str) -> None:
        super().__init__(f"{kind}: {text}")
        self.index, self.kind, self.text = index, kind, text

    def error(self, spec: EnvSpec, what: str, episode: int, step: int) -> EnvironmentSpecError:
        """The failure as a message saying where it happened (`what`: reset or step)."""
        return EnvironmentSpecError(
            f"env '{spec.id}' raised {self.kind}: {self.text} in {what} (episode {episode}, step {step}). "
            "The environment failed, not pwconvert: fix the environment, its env.kwargs or env.wrappers, and run again."
        )


def cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def worker_count(processes: int | None, width: int, observation_size: int) -> int:
    """Workers for `width` environments: `processes` (None: every core for pixel observations, else none), at most one
    per environment; 1 means stepping in this process."""
    wanted = processes if processes is not None else (cores() if observation_size >= PIXELS else 1)
    return max(1, min(wanted, width))


class InProcess:
    """`width` environments stepped one after the other in this process."""

    def __init__(self, spec: EnvSpec, width: int) -> None:
        self.envs = [make_env(spec) for _ in range(width)]
        self.action_space = self.envs[0].action_space

    def reset(self, index: int, seed: int) -> Any:
        try:
            return self.envs[index].reset(seed=seed)[0]
        except Exception as exc:  # noqa: BLE001 - any failure inside the user's environment
            raise SlotFailure(index, type(exc).__name__, str(exc)) from exc

    def step(self, moves: Sequence[tuple[int, Any]]) -> list[Outcome]:
        outcomes = []
        for index, action in moves:
            try:
                obs, reward, terminated, truncated, _ = self.envs[index].step(action)
            except Exception as exc:  # noqa: BLE001
                raise SlotFailure(index, type(exc).__name__, str(exc)) from exc
            outcomes.append((obs, float(reward), bool(terminated), bool(truncated)))
        return outcomes

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _serve(conn: Any, spec: EnvSpec, indices: list[int]) -> None:
    """A worker: make its environments, then answer reset and step requests until told to close."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what an interrupt ends, and ends its workers
    envs: dict[int, Any] = {}
    try:
        for index in indices:
            envs[index] = make_env(spec)
        conn.send(("ready", envs[indices[0]].action_space))
    except Exception as exc:  # noqa: BLE001
        conn.send(("failed", indices[0], type(exc).__name__, str(exc)))
        return
    while True:
        request = conn.recv()
        if request[0] == "close":
            break
        try:
            if request[0] == "reset":
                _, index, seed = request
                conn.send(("ok", envs[index].reset(seed=seed)[0]))
                continue
            outcomes = []
            for index, action in request[1]:
                obs, reward, terminated, truncated, _ = envs[index].step(action)
                outcomes.append((obs, float(reward), bool(terminated), bool(truncated)))
            conn.send(("ok", outcomes))
        except Exception as exc:  # noqa: BLE001
            conn.send(("failed", index, type(exc).__name__, str(exc)))
    for env in envs.values():
        env.close()


class Processes:
    """`width` environments over `workers` processes, environment i in worker i % workers; a step request goes to
    every worker at once and is answered when all have stepped their share."""

    def __init__(self, spec: EnvSpec, width: int, workers: int) -> None:
        method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
        context = multiprocessing.get_context(method)
        self.workers = workers
        self.conns, self.procs = [], []
        try:
            for w in range(workers):
                parent, child = context.Pipe()
                proc = context.Process(target=_serve, args=(child, spec, list(range(w, width, workers))), daemon=True)
                proc.start()
                child.close()
                self.conns.append(parent)
                self.procs.append(proc)
            answers = [self._answer(conn) for conn in self.conns]
        except BaseException:
            self.close()
            raise
        self.action_space = answers[0]

    def _answer(self, conn: Any) -> Any:
        try:
            reply = conn.recv()
        except EOFError as exc:
            raise EnvironmentSpecError("a worker process stepping the environment died (killed, or out of memory); set data.processes: 1 to step in one process") from exc
        if reply[0] == "failed":
            _, index, kind, text = reply
            if kind == EnvironmentSpecError.__name__:
                raise EnvironmentSpecError(text)
            raise SlotFailure(index, kind, text)
        return reply[1]

    def reset(self, index: int, seed: int) -> Any:
        conn = self.conns[index % self.workers]
        conn.send(("reset", index, seed))
        return self._answer(conn)

    def step(self, moves: Sequence[tuple[int, Any]]) -> list[Outcome]:
        shares: list[list[tuple[int, Any]]] = [[] for _ in range(self.workers)]
        for position, (index, action) in enumerate(moves):
            shares[index % self.workers].append((position, (index, action)))
        busy = [w for w in range(self.workers) if shares[w]]
        for w in busy:
            self.conns[w].send(("step", [move for _, move in shares[w]]))
        outcomes: list[Outcome | None] = [None] * len(moves)
        failure = None
        for w in busy:  # every busy worker answers, even after one failed, so that none is left mid-reply
            try:
                for (position, _), outcome in zip(shares[w], self._answer(self.conns[w])):
                    outcomes[position] = outcome
            except SlotFailure as exc:
                failure = failure or exc
        if failure is not None:
            raise failure
        return outcomes  # type: ignore[return-value]

    def close(self) -> None:
        for conn in self.conns:
            try:
                conn.send(("close",))
            except (BrokenPipeError, OSError):
                pass
        for proc in self.procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
                proc.join()
        for conn in self.conns:
            conn.close()


def env_pool(spec: EnvSpec, width: int, processes: int | None) -> InProcess | Processes:
    """The pool for `width` environments of `spec`; `processes` as `worker_count` (None: decided by the observation)."""
    if processes == 1 or width == 1:
        return InProcess(spec, width)
    if processes is None:
        probe = make_env(spec)
        size = int(np.prod(probe.observation_space.shape or (0,)))
        probe.close()
        processes = worker_count(None, width, size)
        if processes == 1:
            return InProcess(spec, width)
    return Processes(spec, width, min(processes, width))
