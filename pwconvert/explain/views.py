"""The pictures a person sees of a state: the rendered scene above the agent's own view of it."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from pwconvert.errors import ManifestError
from pwconvert.manifest import EnvSpec, Manifest
from pwconvert.pipeline.collect import Trajectories, replay_frame
from pwconvert.pipeline.select import PrototypeChoice
from pwconvert.spaces import ObservationSpace


def prototype_image(proto: PrototypeChoice, manifest: Manifest, data: Trajectories, renders: bool, action_name: str) -> Image.Image:
    """What a person sees: the scene (the user's image or the rendered frame) above the agent's own view of it."""
    title = f"{proto.spec.name}  ({action_name}, W' {proto.spec.weight:+g})"
    view = observation_view(agent_input(manifest.env, proto.state), title, list(manifest.env.observation_labels) or None)
    scene = None
    if proto.spec.state.image is not None:
        try:
            scene = Image.open(proto.spec.state.image).convert("RGB")
        except OSError as exc:
            raise ManifestError(f"{manifest.path}: prototype '{proto.spec.name}' image {proto.spec.state.image} cannot be read ({exc}).") from exc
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


def agent_input(env: EnvSpec, state: np.ndarray) -> np.ndarray:
    """`state` (as env.step returns it) as the agent sees it: after env.preprocess and the env.stack order, if declared."""
    if not env.preprocess and env.stack is None:
        return state
    from pwconvert.agents.preprocess import agent_view
    from pwconvert.manifest.preprocess import plan

    state = np.asarray(state)
    raw = ObservationSpace(tuple(state.shape), np.zeros(state.shape, np.float32), np.full(state.shape, 255, np.float32), state.dtype.name)
    found = plan(env.preprocess, env.stack, raw)
    return agent_view(found, state) if found is not None else state


def _rendered(manifest: Manifest, data: Trajectories, row: int) -> np.ndarray | None:
    """The environment's frame at `row`, or None where rendering needs a package that is missing."""
    from gymnasium.error import DependencyNotInstalled

    try:
        return replay_frame(manifest.env, data, row)
    except (DependencyNotInstalled, ImportError):
        return None


def observation_view(state: np.ndarray, title: str, labels: list[str] | None = None) -> Image.Image:
    """The agent's input: a labelled bar chart for a feature vector, the picture itself for image observations, and
    a stack of frames (FrameStackObservation, channel-first stacks) as its frames side by side, oldest first."""
    if state.ndim == 1 or state.size <= 16:
        return state_chart(state, title, labels)
    frames = _frames(np.asarray(state, dtype=np.float64))
    low, high = min(float(f.min()) for f in frames), max(float(f.max()) for f in frames)
    pictures = [Image.fromarray(((f - low) / (high - low or 1.0) * 255).astype(np.uint8)).convert("RGB") for f in frames]
    gap = 4 if len(pictures) > 1 else 0
    strip = Image.new("RGB", (sum(p.width for p in pictures) + gap * (len(pictures) - 1), max(p.height for p in pictures)), "white")
    x = 0
    for picture in pictures:
        strip.paste(picture, (x, 0))
        x += picture.width + gap
    scale = max(1, 256 // max(strip.size))
    return strip.resize((strip.width * scale, strip.height * scale), Image.NEAREST)


def _frames(array: np.ndarray) -> list[np.ndarray]:
    """An image observation as a list of (H, W) or (H, W, 3) frames."""
    if array.ndim == 2:
        return [array]
    if array.ndim == 3:
        if array.shape[-1] in (1, 3) and array.shape[0] not in (1, 3):
            return [array if array.shape[-1] == 3 else array[..., 0]]  # one channel-last frame
        if array.shape[0] == 3:
            return [np.moveaxis(array, 0, -1)]  # one channel-first colour frame
        return list(array)  # channel-first greyscale stack (or one channel)
    if array.ndim == 4:  # a stack of frames: (stack, H, W, C) or (stack, C, H, W)
        if array.shape[1] in (1, 3) and array.shape[-1] not in (1, 3):
            array = np.moveaxis(array, 1, -1)
        return [frame if frame.shape[-1] == 3 else frame[..., 0] for frame in array]
    return [array.reshape(array.shape[0], -1)]  # anything else: rows of numbers, shown as a grey image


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
