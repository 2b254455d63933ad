"""`pwconvert inspect`: what pwconvert sees in a checkpoint, to help a user write the manifest."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pwconvert.agents import load_black_box
from pwconvert.agents.blackbox import layer_list
from pwconvert.envs import make_env, spaces_of
from pwconvert.manifest import AgentSpec, EnvSpec
from pwconvert.rollout import random_policy, run_episodes

PROBE_STATES = 256


def inspect_agent(path: Path, env_id: str | None = None, head: str | None = None, trust: bool = False) -> dict[str, Any]:
    """Format, linear layers, detected head, latent size and spaces; the split is checked on states.

    With `env_id` the states are real (a random policy in the environment) and the spaces are the env's;
    without it the input is assumed to be a vector as wide as the first layer and checked on random inputs.
    """
    if env_id is not None:
        spec = EnvSpec(env_id)
        env = make_env(spec)
        observation, action_space = spaces_of(env, spec)
        env.close()
        black_box = load_black_box(path, AgentSpec(head=head), observation, trust)
        states = run_episodes(spec, random_policy(action_space, 0), seed=0, steps=PROBE_STATES).obs
        where = f"random-policy states of {env_id}"
        info_spaces = {"observation shape": observation.shape, "action space": action_space.to_json()}
    else:
        black_box = load_black_box(path, AgentSpec(head=head), None, trust)
        shape = (int(black_box.layers[0].weight.shape[1]),)
        states = np.random.default_rng(0).normal(size=(PROBE_STATES, *shape)).astype(np.float32)
        where = "random inputs (give --env to check on real states)"
        info_spaces = {"observation shape": f"{shape} (from the first layer)", "outputs": black_box.output_size}
    diff = black_box.verify_split(states, where)
    return {
        "format": black_box.format,
        "sha256": black_box.sha256,
        "linear layers": layer_list(black_box.layers),
        "head (final linear layer)": f"{black_box.head.name} ({black_box.head.shape})",
        "latent size": black_box.latent_size,
        **info_spaces,
        "split check": f"head(f_enc(s)) reproduces the agent on {len(states)} {where} (max |diff| {diff:.2g})",
    }
