"""The load stage's check: the black box fits the environment, and its split (encoder, head) holds on real states."""

from __future__ import annotations

import sys

import numpy as np

from pwconvert.agents import BlackBox, check_spaces
from pwconvert.errors import AgentError
from pwconvert.manifest import Manifest
from pwconvert.pipeline.actions import ActionMap
from pwconvert.pipeline.collect import Trajectories, random_policy, run_episodes
from pwconvert.spaces import ActionSpace, ObservationSpace

SPLIT_PROBE_STATES = 256
"""Random-policy states the split graph must reproduce the agent's output on."""
BATCHNORM_STATES = 512
"""Collected states (evenly spread) on which running and per-state BatchNorm statistics are compared."""
BATCHNORM_DISAGREEMENT = 0.03
"""Warn when the two BatchNorm modes choose different actions on more than this share of those states."""


def batchnorm_warnings(black_box: BlackBox, manifest: Manifest, data: Trajectories, actions: ActionMap, say: bool = True) -> list[str]:
    """Compare the agent's actions with running and with per-state BatchNorm statistics on collected states.

    The result is kept in `black_box.batchnorm_check` (bundle.json's source_agent.batchnorm); when the modes disagree
    on more than BATCHNORM_DISAGREEMENT of the states and the manifest did not choose agent.batchnorm, one warning
    line goes to stderr (when `say`) and is returned.
    """
    if black_box.other_batchnorm is None or len(data) == 0:
        return []
    rows = np.unique(np.linspace(0, len(data) - 1, min(len(data), BATCHNORM_STATES)).astype(int))
    agreement = black_box.batchnorm_agreement(data.obs[rows], actions)
    mode = manifest.agent.batchnorm or "running"
    black_box.batchnorm_check = {
        "mode": mode, "chosen_in_manifest": manifest.agent.batchnorm is not None, "layers": black_box.details.get("batchnorm layers", ""),
        "agreement": agreement, "states": int(len(rows)),
    }
    if agreement is None or manifest.agent.batchnorm is not None or 1.0 - agreement <= BATCHNORM_DISAGREEMENT:
        return []
    warning = (
        f"the agent has BatchNorm layers ({black_box.details.get('batchnorm layers')}), and running statistics (eval "
        f"mode, used here) and per-state statistics (train mode at batch size 1) choose the same action on only "
        f"{100 * agreement:.1f}% of {len(rows)} collected states; if the agent was run in train mode, set "
        "agent.batchnorm: per_state, else set agent.batchnorm: running to say so"
    )
    if say:
        sys.stderr.write(f"pwconvert: warning: {warning}\n")
        sys.stderr.flush()
    return [warning]


def check_against_env(black_box: BlackBox, manifest: Manifest, observation: ObservationSpace, action_space: ActionSpace, states: np.ndarray | None = None) -> float:
    """The agent must fit the environment, and the split must hold on real states: random-policy ones, or `states`
    (a stored dataset's, where the environment cannot be run)."""
    check_spaces(black_box, observation, action_space, manifest.env.id)
    if black_box.output_size != action_space.size:
        raise AgentError(
            f"{black_box.path}: the agent's output ({black_box.split.latent if black_box.head is None else black_box.head.name}) has {black_box.output_size} values but "
            f"{manifest.env.id} has {action_space.size} actions. Check env.id, or name the right layer in agent.head."
        )
    if states is None:
        states = run_episodes(manifest.env, random_policy(action_space, manifest.data.seed), seed=manifest.data.seed + 900_000, steps=SPLIT_PROBE_STATES).obs
    return black_box.verify_split(states, manifest.env.id)
