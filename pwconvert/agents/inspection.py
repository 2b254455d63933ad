"""`pwconvert inspect`: what pwconvert sees in a checkpoint, to help a user write the manifest."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pwconvert.agents import load_or_suggest
from pwconvert.agents.blackbox import candidate_list, layer_list
from pwconvert.manifest import AgentSpec, EnvSpec
from pwconvert.pipeline.collect import random_policy, run_episodes
from pwconvert.pipeline.envs import make_env, spaces_of
from pwconvert.spaces import ObservationSpace

PROBE_STATES = 256


def inspect_agent(
    path: Path, env_id: str | None = None, head: str | None = None, trust: bool = False, factory: str | None = None, latent: str | None = None
) -> dict[str, Any]:
    """Format, linear layers, latent candidates, the split, latent size and spaces; the split is checked on states.

    With `env_id` the states are real (a random policy in the environment) and the spaces are the env's;
    without it they are drawn inside the observation space the checkpoint declares (or its input shape).
    An agent whose output is not a final linear layer is shown split at the suggested agent.latent.
    """
    spec = AgentSpec(head=head, factory=factory, base_dir=Path.cwd(), latent=latent)
    observation = None
    if env_id is not None:
        env_spec = EnvSpec(env_id)
        env = make_env(env_spec)
        observation, action_space = spaces_of(env, env_spec)
        env.close()
    black_box, suggested = load_or_suggest(path, spec, observation, trust)
    note = f"no final linear layer; shown split at the suggested agent.latent: {suggested} (put it in the manifest)" if suggested else None
    if env_id is not None:
        states = run_episodes(env_spec, random_policy(action_space, 0), seed=0, steps=PROBE_STATES).obs
        where = f"random-policy states of {env_id}"
        spaces = {"observation space": _describe(observation), "action space": action_space.to_json()}
    else:
        declared = black_box.observation_space
        shape = declared.shape if declared is not None else tuple(d.dim_value for d in black_box.encoder.graph.input[0].type.tensor_type.shape.dim[1:])
        states = _draw(declared, shape)
        where = "states drawn inside the declared observation space" if declared is not None else "random inputs (give --env to check on real states)"
        spaces = {
            "observation space": _describe(declared) if declared is not None else f"{shape} (the graph's input)",
            "action space": black_box.action_space.to_json() if black_box.action_space is not None else f"{black_box.output_size} outputs (give --env for the space)",
        }
    diff = black_box.verify_split(states, where)
    return {
        "format": black_box.format,
        "sha256": black_box.sha256,
        **black_box.details,
        "linear layers": layer_list(black_box.layers),
        "head (final linear layer)": f"{black_box.head.name} ({black_box.head.shape})" if black_box.head is not None else "none: split at agent.latent",
        "latent candidates (agent.latent)": candidate_list(black_box.split.candidates),
        "split": note or (f"z = output of '{black_box.split.latent}' (agent.latent)" if black_box.head is None else f"z = input of the final linear layer '{black_box.head.name}' ({black_box.head.shape})"),
        "latent size": black_box.latent_size,
        **spaces,
        "split check": f"the split graph reproduces the agent on {len(states)} {where} (max |diff| {diff:.2g})",
    }


def _describe(space: ObservationSpace) -> str:
    return f"{space.shape} {space.dtype}"


def _draw(space: ObservationSpace | None, shape: tuple[int, ...]) -> np.ndarray:
    """Uniform inside finite bounds, standard normal along unbounded sides."""
    rng = np.random.default_rng(0)
    normal = rng.normal(size=(PROBE_STATES, *shape)).astype(np.float32)
    if space is None:
        return normal
    bounded = np.isfinite(space.low) & np.isfinite(space.high)
    uniform = rng.uniform(np.where(bounded, space.low, 0), np.where(bounded, space.high, 1), (PROBE_STATES, *shape)).astype(np.float32)
    return np.where(bounded, uniform, normal)
