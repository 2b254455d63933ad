"""`pwconvert wrap`: black box + manifest -> a validated `NAME.pwnet/` bundle.

load -> check the split on real states -> collect -> select prototypes -> train heads on cached latents ->
export one ONNX graph and compare it with torch -> score it in the environment -> write, validate, move
into place. Nothing is written under the output directory unless every step succeeds.
"""

from __future__ import annotations

import contextlib
import math
import resource
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pwconvert import BUNDLE_FORMAT_VERSION, __version__
from pwconvert.actions import ActionMap
from pwconvert.agents import BlackBox, check_spaces, load_black_box
from pwconvert.bundle import MODEL, MODEL_CARD, REPORT, SHEET, BundleContents, check_output, slug, write_bundle
from pwconvert.envs import can_render, make_env, spaces_of
from pwconvert.errors import AgentError, ValidationFailed
from pwconvert.export import (
    EXPORT_ATOL,
    EXPORT_RTOL,
    ExportCheck,
    LatentProbe,
    check_export,
    export_policy,
    torch_outputs,
)
from pwconvert.manifest import Manifest, load_manifest
from pwconvert.model import ExportedPolicy
from pwconvert.modelcard import render_model_card
from pwconvert.pictures import prototype_sheet
from pwconvert.progress import Progress
from pwconvert.report import render_report
from pwconvert.prototypes import (
    Prototype,
    check_manifest,
    prototype_image,
    select_prototypes,
)
from pwconvert.rollout import Trajectories, labelled, random_policy, run_episodes
from pwconvert.runtime import familiarity_scores, input_dtype, make_session, tune_session_options
from pwconvert.spaces import ActionSpace, ObservationSpace
from pwconvert.torch_onnx import OPSET
from pwconvert.dagger import DaggerResult, dagger
from pwconvert.fidelity import on_policy
from pwconvert.train import Splits, TrainResult, split_rows, train_pwnet
from pwconvert.validate import Report, validate_bundle

SPLIT_PROBE_STATES = 256
CHECK_STATES = 3000
"""Held-out states the exported graph is compared with torch on (evenly spread over the held-out episodes)."""
CALIBRATION_STATES = 5000
"""Held-out states the familiarity threshold is calibrated on."""
FAMILIARITY_TARGET = 0.05
"""Share of in-distribution states that may be flagged unfamiliar."""
FAMILIARITY_QUANTILE = 0.025
"""The threshold's quantile on the calibration states: under the target, since new episodes vary more."""
TEST_VECTOR_STATES = 64


@dataclass
class WrapResult:
    bundle: Path
    metric: str
    fidelity: dict[str, float]
    evaluation: dict[str, Any] | None
    export: ExportCheck
    validation: Report
    timings: dict[str, float] = field(default_factory=dict)
    """Wall seconds per stage."""
    peak_rss_mb: dict[str, float] = field(default_factory=dict)
    """The process's peak resident memory when each stage ended (monotone: a peak so far)."""
    dagger: list[dict[str, Any]] = field(default_factory=list)
    """On-policy fidelity of the first fit and of each DAgger round's wrapper."""


class _Stages:
    """Wall time and peak memory per stage, for the final table."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.peak_rss_mb: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        started = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - started
            self.peak_rss_mb[name] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


@dataclass
class _Run:
    """What the stages have produced so far; the bundle is built from it."""

    manifest: Manifest
    observation: ObservationSpace
    actions: ActionMap
    black_box: BlackBox
    split_diff: float
    data: Trajectories
    splits: Splits
    prototypes: list[Prototype]
    weights: np.ndarray  # W' (M, P)
    first: TrainResult
    """The first fit, on the black box's own episodes."""
    rounds: DaggerResult
    trained: TrainResult
    """The wrapper kept: the most faithful on its own trajectories."""
    policy: ExportedPolicy
    probe: LatentProbe
    export_check: ExportCheck
    evaluation: dict[str, Any] | None
    session_options: dict[str, Any]
    latencies: dict[str, float]
    familiarity: dict[str, Any]


def wrap(
    agent: str | Path,
    manifest_path: str | Path,
    out_dir: str | Path = "out",
    seed: int | None = None,
    trust: bool = False,
    show_progress: bool = False,
    vecnormalize: str | Path | None = None,
    force: bool = False,
) -> WrapResult:
    """Run the whole conversion; raise a PWConvertError (and write nothing) if any step fails.

    An existing bundle at the output path is replaced only with `force`, and only by a complete, validated one.
    """
    stage = _Stages()
    manifest = load_manifest(manifest_path)
    if seed is not None:
        manifest = manifest.with_seed(seed)
    check_output(Path(out_dir), manifest.name, force)
    env = make_env(manifest.env)
    observation, action_space = spaces_of(env, manifest.env)
    renders = can_render(env)
    env.close()
    check_manifest(manifest, observation, action_space)

    with stage("load"):
        black_box = load_black_box(agent, manifest.agent, observation, trust, vecnormalize)
        split_diff = check_against_env(black_box, manifest, observation, action_space)
    actions = black_box.action_map(action_space)

    with stage("collect"):
        data = collect(black_box, manifest, actions, show_progress)
    splits = split_rows(data.episode, manifest.training.holdout, manifest.training.validation, manifest.training.seed)

    with stage("select"):
        prototypes = select_prototypes(manifest, data, splits.train, action_space, observation)
        prototype_latents = black_box.latents(np.stack([p.state for p in prototypes]))
    weights = np.zeros((action_space.size, len(prototypes)), np.float32)  # W' (M, P)
    for j, proto in enumerate(prototypes):
        weights[proto.action, j] = proto.spec.weight
    activations = () if action_space.discrete else tuple(a.activation or "identity" for a in manifest.actions)

    latents, targets = data.extras["latents"], actions.normalized(data.actions)
    with stage("train"):
        first = train_pwnet(prototype_latents, weights, activations, latents, targets, splits, manifest.training, actions, show_progress)
    with stage("dagger"):
        rounds = dagger(first, prototype_latents, weights, activations, latents, targets, splits, manifest, black_box, actions, show_progress)
    trained = rounds.trained
    policy = ExportedPolicy(trained.model, actions).eval()

    with stage("export"):
        model = export_policy(black_box, policy, _graph_metadata(manifest, prototypes, action_space, observation.shape), uint8_input=observation.dtype == "uint8")
        probe = LatentProbe(model)
        export_check = check_export(probe, black_box, policy, data.obs[_spread(splits.test, CHECK_STATES)])
        session_options, latencies = tune_session_options(model.SerializeToString(), observation.shape)
        familiarity = _calibrate_familiarity(probe, data, splits)

    evaluation = None
    if manifest.evaluation.episodes > 0:
        with stage("evaluate"):
            evaluation = _evaluate(model, black_box, manifest, actions, familiarity["threshold"], show_progress)

    run = _Run(
        manifest, observation, actions, black_box, split_diff, data, splits, prototypes, weights, first, rounds, trained, policy, probe,
        export_check, evaluation, session_options, latencies, familiarity,
    )
    with stage("bundle"):
        meta = _bundle_meta(run)
        images = {
            entry["image"]: prototype_image(proto, manifest, data, renders, manifest.actions[proto.action].name)
            for entry, proto in zip(meta["prototypes"], prototypes)
        }
        images[SHEET] = prototype_sheet(
            f"{manifest.name}: the prototypes behind each action",
            [a.name for a in manifest.actions],
            [(proto.action, proto.spec.name, proto.spec.weight, images[entry["image"]]) for entry, proto in zip(meta["prototypes"], prototypes)],
        )
        contents = BundleContents(
            name=manifest.name,
            meta=meta,
            model=model,
            weights=_weights(run),
            weights_metadata={"format": f"pwconvert-pwnet-{BUNDLE_FORMAT_VERSION}", "similarity_eps": repr(manifest.training.eps)},
            test_vectors=_test_vectors(run),
            images=images,
            arrays={entry["state"]: proto.state for entry, proto in zip(meta["prototypes"], prototypes)},
            documents={MODEL_CARD: render_model_card, REPORT: lambda final: render_report(final, images, SHEET)},
        )
        reports: list[Report] = []

        def gate(staging: Path) -> None:
            with stage("validate"):
                reports.append(validate_bundle(staging))
            if not reports[-1].passed:
                raise ValidationFailed("the bundle pwconvert built fails its own validation, so it was not written:\n" + reports[-1].text())

        final = write_bundle(Path(out_dir), contents, check=gate, force=force)
    stage.seconds["bundle"] -= stage.seconds.get("validate", 0.0)
    reports[-1].path = final
    return WrapResult(final, trained.metric, trained.fidelity, evaluation, export_check, reports[-1], stage.seconds, stage.peak_rss_mb, rounds.rounds)


def _spread(rows: np.ndarray, limit: int) -> np.ndarray:
    """At most `limit` of `rows`, evenly spread (pixel states are costly to push through the graph by thousands)."""
    return rows if len(rows) <= limit else rows[np.linspace(0, len(rows) - 1, limit).astype(int)]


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


def collect(black_box: BlackBox, manifest: Manifest, actions: ActionMap, show_progress: bool) -> Trajectories:
    spec = manifest.data
    total = spec.episodes if spec.episodes is not None else spec.steps
    with Progress("collecting", total=total, enabled=show_progress) as bar:
        return run_episodes(
            manifest.env, lambda obs: black_box.act(obs, actions), seed=spec.seed,
            episodes=spec.episodes, steps=spec.steps, num_envs=spec.num_envs, progress=bar,
        )


def _calibrate_familiarity(probe: LatentProbe, data: Trajectories, splits: Splits) -> dict[str, Any]:
    """The familiarity threshold: a low quantile of the scores of the held-out states the black box visited.

    All held-out episodes (validation and test) calibrate it, at a quantile a little under the target rate so that
    new in-distribution episodes stay within the target; `wrap`'s evaluation measures that rate on fresh seeds.
    """
    rows = _spread(np.concatenate([splits.val, splits.test]), CALIBRATION_STATES)
    scores = familiarity_scores(probe.run(data.obs[rows])[1]["similarities"])
    return {
        "score": "mean similarity to the prototypes",
        "threshold": float(np.quantile(scores, FAMILIARITY_QUANTILE)),
        "target_rate": FAMILIARITY_TARGET,
        "calibration_quantile": FAMILIARITY_QUANTILE,
        "calibration_states": int(len(rows)),
        "calibration_episodes": int(len(np.unique(data.episode[rows]))),
    }


def _evaluate(model: Any, black_box: BlackBox, manifest: Manifest, actions: ActionMap, threshold: float, show_progress: bool) -> dict[str, Any]:
    """Reward of the exported graph and of the black box on the same fresh seeds; fidelity and familiarity where the graph goes."""
    session = make_session(model.SerializeToString())
    feed = input_dtype(session)
    spec = manifest.evaluation

    def ours_policy(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        action, sims = session.run(["action", "similarities"], {"obs": obs.astype(feed, copy=False)})
        return action, {"familiarity": familiarity_scores(sims)}

    with Progress("evaluating", total=2 * spec.episodes, enabled=show_progress) as bar:
        ours = run_episodes(manifest.env, labelled(ours_policy, black_box, actions), seed=spec.seed, episodes=spec.episodes,
                            num_envs=manifest.data.num_envs, progress=bar, keep_obs=False)
        theirs = run_episodes(manifest.env, lambda obs: black_box.act(obs, actions), seed=spec.seed, episodes=spec.episodes,
                              num_envs=manifest.data.num_envs, progress=bar, keep_obs=False)
    return {
        "episodes": spec.episodes,
        "seed": spec.seed,
        "pwnet": ours.return_stats(),
        "black_box": theirs.return_stats(),
        "fidelity_on_visited": actions.space.fidelity(ours.actions, ours.extras["reference"]),
        "on_policy": on_policy(actions.space, ours.actions, ours.extras["reference"], ours.extras["reference_outputs"], black_box.q_values),
        "visited_states": len(ours),
        "unfamiliar_rate": float(np.mean(ours.extras["familiarity"] < threshold)),
    }


def _graph_metadata(manifest: Manifest, prototypes: list[Prototype], action_space: ActionSpace, obs_shape: tuple[int, ...]) -> dict[str, Any]:
    return {
        "env_id": manifest.env.id,
        "observation_shape": list(obs_shape),
        "action_space": action_space.to_json(),
        "action_names": [a.name for a in manifest.actions],
        "prototype_names": [p.spec.name for p in prototypes],
        "prototype_actions": [p.action for p in prototypes],
        "prototype_weights": [p.spec.weight for p in prototypes],
        "similarity_eps": repr(manifest.training.eps),
    }


def _weights(run: _Run) -> dict[str, np.ndarray]:
    """Head weights, cached latent prototypes and W', re-loadable for fine-tuning."""
    model = run.trained.model
    tensors = {f"heads.{k}": v.detach().numpy() for k, v in model.heads.state_dict().items()}
    tensors["prototypes"] = model.cached_prototypes.numpy()  # (P, D) p_ij
    tensors["prototype_latents"] = model.prototype_latents.numpy()  # (P, L) f_enc(s_p)
    tensors["weights"] = run.weights  # (M, P) W'
    return tensors


def _test_vectors(run: _Run) -> dict[str, np.ndarray]:
    """Held-out states and the prototype states, with the torch wrapper's outputs on them."""
    test = run.splits.test
    picks = test[np.linspace(0, len(test) - 1, min(TEST_VECTOR_STATES, len(test))).astype(int)]
    obs = np.concatenate([run.data.obs[picks], np.stack([p.state for p in run.prototypes]).astype(run.data.obs.dtype)])
    z, _ = run.probe.run(obs)
    return {
        "obs": obs, "latents": z, **torch_outputs(run.policy, z), "prototype_rows": np.arange(len(picks), len(obs)),
        "prototypes": run.trained.model.cached_prototypes.numpy(),  # for the float32-aware tolerance of validate
    }


def _bundle_meta(run: _Run) -> dict[str, Any]:
    """bundle.json, without the file hashes (the bundle writer adds them)."""
    manifest, data, action_space, black_box = run.manifest, run.data, run.actions.space, run.black_box
    actions = []
    for i, spec in enumerate(manifest.actions):
        entry: dict[str, Any] = {"name": spec.name}
        if action_space.discrete:
            entry.update(activation="softmax", value=i + action_space.start)
        else:
            bounds = action_space.to_json()
            entry.update(activation=spec.activation or "identity", low=bounds["low"][i], high=bounds["high"][i])
        actions.append(entry)
    protos = []
    for j, proto in enumerate(run.prototypes):
        stem = f"prototypes/{j:02d}-{slug(proto.spec.name)}"
        row = proto.row
        protos.append({
            "name": proto.spec.name,
            "action": proto.action,
            "weight": proto.spec.weight,
            "image": f"{stem}.png",
            "state": f"{stem}.npy",
            "selection": proto.spec.state.describe(),
            "dataset_index": row,
            "episode": None if row is None else int(data.episode[row]),
            "step": None if row is None else int(data.step[row]),
        })
    eps = manifest.training.eps
    return {
        "pwconvert_bundle": BUNDLE_FORMAT_VERSION,
        "pwconvert_version": __version__,
        "name": manifest.name,
        "run": {  # what differs between two wraps of the same inputs; bundle.json's integrity hashes it apart
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "training_seconds": round(run.first.seconds, 3),
            "dagger_training_seconds": round(sum(r.get("train_seconds", 0.0) for r in run.rounds.rounds), 3),
            "batch_1_latency_us": run.latencies,
        },
        "source_agent": {
            "file": black_box.path.name,
            "format": black_box.format,
            "sha256": black_box.sha256,
            "head": black_box.head.name if black_box.head is not None else None,
            "q_values": black_box.q_values,
            "latent": black_box.split.latent,
            "latent_size": black_box.latent_size,
            "split_check_max_abs_diff": run.split_diff,
            "details": black_box.details,
        },
        "env": manifest.env.to_json(),
        "observation_space": run.observation.to_json(),
        "action_space": action_space.to_json(),
        "action_map": run.actions.describe(),
        "actions": actions,
        "prototypes": protos,
        "model": {
            "file": MODEL,
            "opset": OPSET,
            "input": {"name": "obs", "dtype": "uint8" if run.observation.dtype == "uint8" else "float32", "shape": ["batch", *run.observation.shape]},
            "outputs": {
                "action": {"dtype": "int64" if action_space.discrete else "float32", "shape": ["batch"] if action_space.discrete else ["batch", action_space.size]},
                "action_values": {"dtype": "float32", "shape": ["batch", action_space.size]},
                "similarities": {"dtype": "float32", "shape": ["batch", len(run.prototypes)]},
            },
            "similarity_eps": eps,
            "max_similarity": math.log(1.0 / eps),
        },
        "runtime": run.session_options,
        "familiarity": run.familiarity,
        "training": {
            **asdict(manifest.training), "best_epoch": run.first.best_epoch, "epochs_run": len(run.first.history), "steps": run.first.steps,
            "stopped": run.first.stopped, "torch": torch.__version__,
        },
        "data": {
            "episodes": int(len(data.episode_seeds)),
            "states": len(data),
            "seed": manifest.data.seed,
            "num_envs": manifest.data.num_envs,
            "split": {"unit": run.splits.unit, "train": len(run.splits.train), "val": len(run.splits.val), "test": len(run.splits.test)},
            "black_box_return": data.return_stats(),
        },
        "metrics": {
            "fidelity": {"metric": run.trained.metric, **run.trained.fidelity, **_on_policy_headline(run.evaluation)},
            "dagger": {"kept_round": run.rounds.kept, "rounds": [{k: v for k, v in r.items() if k != "train_seconds"} for r in run.rounds.rounds]},
            "export": {
                "max_abs_diff": run.export_check.max_abs_diff,
                "tolerance_used": run.export_check.tolerance_used,
                "states": run.export_check.states,
                "rtol": EXPORT_RTOL,
                "atol": EXPORT_ATOL,
            },
            "evaluation": run.evaluation,
        },
    }


def _on_policy_headline(evaluation: dict[str, Any] | None) -> dict[str, Any]:
    """The fidelity that matters, on the bundle's own trajectories, beside the held-out and training figures."""
    if not evaluation:
        return {}
    score = evaluation["on_policy"]
    headline = {"on_policy": score["value"], "on_policy_states": score["states"]}
    if "near_tie" in score:
        headline["on_policy_near_tie"] = score["near_tie"]
    return headline
