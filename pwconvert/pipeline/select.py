"""Choose each prototype's state as the manifest says.

Automatic choices (the selectors of pwconvert.pipeline.selectors, and `ideal`) look only at training rows and never
pick the same state twice, so every prototype is a distinct real state the black box met.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pwconvert.errors import ManifestError
from pwconvert.manifest import Manifest, PrototypeSpec
from pwconvert.manifest.preprocess import plan
from pwconvert.pipeline.collect import Trajectories
from pwconvert.pipeline.selectors import SELECTORS, Candidates, Chosen, NoCandidate
from pwconvert.spaces import ActionSpace, ObservationSpace


@dataclass
class PrototypeChoice:
    """A prototype's chosen state, before training (the bundle's own record is `pwconvert.runtime.Prototype`)."""

    spec: PrototypeSpec
    action: int
    """Index of the action (or action dimension) it drives."""
    state: np.ndarray  # (*obs_shape,) float32
    row: int | None
    """Row of the collected data it came from (None for a state loaded from a file)."""


def _where(manifest: Manifest, action: int, position: int | None = None) -> str:
    base = f"{manifest.path}: actions[{action}] ('{manifest.actions[action].name}')"
    return base if position is None else f"{base}.prototypes[{position}]"


def check_manifest(manifest: Manifest, observation: ObservationSpace, action_space: ActionSpace) -> None:
    """Checks that need the environment's spaces, run before any data is collected."""
    env = manifest.env.id
    try:
        plan(manifest.env.preprocess, manifest.env.stack, observation)  # env.preprocess steps must fit the env's frames
    except ManifestError as exc:
        raise ManifestError(f"{manifest.path}: {exc} ({env} gives observations of shape {observation.shape}, {observation.dtype}, after env.wrappers and env.stack.)") from exc
    if len(manifest.actions) != action_space.size:
        kind = f"{action_space.size} discrete actions" if action_space.discrete else f"{action_space.size} action dimensions"
        raise ManifestError(f"{manifest.path}: actions lists {len(manifest.actions)} entries but {env} has {kind}; list exactly one entry per action, in order.")
    for i, action in enumerate(manifest.actions):
        if action_space.discrete and action.activation not in (None, "identity"):
            raise ManifestError(f"{_where(manifest, i)}: activation '{action.activation}' applies to continuous actions only; {env} has discrete actions, whose scores are softmaxed. Remove it.")
        for j, proto in enumerate(action.prototypes):
            state = proto.state
            if state.kind == "select" and SELECTORS[state.selector].discrete_only and not action_space.discrete:
                raise ManifestError(f"{_where(manifest, i, j)}.state: {state.selector} needs discrete actions; for {env}'s continuous actions use {{ideal: [...]}} with {action_space.size} values.")
            if state.kind == "ideal" and len(state.ideal or ()) != action_space.size:
                raise ManifestError(f"{_where(manifest, i, j)}.state.ideal has {len(state.ideal or ())} values; {env} needs {action_space.size} (one per action).")
            if state.kind == "file":
                load_state_file(state.file, observation, _where(manifest, i, j))
    labels = manifest.env.observation_labels
    if labels and len(labels) != int(np.prod(observation.shape)):
        raise ManifestError(f"{manifest.path}: env.observation_labels has {len(labels)} names but {env}'s observations have {int(np.prod(observation.shape))} features; give one name per feature or remove it.")


def load_state_file(path: Path | None, observation: ObservationSpace, where: str) -> np.ndarray:
    if path is None or not path.is_file():
        raise ManifestError(f"{where}.state.file: {path} not found. Save the observation with numpy.save and give its path relative to the manifest.")
    try:
        state = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise ManifestError(f"{where}.state.file: {path} is not a .npy array ({exc}). Save it with numpy.save.") from exc
    state = np.asarray(state, dtype=np.float32)
    if state.shape != observation.shape and state.shape != (1, *observation.shape):
        raise ManifestError(f"{where}.state.file: {path} has shape {state.shape}; the environment's observations have shape {observation.shape}.")
    return state.reshape(observation.shape)


def select_prototypes(
    manifest: Manifest, data: Trajectories, train_rows: np.ndarray, action_space: ActionSpace, observation: ObservationSpace,
    q_values: bool = False,
) -> list[PrototypeChoice]:
    """One state per prototype, in bundle order (by action, then as listed); `q_values`: the black box's outputs are
    action values (selectors that weigh its confidence use value margins)."""
    outputs = data.extras["outputs"]
    taken: set[int] = set()
    chosen: list[PrototypeChoice] = []
    for position, (action, spec) in enumerate(manifest.prototypes):
        where = _where(manifest, action, list(manifest.actions[action].prototypes).index(spec))
        state = spec.state
        row: int | None
        if state.kind == "index":
            if state.index >= len(data):
                raise ManifestError(f"{where}.state.index is {state.index}, but only {len(data)} states were collected; choose an index below {len(data)} or collect more data.")
            row = int(state.index)
        elif state.kind == "file":
            chosen.append(PrototypeChoice(spec, action, load_state_file(state.file, observation, where), None))
            continue
        else:
            free = np.setdiff1d(train_rows, np.fromiter(taken, np.int64, len(taken)))
            if state.kind == "ideal":
                target = np.asarray(state.ideal, dtype=np.float32)
                behaviour = _softmax(outputs[free]) if action_space.discrete else data.actions[free]
                row = int(free[np.argmin(np.sum((behaviour - target) ** 2, axis=1))])
            else:
                earlier = tuple(Chosen(p.row, p.action, p.state) for p in chosen)
                candidates = Candidates(data, free, train_rows, action, action_space, (manifest.training.seed, position), earlier, q_values)
                try:
                    row = SELECTORS[state.selector].choose(candidates)
                except NoCandidate as exc:
                    ideal = [1 if a == action else 0 for a in range(action_space.size)]
                    raise ManifestError(
                        f"{where}.state: {state.selector} found no state to choose: {exc} ('{manifest.actions[action].name}'). Choose the state with "
                        f"{{ideal: {ideal}}} (the state where the black box comes closest to choosing it), {{index: N}} or {{file: ...}}."
                    ) from exc
        taken.add(row)
        chosen.append(PrototypeChoice(spec, action, data.obs[row].copy(), row))
    return chosen


def state_sha256(state: np.ndarray) -> str:
    """What pins a prototype: the sha256 of its state as float32 C-order bytes (the same for a uint8 frame and its floats)."""
    return hashlib.sha256(np.ascontiguousarray(state, dtype="<f4").tobytes()).hexdigest()


class PinMismatch(ManifestError):
    """A pinned prototype's choice landed on another state than the one its name was written for."""


def check_pins(manifest: Manifest, chosen: list[PrototypeChoice], data: Trajectories, repin: bool) -> list[str]:
    """Fail where a prototype's `sha256` pin differs from its chosen state; with `repin`, return a note per change instead.

    Automatic and `index` choices are positional: new data or another agent moves them, and the human-written name
    would then describe a state nobody looked at.
    """
    notes = []
    for proto in chosen:
        pin, got = proto.spec.sha256, state_sha256(proto.state)
        if pin is None or pin == got:
            continue
        where = _where(manifest, proto.action, list(manifest.actions[proto.action].prototypes).index(proto.spec))
        now = "" if proto.row is None else f" (row {proto.row}: episode {int(data.episode[proto.row])}, step {int(data.step[proto.row])})"
        choice = "{" + ", ".join(f"{k}: {v}" for k, v in proto.spec.state.describe().items()) + "}"
        if repin:
            notes.append(f"{where} ('{proto.spec.name}') re-pinned: its state changed{now}; set its sha256 to {got} once its name fits the new picture.")
            continue
        raise PinMismatch(
            f"{where}.sha256: prototype '{proto.spec.name}' is pinned to state {pin[:12]}..., but {choice} now "
            f"chooses another state{now}, sha256 {got[:12]}... (the collected data, the agent or the selection changed), so its name "
            "may no longer describe it. To keep the pinned state, give it as {file: ...} (the previous bundle's prototypes/*.npy); "
            "to accept the new one, look at its picture, rename the prototype if needed and wrap again with --repin, then "
            f"set sha256 to {got}."
        )
    return notes


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)
