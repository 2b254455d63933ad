"""Choose each prototype's state as the manifest says, and make the picture a person will see of it.

Automatic choices (class_mean, ideal, random) look only at training rows and never pick the same state twice,
so every prototype is a distinct real state the black box met.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from pwconvert.errors import ManifestError
from pwconvert.manifest import Manifest, PrototypeSpec
from pwconvert.rollout import Trajectories, replay_frame
from pwconvert.spaces import ActionSpace, ObservationSpace


@dataclass
class Prototype:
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
    if len(manifest.actions) != action_space.size:
        kind = f"{action_space.size} discrete actions" if action_space.discrete else f"{action_space.size} action dimensions"
        raise ManifestError(f"{manifest.path}: actions lists {len(manifest.actions)} entries but {env} has {kind}; list exactly one entry per action, in order.")
    for i, action in enumerate(manifest.actions):
        if action_space.discrete and action.activation not in (None, "identity"):
            raise ManifestError(f"{_where(manifest, i)}: activation '{action.activation}' applies to continuous actions only; {env} has discrete actions, whose scores are softmaxed. Remove it.")
        for j, proto in enumerate(action.prototypes):
            state = proto.state
            if state.kind == "class_mean" and not action_space.discrete:
                raise ManifestError(f"{_where(manifest, i, j)}.state: class_mean needs discrete actions; for {env}'s continuous actions use {{ideal: [...]}} with {action_space.size} values.")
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
        raise ManifestError(f"{where}.state.file: {path} is not a .npy array ({exc}). Save it with numpy.save.") from None
    state = np.asarray(state, dtype=np.float32)
    if state.shape != observation.shape and state.shape != (1, *observation.shape):
        raise ManifestError(f"{where}.state.file: {path} has shape {state.shape}; the environment's observations have shape {observation.shape}.")
    return state.reshape(observation.shape)


def select_prototypes(
    manifest: Manifest, data: Trajectories, train_rows: np.ndarray, action_space: ActionSpace, observation: ObservationSpace
) -> list[Prototype]:
    """One state per prototype, in bundle order (by action, then as listed)."""
    latents, outputs = data.extras["latents"], data.extras["outputs"]
    taken: set[int] = set()
    chosen: list[Prototype] = []
    for position, (action, spec) in enumerate(manifest.prototypes):
        where = _where(manifest, action, list(manifest.actions[action].prototypes).index(spec))
        state = spec.state
        row: int | None
        if state.kind == "index":
            if state.index >= len(data):
                raise ManifestError(f"{where}.state.index is {state.index}, but only {len(data)} states were collected; choose an index below {len(data)} or collect more data.")
            row = int(state.index)
        elif state.kind == "file":
            chosen.append(Prototype(spec, action, load_state_file(state.file, observation, where), None))
            continue
        else:
            candidates = np.setdiff1d(train_rows, np.fromiter(taken, np.int64, len(taken)))
            if state.kind == "class_mean":
                own = candidates[data.actions[candidates] - action_space.start == action]
                if len(own) == 0:
                    raise ManifestError(f"{where}.state: class_mean needs training states where the black box chose '{manifest.actions[action].name}', but it never did in {len(train_rows)} training states. Choose the state with {{index: N}}, {{file: ...}} or {{ideal: [...]}}.")
                mean = latents[train_rows[data.actions[train_rows] - action_space.start == action]].mean(axis=0)
                row = int(own[np.argmin(np.sum((latents[own] - mean) ** 2, axis=1))])
            elif state.kind == "ideal":
                target = np.asarray(state.ideal, dtype=np.float32)
                behaviour = _softmax(outputs[candidates]) if action_space.discrete else data.actions[candidates]
                row = int(candidates[np.argmin(np.sum((behaviour - target) ** 2, axis=1))])
            else:  # random
                rng = np.random.default_rng([manifest.training.seed, position])
                row = int(rng.choice(candidates))
        taken.add(row)
        chosen.append(Prototype(spec, action, data.obs[row].copy(), row))
    return chosen


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def prototype_image(proto: Prototype, manifest: Manifest, data: Trajectories, renders: bool, action_name: str) -> Image.Image:
    """What a person sees: the scene (the user's image or the rendered frame) above the agent's own view of it."""
    title = f"{proto.spec.name}  ({action_name}, W' {proto.spec.weight:+g})"
    view = observation_view(proto.state, title, list(manifest.env.observation_labels) or None)
    scene = None
    if proto.spec.state.image is not None:
        try:
            scene = Image.open(proto.spec.state.image).convert("RGB")
        except OSError as exc:
            raise ManifestError(f"{manifest.path}: prototype '{proto.spec.name}' image {proto.spec.state.image} cannot be read ({exc}).") from None
    elif renders and proto.row is not None:
        frame = _rendered(manifest, data, proto.row)
        scene = Image.fromarray(frame) if frame is not None else None
    if scene is None:
        return view
    width = max(scene.width, view.width)
    sheet = Image.new("RGB", (width, scene.height + view.height), "white")
    sheet.paste(scene, ((width - scene.width) // 2, 0))
    sheet.paste(view, ((width - view.width) // 2, scene.height))
    return sheet


def _rendered(manifest: Manifest, data: Trajectories, row: int) -> np.ndarray | None:
    """The environment's frame at `row`, or None where rendering needs a package that is missing."""
    from gymnasium.error import DependencyNotInstalled

    try:
        return replay_frame(manifest.env, data, row)
    except (DependencyNotInstalled, ImportError):
        return None


def observation_view(state: np.ndarray, title: str, labels: list[str] | None = None) -> Image.Image:
    """The agent's input: a labelled bar chart for a feature vector, the picture itself for image observations."""
    if state.ndim == 1 or state.size <= 16:
        return state_chart(state, title, labels)
    array = np.asarray(state, dtype=np.float64)
    if array.ndim == 3 and array.shape[0] in (1, 3, 4) and array.shape[-1] not in (1, 3, 4):
        array = np.moveaxis(array, 0, -1)  # channels first -> last
    if array.ndim == 3 and array.shape[-1] not in (3,):
        array = array[..., 0]
    low, high = float(array.min()), float(array.max())
    pixels = ((array - low) / (high - low or 1.0) * 255).astype(np.uint8)
    image = Image.fromarray(pixels).convert("RGB")
    scale = max(1, 256 // max(image.size))
    return image.resize((image.width * scale, image.height * scale), Image.NEAREST)


def state_chart(state: np.ndarray, title: str, labels: list[str] | None = None) -> Image.Image:
    """A horizontal bar chart of a state vector, one labelled bar per feature, readable without a legend."""
    values = np.asarray(state, dtype=np.float64).ravel()
    labels = labels or [f"obs[{i}]" for i in range(len(values))]
    row_h = 22 if len(values) <= 32 else max(4, 700 // len(values))
    font = ImageFont.load_default(size=min(14, row_h - 4) if row_h > 8 else 8)
    title_font = ImageFont.load_default(size=16)
    label_width = max((font.getlength(label) for label in labels), default=0.0) if row_h > 8 else 0.0
    width, right, top = 640, 90, 40
    left = int(label_width) + 24
    height = top + row_h * len(values) + 20
    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)
    draw.text((10, 10), title, fill="black", font=title_font)
    scale = float(np.max(np.abs(values))) or 1.0
    zero = left + (width - left - right) // 2
    half = (width - left - right) // 2
    draw.line([(zero, top - 4), (zero, height - 16)], fill="#888888")
    for i, (label, value) in enumerate(zip(labels, values)):
        y = top + i * row_h
        end = zero + int(round(half * value / scale))
        draw.rectangle([min(zero, end), y + 2, max(zero, end), y + row_h - 3], fill="#1f77b4" if value >= 0 else "#d62728")
        if row_h > 8:
            draw.text((10, y + 2), label, fill="black", font=font)
            draw.text((width - right + 8, y + 2), f"{value:+.3f}", fill="black", font=font)
    return image
