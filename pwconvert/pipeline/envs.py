"""Gymnasium glue: make the manifest's environment and describe its spaces."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from pwconvert.errors import EnvironmentSpecError
from pwconvert.manifest import EnvSpec
from pwconvert.spaces import ActionSpace, ObservationSpace

# Headless rendering for pygame-based environments; harmless where a display exists.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")


WRAPPERS = ("AtariPreprocessing", "FrameStackObservation", "GrayscaleObservation", "ResizeObservation")
"""gymnasium observation wrappers a manifest may declare (env.wrappers), applied in the order given."""
PLUGINS = {"ALE": "ale_py"}
"""Environment namespaces whose ids register when their package is imported."""


def as_tuples(value: Any) -> Any:
    """YAML and JSON lists as tuples, nested too (dict values kept as dicts): gymnasium checks `isinstance(shape, tuple)`
    (ResizeObservation's shape, AtariPreprocessing's screen_size), and a tuple works wherever a list did."""
    if isinstance(value, list | tuple):
        return tuple(as_tuples(v) for v in value)
    if isinstance(value, dict):
        return {k: as_tuples(v) for k, v in value.items()}
    return value


def make_env(spec: EnvSpec, render: bool = False) -> Any:
    """`gymnasium.make(id, **kwargs)` and the declared wrappers, with `render_mode="rgb_array"` when frames are wanted."""
    import gymnasium as gym

    kwargs = as_tuples(dict(spec.kwargs))
    if render:
        kwargs["render_mode"] = "rgb_array"
    namespace = spec.id.split("/")[0] if "/" in spec.id else None
    if namespace in PLUGINS:
        try:
            gym.register_envs(__import__(PLUGINS[namespace]))
        except ImportError as exc:
            raise EnvironmentSpecError(f"env.id '{spec.id}' needs the package {PLUGINS[namespace]}: pip install {PLUGINS[namespace].replace('_', '-')}.") from exc
    try:
        env = gym.make(spec.id, **kwargs)
        for name, options in spec.wrappers:
            env = getattr(gym.wrappers, name)(env, **as_tuples(dict(options)))
        if spec.stack is not None:  # env.stack: after the wrappers; env.preprocess runs in the graph (pwconvert/manifest/preprocess.py)
            env = gym.wrappers.FrameStackObservation(env, spec.stack.frames, padding_type=spec.stack.padding)
        return env
    except gym.error.Error as exc:
        raise EnvironmentSpecError(
            f"env.id '{spec.id}': gymnasium cannot make this environment ({exc}). Check the id "
            "(`python -c \"import gymnasium; print(list(gymnasium.registry))\"`) and install its extra, "
            "for example `pip install 'gymnasium[box2d]'`."
        ) from exc
    except TypeError as exc:
        raise EnvironmentSpecError(f"env.kwargs or env.wrappers for '{spec.id}' are not accepted: {exc}. Fix or remove them.") from exc
    except (ValueError, gym.error.DependencyNotInstalled) as exc:
        raise EnvironmentSpecError(f"env.wrappers for '{spec.id}' cannot be applied: {exc}.") from exc
    except ImportError as exc:
        raise EnvironmentSpecError(f"env.id '{spec.id}' needs a package that is not installed: {exc}.") from exc


def can_render(env: Any) -> bool:
    """Whether the environment offers `rgb_array` frames (used for prototype images)."""
    return "rgb_array" in (env.metadata.get("render_modes") or [])


def spaces_of(env: Any, spec: EnvSpec) -> tuple[ObservationSpace, ActionSpace]:
    """The env's spaces in pwconvert's terms; unsupported spaces get an error saying what is supported."""
    from gymnasium import spaces

    obs, act = env.observation_space, env.action_space
    if not isinstance(obs, spaces.Box):
        raise EnvironmentSpecError(
            f"env '{spec.id}' has a {type(obs).__name__} observation space; pwconvert supports Box observations. "
            "Wrap the environment (for example gymnasium.wrappers.FlattenObservation) and register it under a new id."
        )
    observation = ObservationSpace(tuple(obs.shape), obs.low.astype(np.float32), obs.high.astype(np.float32), obs.dtype.name)
    if isinstance(act, spaces.Discrete):
        return observation, ActionSpace("discrete", int(act.n), start=int(act.start))
    if isinstance(act, spaces.Box) and len(act.shape) == 1:
        return observation, ActionSpace("box", int(act.shape[0]), low=act.low.astype(np.float32), high=act.high.astype(np.float32))
    raise EnvironmentSpecError(
        f"env '{spec.id}' has action space {act}; pwconvert supports Discrete and 1-D Box action spaces."
    )
