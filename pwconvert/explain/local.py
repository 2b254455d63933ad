"""`pwconvert explain`: why a bundle acts as it does on one state, or over a whole episode, as a picture.

Both read the decision off the exported graph through `pwconvert.runtime` (the same numbers an app gets).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pwconvert.errors import BundleError
from pwconvert.explain.pictures import episode_frame, explanation_picture, max_similarity_of
from pwconvert.explain.views import agent_input, chart_scale, observation_view
from pwconvert.manifest import EnvSpec
from pwconvert.runtime import Bundle, Explanation


def load_observation(path: Path, bundle: Bundle) -> np.ndarray:
    """One observation saved with numpy.save, checked against the bundle's input (shape, dtype, values) and returned
    as the graph takes it: a pixel bundle's uint8 frame stays uint8, a feature vector becomes float32."""
    if not path.is_file():
        raise BundleError(f"{path}: observation file not found. Save one observation with numpy.save(path, obs).")
    try:
        obs = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise BundleError(f"{path}: not a .npy array ({exc}). Save the observation with numpy.save.") from exc
    shape = bundle.observation_space.shape
    if obs.shape == (1, *shape):
        obs = obs[0]
    if obs.shape != shape:
        raise BundleError(f"{path}: has shape {obs.shape}; the bundle takes one observation of shape {shape}.")
    try:
        batch, _ = bundle.batch(obs)
    except ValueError as exc:
        raise BundleError(f"{path}: {exc}.") from exc
    return batch[0]


def explain_state(bundle_path: Path, obs_path: Path, out: Path) -> Explanation:
    """Explain one saved observation and write the picture to `out` (PNG)."""
    bundle = Bundle.load(bundle_path)
    obs = load_observation(obs_path, bundle)
    why = bundle.explain(obs)
    labels = bundle.meta["env"].get("observation_labels") or None
    env = EnvSpec.from_json(bundle.meta["env"])
    scale = chart_scale([agent_input(env, np.load(p.state, allow_pickle=False)) for p in why.prototypes])  # the prototypes' charts' scale
    view = observation_view(agent_input(env, obs), f"the state ({obs_path.name})", labels, scale=scale)
    out.parent.mkdir(parents=True, exist_ok=True)
    explanation_picture(why, view, max_similarity_of(bundle.meta["model"]["similarity_eps"])).save(out, format="PNG")
    return why


@dataclass
class Replay:
    path: Path
    steps: int
    episode_return: float
    unfamiliar_rate: float | None


def replay_episode(bundle_path: Path, out: Path, seed: int = 0, max_steps: int | None = None, show_progress: bool = False) -> Replay:
    """Run the bundle for one episode in its environment and write a movie (MP4 or GIF, by `out`'s suffix), one
    frame per step: the scene, the action and the similarity bars.

    With `show_progress`, a bar counts the steps (up to `max_steps` or the environment's time limit) and then the
    frames encoded.
    """
    from pwconvert.explain.episode import Episode
    from pwconvert.explain.movie import movie_format, write_movie
    from pwconvert.progress import Progress

    kind = movie_format(out)
    bundle = Bundle.load(bundle_path)
    episode = Episode(bundle, EnvSpec.from_json(bundle.meta["env"]), seed, max_steps)
    top = max_similarity_of(bundle.meta["model"]["similarity_eps"])
    frames, flags, total = [], [], 0.0
    with Progress("episode", total=episode.limit, enabled=show_progress) as bar:
        for step in episode:
            frames.append(episode_frame(step.scene, step.why, step.index, top))
            flags.append(bool(step.why.unfamiliar))
            total += step.reward
            bar.advance(1, status=f"return {total:.2f}")
        bar.finish()
    with Progress(f"writing {kind[1:].upper()}", total=len(frames), enabled=show_progress) as bar:
        write_movie(frames, out, episode.fps, lambda: bar.advance(1))
    rate = float(np.mean(flags)) if bundle.familiarity_threshold is not None else None
    return Replay(out, len(frames), total, rate)
