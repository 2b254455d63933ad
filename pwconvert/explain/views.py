"""The pictures a person sees of a state: the rendered scene above the agent's own view of it.

Charts are drawn at the size they are shown (labels of 13 px, wrapped rather than cut), and every chart of one
picture takes one scale (`chart_scale` of the bundle's prototypes), so bars compare across charts.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from pwconvert.errors import ManifestError
from pwconvert.explain.pictures import wrap_text
from pwconvert.manifest import EnvSpec, Manifest
from pwconvert.pipeline.collect import Trajectories
from pwconvert.pipeline.frames import replay_frames
from pwconvert.pipeline.select import PrototypeChoice
from pwconvert.spaces import ObservationSpace

CHART_WIDTH = 640
"""Width of a prototype's picture in the bundle (the sheet draws its own at its card width)."""
LABEL_PX = 13
"""Chart text, at the size the chart is shown: readable (the sheet and report once shrank 14 px labels to 5 px)."""
LINE_PX = 17
MOTION = (-6, -3, 0, 3, 6)
"""Steps around a prototype's state whose frames its picture shows (0: the state itself, drawn large)."""


def prototype_image(proto: PrototypeChoice, manifest: Manifest, data: Trajectories, renders: bool, action_name: str, scale: float | None = None) -> Image.Image:
    """What a person sees: the scene (the user's image or the rendered frame) above the agent's own view of it."""
    return prototype_picture(proto, manifest, prototype_scene(proto, manifest, data, renders), action_name, scale=scale)


def prototype_scene(proto: PrototypeChoice, manifest: Manifest, data: Trajectories, renders: bool) -> dict[int, Image.Image] | None:
    """The user's image of the prototype ({0: image}), else the environment's frames replayed around its row, else None."""
    if proto.spec.state.image is not None:
        try:
            return {0: Image.open(proto.spec.state.image).convert("RGB")}
        except OSError as exc:
            raise ManifestError(f"{manifest.path}: prototype '{proto.spec.name}' image {proto.spec.state.image} cannot be read ({exc}).") from exc
    if renders and proto.row is not None:
        return _rendered(manifest, data, proto.row)
    return None


def prototype_picture(
    proto: PrototypeChoice, manifest: Manifest, frames: dict[int, Image.Image] | None, action_name: str, width: int | None = None, scale: float | None = None
) -> Image.Image:
    """The scene (`frames`, from prototype_scene) above the agent's view of the prototype; with `width`, both at most
    that wide, drawn at that size."""
    title = f"{proto.spec.name}  ({action_name}, W' {proto.spec.weight:+g})"
    view = observation_view(agent_input(manifest.env, proto.state), title, list(manifest.env.observation_labels) or None, width, scale)
    if frames is None:
        return view
    scene = scene_picture(frames, width)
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


def _rendered(manifest: Manifest, data: Trajectories, row: int) -> dict[int, Image.Image] | None:
    """The environment's frames MOTION steps around `row` (0: the state itself), or None where the replay diverges
    or rendering needs a package that is missing."""
    from gymnasium.error import DependencyNotInstalled

    try:
        frames = replay_frames(manifest.env, data, row, MOTION)
    except (DependencyNotInstalled, ImportError):
        return None
    return {k: Image.fromarray(f).convert("RGB") for k, f in frames.items()} if frames and 0 in frames else None


def scene_picture(frames: dict[int, Image.Image], width: int | None = None) -> Image.Image:
    """The state's frame (at most `width` wide), above the frames before and after it (one still frame does not show
    which way things move), each labelled with its step offset."""
    scene = frames[0]
    if width is not None and scene.width > width:
        scene = scene.resize((width, max(1, round(scene.height * width / scene.width))), Image.LANCZOS)
    around = [k for k in sorted(frames) if k != 0]
    if not around:
        return scene
    gap, font = 6, ImageFont.load_default(size=LABEL_PX)
    tile = (scene.width - gap * (len(around) - 1)) // len(around)
    height = max(1, round(frames[0].height * tile / frames[0].width))
    caption = wrap_text(ImageDraw.Draw(scene), "steps before (-) and after (+) this state, from its replayed episode", font, scene.width)
    picture = Image.new("RGB", (scene.width, scene.height + height + LINE_PX * (1 + len(caption)) + 12), "white")
    picture.paste(scene, (0, 0))
    draw = ImageDraw.Draw(picture)
    for i, k in enumerate(around):
        x = i * (tile + gap)
        picture.paste(frames[k].resize((tile, height), Image.LANCZOS), (x, scene.height + 4))
        draw.rectangle([x, scene.height + 4, x + tile - 1, scene.height + 3 + height], outline="#bbbbbb")
        draw.text((x, scene.height + height + 6), f"{k:+d}", fill="black", font=font)
    for j, text in enumerate(caption):
        draw.text((0, scene.height + height + 6 + LINE_PX * (j + 1)), text, fill="#666666", font=font)
    return picture


def chart_scale(states: list[np.ndarray]) -> float | None:
    """One scale for the charts of these (agent-input) states: the largest |feature| among them (None: images)."""
    vectors = [np.abs(np.asarray(s, np.float64)).max() for s in states if is_chart(s) and np.size(s)]
    return (float(max(vectors)) or 1.0) if vectors else None


def is_chart(state: np.ndarray) -> bool:
    """Whether the state is drawn as a bar chart (a feature vector) rather than as a picture."""
    return np.ndim(state) == 1 or np.size(state) <= 16


def observation_view(state: np.ndarray, title: str, labels: list[str] | None = None, width: int | None = None, scale: float | None = None) -> Image.Image:
    """The agent's input: a labelled bar chart for a feature vector, the picture itself for image observations, and
    a stack of frames (FrameStackObservation, channel-first stacks) as its frames side by side, oldest first.
    `width`: charts are drawn at it (default CHART_WIDTH), pictures shrunk to it (default: their own size)."""
    if is_chart(state):
        return state_chart(state, title, labels, width or CHART_WIDTH, scale)
    frames = _frames(np.asarray(state, dtype=np.float64))
    low, high = min(float(f.min()) for f in frames), max(float(f.max()) for f in frames)
    pictures = [Image.fromarray(((f - low) / (high - low or 1.0) * 255).astype(np.uint8)).convert("RGB") for f in frames]
    gap = 4 if len(pictures) > 1 else 0
    strip = Image.new("RGB", (sum(p.width for p in pictures) + gap * (len(pictures) - 1), max(p.height for p in pictures)), "white")
    x = 0
    for picture in pictures:
        strip.paste(picture, (x, 0))
        x += picture.width + gap
    factor = max(1, 256 // max(strip.size))
    strip = strip.resize((strip.width * factor, strip.height * factor), Image.NEAREST)
    return strip if width is None or strip.width <= width else strip.resize((width, max(1, round(strip.height * width / strip.width))), Image.LANCZOS)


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


def state_chart(state: np.ndarray, title: str, labels: list[str] | None = None, width: int = CHART_WIDTH, scale: float | None = None) -> Image.Image:
    """A horizontal bar chart of a state vector, one labelled bar per feature, readable without a legend.

    `scale`: the |value| a full bar stands for, shared by every chart of one picture (default: this state's largest);
    a value beyond it is drawn to the edge with an arrow, its number printed as it is.
    """
    values = np.asarray(state, dtype=np.float64).ravel()
    labels = labels or [f"obs[{i}]" for i in range(len(values))]
    readable = len(values) <= 32
    font, title_font = ImageFont.load_default(size=LABEL_PX), ImageFont.load_default(size=LABEL_PX + 2)
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    column = int(0.4 * width)
    lines = [wrap_text(probe, label, font, column - 14, lines=2) if readable else [] for label in labels]
    label_width = max((max(probe.textlength(t, font=font) for t in ls) for ls in lines if ls), default=0.0)
    titles = wrap_text(probe, title, title_font, width - 20, lines=3)
    right, top = int(probe.textlength("+0.000", font=font)) + 14, 12 + LINE_PX * len(titles) + 6
    rows = [LINE_PX * len(ls) + 6 for ls in lines] if readable else [max(4, 700 // len(values))] * len(values)
    left = int(label_width) + 18
    height = top + sum(rows) + 12
    image = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(image)
    for k, text in enumerate(titles):
        draw.text((10, 8 + LINE_PX * k), text, fill="black", font=title_font)
    scale = scale or float(np.max(np.abs(values))) or 1.0
    half = (width - left - right) // 2
    zero = left + half
    draw.line([(zero, top - 4), (zero, height - 8)], fill="#888888")
    y = top
    for label_lines, value, row_h in zip(lines, values, rows):
        end = zero + int(round(half * float(np.clip(value / scale, -1.0, 1.0))))
        draw.rectangle([min(zero, end), y + 2, max(zero, end), y + row_h - 3], fill="#1f77b4" if value >= 0 else "#d62728")
        if abs(value) > scale:  # beyond the picture's scale: an arrow at the edge
            tip = end + (6 if value > 0 else -6)
            draw.polygon([(end, y + 2), (tip, y + row_h // 2), (end, y + row_h - 3)], fill="black")
        for k, text in enumerate(label_lines):
            draw.text((10, y + 3 + LINE_PX * k), text, fill="black", font=font)
        if readable:
            draw.text((width - right + 8, y + 3), f"{value:+.3f}", fill="black", font=font)
        y += row_h
    return image
