"""The load stage's check: the black box fits the environment, and its split (encoder, head) holds on real states."""

from __future__ import annotations

from pwconvert.agents import BlackBox, check_spaces
from pwconvert.errors import AgentError
from pwconvert.manifest import Manifest
from pwconvert.pipeline.collect import random_policy, run_episodes
from pwconvert.spaces import ActionSpace, ObservationSpace

SPLIT_PROBE_STATES = 256
"""Random-policy states the split graph must reproduce the agent's output on."""


def check_against_env(black_box: BlackBox, manifest: Manifest, observation: ObservationSpace, action_space: ActionSpace) -> float:
    """The agent must fit the environment, and the split must hold on real (random-policy) states."""
    check_spaces(black_box, observation, action_space, manifest.env.id)
    if black_box.output_size != action_space.size:
        raise AgentError(
            f"{black_box.path}: the agent's output ({black_box.split.latent if black_box.head is None else black_box.head.name}) has {black_box.output_size} values but "
            f"{manifest.env.id} has {action_space.size} actions. Check env.id, or name the right layer in agent.head."
        )
    probe = run_episodes(manifest.env, random_policy(action_space, manifest.data.seed), seed=manifest.data.seed + 900_000, steps=SPLIT_PROBE_STATES)
    return black_box.verify_split(probe.obs, manifest.env.id)
