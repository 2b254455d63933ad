"""`pwconvert inspect`: what pwconvert sees in a checkpoint, to help a user write the manifest."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pwconvert.agents import load_black_box
from pwconvert.agents.blackbox import layer_list
from pwconvert.envs import make_env, spaces_of
from pwconvert.manifest import AgentSpec, EnvSpec
from pwconvert.rollout import random_policy, run_episodes

PROBE_STATES = 256


def inspect_agent(path: Path, env_id: str, head: str | None = None, trust: bool = False) -> dict[str, Any]:
    """Format, linear layers, detected head, latent size and spaces; the split is checked on real states."""
    spec = EnvSpec(env_id)
    env = make_env(spec)
    observation, action_space = spaces_of(env, spec)
    env.close()
    black_box = load_black_box(path, AgentSpec(head=head), observation, trust)
    probe = run_episodes(spec, random_policy(action_space, 0), seed=0, steps=PROBE_STATES)
    diff = black_box.verify_split(probe.obs, env_id)
    return {
        "format": black_box.format,
        "sha256": black_box.sha256,
        "linear layers": layer_list(black_box.layers),
        "head (final linear layer)": f"{black_box.head.name} ({black_box.head.shape})",
        "latent size": black_box.latent_size,
        "observation shape": observation.shape,
        "action space": action_space.to_json(),
        "split check": f"head(f_enc(s)) reproduces the agent on {len(probe)} random-policy states (max |diff| {diff:.2g})",
    }
