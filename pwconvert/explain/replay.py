"""The episode a bundle carries: recorded by `wrap` with the exported graph, shown by viewer.html and replay.mp4.

One greedy episode from the evaluation seed (the first of the evaluation episodes, without exploration), read off
the graph through `pwconvert.runtime` as an app would. Per step the viewer gets the scene (a PNG, at most the
movie's width), the action, a', the similarities, the deciding prototypes, the familiarity and a short feature
vector's values; replay.mp4 gets the same frames that `pwconvert explain --episode` draws.
"""

from __future__ import annotations

import base64
import io
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from PIL import Image

from pwconvert.explain.episode import Episode, Step
from pwconvert.explain.movie import encode_mp4
from pwconvert.explain.pictures import FRAME_WIDTH, episode_frame, max_similarity_of
from pwconvert.manifest import EnvSpec
from pwconvert.runtime import Bundle

REPLAY_STEPS = 300
"""The most steps the bundle's episode keeps: a scene is a few kB, so the viewer stays a few MB; `pwconvert explain
--episode` replays any episode in full."""
DIGITS = 4
"""Decimals kept of each number the viewer shows (it prints two or three)."""
STATE_VALUES = 32
"""A feature-vector observation up to this size is shown as numbers beside the scene (longer ones, and images, are
only pictured)."""


@dataclass
class Recording:
    seed: int
    max_steps: int
    fps: int
    rendered: bool
    """Scenes are the environment's rendered frames (else the agent's view of the observation)."""
    steps: list[dict[str, Any]] = field(default_factory=list)
    scenes: list[str] = field(default_factory=list)
    """One PNG data URI per step."""
    ended: bool = False
    """The environment ended the episode (else it was cut at max_steps)."""
    episode_return: float = 0.0
    movie: bytes = b""
    """replay.mp4: the `explain --episode` frames."""

    def summary(self) -> dict[str, Any]:
        """bundle.json's `replay`: what the viewer and the movie show."""
        return {
            "seed": self.seed,
            "steps": len(self.steps),
            "return": self.episode_return,
            "ended": self.ended,
            "max_steps": self.max_steps,
            "scenes": "rendered frames" if self.rendered else "observations",
            "fps": self.fps,
        }


def record_replay(bundle: Bundle, spec: EnvSpec, seed: int, max_steps: int = REPLAY_STEPS) -> Recording:
    """Play and record one episode, then draw and encode the movie from the recorded scenes (each kept once, as the
    viewer's PNG), so that no list of full frames is held."""
    episode = Episode(bundle, spec, seed, max_steps)
    recording = Recording(seed=seed, max_steps=max_steps, fps=episode.fps, rendered=episode.rendered)
    top = max_similarity_of(bundle.meta["model"]["similarity_eps"])
    scenes, whys = [], []
    for step in episode:
        raw = Image.fromarray(step.scene).convert("RGB")
        # the page enlarges small frames itself (image-rendering: pixelated): they keep their own size
        scenes.append(_png(_scaled(raw, FRAME_WIDTH) if raw.width > FRAME_WIDTH else raw))
        whys.append(step.why)
        recording.steps.append(step_record(step))
        recording.ended = step.last
        recording.episode_return += step.reward
    recording.scenes = ["data:image/png;base64," + base64.b64encode(scene).decode() for scene in scenes]
    frames = (
        episode_frame(np.asarray(_scaled(Image.open(io.BytesIO(scene)), FRAME_WIDTH)), why, index, top)
        for index, (scene, why) in enumerate(zip(scenes, whys))
    )
    movie = io.BytesIO()
    encode_mp4(frames, movie, recording.fps)
    recording.movie = movie.getvalue()
    return recording


def step_record(step: Step) -> dict[str, Any]:
    """One step as the viewer's JSON: action, a', similarities, deciding prototypes, familiarity, reward, and a short
    feature-vector observation itself."""
    why = step.why
    action = why.action if isinstance(why.action, int) else [round(float(a), DIGITS) for a in why.action]
    return {
        "a": action,
        "v": [round(float(v), DIGITS) for v in why.action_values],
        "s": [round(float(s), DIGITS) for s in why.similarities],
        "d": [p.index for p in why.deciding],
        "f": round(float(why.familiarity), DIGITS),
        "u": why.unfamiliar,
        "r": round(step.reward, DIGITS),
        **({"o": [round(float(x), DIGITS) for x in step.obs]} if step.obs.ndim == 1 and step.obs.size <= STATE_VALUES else {}),
    }


def _scaled(scene: Image.Image, width: int) -> Image.Image:
    """The scene at `width`: bilinear when shrinking (a third of Lanczos' cost per frame, sharp enough at this
    scale), nearest when enlarging, so that Atari pixels stay crisp."""
    scene = scene.convert("RGB")
    if scene.width == width:
        return scene
    size = (width, max(1, round(scene.height * width / scene.width)))
    return scene.resize(size, Image.BILINEAR if width < scene.width else Image.NEAREST)


def _png(picture: Image.Image) -> bytes:
    """PNG bytes, compressed fast: flat rendered scenes and white charts shrink well at any level."""
    buffer = io.BytesIO()
    picture.save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()

