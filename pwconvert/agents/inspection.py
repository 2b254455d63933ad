"""`pwconvert inspect`: what pwconvert sees in a checkpoint, to help a user write the manifest."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from pwconvert.agents import load_or_suggest
from pwconvert.agents.blackbox import candidate_list, layer_list
from pwconvert.manifest import AgentSpec, EnvSpec, load_manifest
from pwconvert.pipeline.collect import random_policy, run_episodes
from pwconvert.pipeline.envs import make_env, spaces_of
from pwconvert.spaces import ObservationSpace

PROBE_STATES = 256


def inspect_agent(
    path: Path, env_id: str | None = None, head: str | None = None, trust: bool = False, factory: str | None = None, latent: str | None = None,
    manifest: Path | None = None, output: int | None = None, vecnormalize: Path | None = None,
) -> dict[str, Any]:
    """Format, linear layers, latent candidates, the split, latent size and spaces; the split is checked on states.

    With `env_id` the states are real (a random policy in the environment) and the spaces are the env's;
    without it they are drawn inside the observation space the checkpoint declares (or its input shape).
    An agent whose output is not a final linear layer is shown split at the suggested agent.latent. With `manifest`
    the agent keys (format, head, latent, output, factory and its kwargs, batchnorm) and the environment come from
    it (the options given here take precedence). An agent with BatchNorm layers is also run with the other
    BatchNorm mode (running or per-state statistics): with an environment, how often the two choose the same action.
    """
    spec = AgentSpec(head=head, factory=factory, base_dir=Path.cwd(), latent=latent, output=output)
    env_spec = EnvSpec(env_id) if env_id is not None else None
    if manifest is not None:
        read = load_manifest(manifest)
        spec = replace(read.agent, **{k: v for k, v in (("head", head), ("factory", factory), ("latent", latent), ("output", output)) if v is not None})
        env_spec = read.env if env_id is None or env_id == read.env.id else EnvSpec(env_id)
        env_id = env_spec.id
    observation = None
    if env_spec is not None:
        env = make_env(env_spec)
        observation, action_space = spaces_of(env, env_spec)
        env.close()
    black_box, suggested = load_or_suggest(path, spec, observation, trust, env=env_spec, vecnormalize=vecnormalize)
    shown = f"{{output: {suggested['output']}}}" if isinstance(suggested, dict) else suggested
    note = f"no final linear layer; shown split at the suggested agent.latent: {shown} (put it in the manifest)" if suggested else None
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
    batchnorm = {}
    if black_box.other_batchnorm is not None and env_id is not None:
        agreement = black_box.batchnorm_agreement(states, black_box.action_map(action_space))
        batchnorm["batchnorm modes agree"] = (
            f"running and per-state statistics choose the same action on {100 * agreement:.1f}% of {len(states)} {where}"
            + ("" if agreement >= 0.97 else ": set agent.batchnorm to the mode the agent was run in (per_state if it was left in train mode)")
        )
    elif "batchnorm layers" in black_box.details and black_box.other_batchnorm is None:
        batchnorm["batchnorm modes agree"] = "per-state statistics are not possible for this agent (BatchNorm on (batch, features) inputs)"
    elif black_box.other_batchnorm is not None:
        batchnorm["batchnorm modes agree"] = "give --env to compare running and per-state statistics on real states"
    return {
        "format": black_box.format,
        "sha256": black_box.sha256,
        **black_box.details,
        "linear layers": layer_list(black_box.layers),
        "head (final linear layer)": f"{black_box.head.name} ({black_box.head.shape})" if black_box.head is not None else "none: split at agent.latent",
        "latent candidates (agent.latent)": candidate_list(black_box.split.candidates),
        "split": note or (_latent_text(black_box.split.latent) if black_box.head is None else f"z = input of the final linear layer '{black_box.head.name}' ({black_box.head.shape})"),
        "latent size": black_box.latent_size,
        **spaces,
        "split check": f"the split graph reproduces the agent on {len(states)} {where} (max |diff| {diff:.2g})",
        **batchnorm,
    }


def _latent_text(latent: str) -> str:
    """`z = output of 'features' (agent.latent)`; a tuple element or a named head's input as they are described."""
    if latent.startswith(("output ", "input of ")):
        return f"z = {latent} (agent.{'head' if latent.startswith('input of ') else 'latent'})"
    return f"z = output of '{latent}' (agent.latent)"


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
