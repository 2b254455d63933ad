"""`pwconvert evaluate`: reward of a bundle's ONNX policy in its environment, beside the black box's, and fidelity.

The bundle runs through `pwconvert.runtime` (16 environments per onnxruntime call); with an agent, the black box runs
on the same seeds and labels the states the bundle visits. Everything follows from (bundle, agent, episodes, seed):
the same arguments give the same numbers. The default seed is the one `wrap` evaluates with (far from the data
seeds), so a default evaluation reproduces wrap's figures; so is the default exploration (the `evaluation.epsilon`
the bundle records). With `epsilon` both policies execute the same seeded random actions (pipeline.collect), so their
rewards compare. The result is recorded in the bundle's metrics (re-hashed).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pwconvert.errors import BundleError
from pwconvert.manifest import AgentSpec, EnvSpec
from pwconvert.pipeline.attribution import attribute_rewards
from pwconvert.pipeline.collect import Trajectories, labelled, run_episodes
from pwconvert.pipeline.fidelity import on_policy
from pwconvert.pipeline.package import refresh
from pwconvert.progress import Progress, status
from pwconvert.runtime import Bundle
from pwconvert.runtime.integrity import sha256_file

if TYPE_CHECKING:
    from pwconvert.agents import BlackBox

EVALUATION_FORMAT = 1
NUM_ENVS = 16
RECORDED = "metrics.evaluate in bundle.json (re-hashed), README.md and report.html"
"""What `record` rewrites in the bundle (pwconvert.pipeline.package.refresh), for the line the CLI prints."""


def _rewards(data: Trajectories) -> dict[str, Any]:
    return {**(data.return_stats() or {"mean": float("nan"), "se": float("nan")}), "returns": [float(r) for r in data.episode_returns]}


def evaluate_bundle(
    path: str | Path,
    agent: str | Path | None = None,
    episodes: int = 30,
    seed: int = 1_000_000,
    trust: bool = False,
    vecnormalize: str | Path | None = None,
    record: bool = True,
    show_progress: bool = False,
    epsilon: float | None = None,
    processes: int | None = None,
    attribute: bool = False,
) -> dict[str, Any]:
    """The evaluation (schemas/evaluation.schema.json); with `record`, also stored as the bundle's metrics.evaluate.

    `epsilon` None: the exploration wrap evaluated the bundle with (0 for a bundle that records none). `processes`:
    worker processes stepping the environments (None: every core for pixel observations; the numbers are the same).
    `attribute` (with `agent`, discrete actions): split the reward difference at each episode's first different
    action (pipeline.attribution)."""
    path = Path(path)
    bundle = Bundle.load(path)
    if epsilon is None:
        epsilon = recorded_epsilon(bundle.meta)
    env = EnvSpec.from_json(bundle.meta["env"])
    threshold = bundle.familiarity_threshold

    def policy(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        out = bundle.run(obs)
        return out["action"], {"familiarity": out["familiarity"]}

    if attribute and agent is None:
        raise BundleError(f"{path}: attributing the reward difference replays the black box, so it needs --agent.")
    if attribute and not bundle.action_space.discrete:
        raise BundleError(f"{path}: attributing the reward difference needs discrete actions: this bundle acts in a continuous space, "
                          "where no action is exactly the black box's, so no episode has a first different action. Leave out --attribute.")
    black_box = theirs_policy = None
    if agent is not None:
        with status("loading the agent", show_progress):
            black_box = _black_box(Path(agent), bundle, trust, vecnormalize)
        actions = black_box.action_map(bundle.action_space)

        def theirs_policy(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
            return black_box.act(obs, actions)

        policy = labelled(policy, black_box, actions)
    with Progress("evaluating", total=episodes * (2 if agent else 1), enabled=show_progress) as bar:
        ours = run_episodes(env, policy, seed=seed, episodes=episodes, num_envs=NUM_ENVS, progress=bar, keep_obs=False, epsilon=epsilon, processes=processes)
        result: dict[str, Any] = {
            "pwconvert_evaluation": EVALUATION_FORMAT,
            "bundle": bundle.meta["name"],
            "env": env.id,
            "episodes": episodes,
            "seed": seed,
            "epsilon": float(epsilon),
            "states": len(ours),
            "bundle_reward": _rewards(ours),
            "unfamiliar_rate": float(np.mean(ours.extras["familiarity"] < threshold)) if threshold is not None else None,
        }
        if theirs_policy is not None:
            theirs = run_episodes(env, theirs_policy, seed=seed, episodes=episodes, num_envs=NUM_ENVS, progress=bar, keep_obs=False,
                                  epsilon=epsilon, processes=processes)
            result.update(_against_black_box(Path(agent), bundle, black_box, ours, theirs))
    if attribute:  # after the evaluation's bar: one live display at a time
        with Progress("replaying", total=episodes, enabled=show_progress) as replaying:
            result["reward_attribution"] = attribute_rewards(env, theirs_policy, ours, theirs, replaying)
    if record:
        meta = dict(bundle.meta)
        meta["metrics"] = {**meta["metrics"], "evaluate": result}
        refresh(path, meta)
    return result


def recorded_epsilon(meta: dict[str, Any]) -> float:
    """The exploration of wrap's own evaluation of this bundle (metrics.evaluation.epsilon; 0 when absent)."""
    return float(((meta.get("metrics") or {}).get("evaluation") or {}).get("epsilon", 0.0))


def _black_box(agent: Path, bundle: Bundle, trust: bool, vecnormalize: str | Path | None):
    from pwconvert.agents import check_vecnormalize, load_black_box

    source = bundle.meta["source_agent"]
    check_vecnormalize(source, vecnormalize, bundle.path)
    spec = AgentSpec.from_source(source)
    return load_black_box(agent, spec, bundle.observation_space, trust, vecnormalize, env=EnvSpec.from_json(bundle.meta["env"]))


def _against_black_box(agent: Path, bundle: Bundle, black_box: BlackBox, ours: Trajectories, theirs: Trajectories) -> dict[str, Any]:
    """The black box's file, its reward on the bundle's seeds, the paired difference, and the bundle's fidelity as
    wrap reports it (pipeline.fidelity.on_policy)."""
    digest = sha256_file(agent)
    score = on_policy(bundle.action_space, ours.actions, ours.extras["reference"], ours.extras["reference_outputs"], black_box.q_values,
                      ours.episode, ours.episode_seeds)
    return {
        "agent": {"file": agent.name, "sha256": digest, "is_source": digest == bundle.meta["source_agent"]["sha256"]},
        "black_box_reward": _rewards(theirs),
        "reward_difference": ours.return_difference(theirs),
        "fidelity": {**score, "on": "states the bundle visits"},
    }
