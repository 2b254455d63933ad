"""`pwconvert wrap`: black box + manifest -> a validated `NAME.pwnet/` bundle.

load -> check the split on real states -> collect -> select prototypes -> train heads on cached latents ->
export one ONNX graph and compare it with torch -> score it in the environment -> write, validate, move
into place. Nothing is written under the output directory unless every step succeeds.
"""

from __future__ import annotations

import contextlib
import resource
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime

from pwconvert import BUNDLE_FORMAT_VERSION
from pwconvert.agents import BlackBox, load_black_box
from pwconvert.errors import ManifestError, ValidationFailed
from pwconvert.explain.card import render_model_card, render_results
from pwconvert.explain.pictures import CARD_WIDTH, prototype_sheet
from pwconvert.explain.replay import record_replay
from pwconvert.explain.report import render_report
from pwconvert.explain.viewer import render_viewer
from pwconvert.explain.views import agent_input, chart_scale, prototype_picture, prototype_scene
from pwconvert.manifest import Manifest, load_manifest
from pwconvert.pipeline.actions import ActionMap
from pwconvert.pipeline.collect import Trajectories, labelled, run_episodes
from pwconvert.pipeline.dagger import dagger
from pwconvert.pipeline.diagnostics import data_warnings, prototype_clarity, tell
from pwconvert.pipeline.envs import can_render, spaces_of
from pwconvert.pipeline.export import (
    ExportCheck,
    LatentProbe,
    check_export,
    export_policy,
    multiply_adds,
)
from pwconvert.pipeline.fidelity import on_policy
from pwconvert.pipeline.load import SPLIT_PROBE_STATES, batchnorm_warnings, check_against_env
from pwconvert.pipeline.minari_data import check_new_dataset, env_or_dataset, first_states, write_dataset
from pwconvert.pipeline.model import ExportedPolicy
from pwconvert.pipeline.package import BundleContents, check_output, write_bundle
from pwconvert.pipeline.record import WrapRun, bundle_meta, graph_metadata, test_vectors, weight_tensors
from pwconvert.pipeline.select import check_manifest, check_pins, select_prototypes
from pwconvert.pipeline.sources import collect_black_box
from pwconvert.pipeline.train import Splits, split_rows, train_pwnet
from pwconvert.pipeline.validate import Report, validate_bundle
from pwconvert.pipeline.vectors import vectors_json
from pwconvert.progress import Progress, status
from pwconvert.runtime import Bundle
from pwconvert.runtime.contract import runtime_requirements
from pwconvert.runtime.integrity import MODEL_CARD, REPLAY, REPORT, RESULTS, SHEET, TEST_VECTORS_JSON, VIEWER
from pwconvert.runtime.sessions import input_dtype, make_session, tune_session_options

CHECK_STATES = 3000
"""Held-out states the exported graph is compared with torch on (evenly spread over the held-out episodes)."""
CALIBRATION_STATES = 5000
"""Held-out states the familiarity threshold is calibrated on."""
CALIBRATION_SHARE = 0.5
"""The threshold sits at this fraction of `evaluation.familiarity_target` as a quantile of the calibration states:
under the target, since new episodes vary more than the held-out ones."""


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
    warnings: list[str] = field(default_factory=list)
    """What the wrap warned about on stderr (repeated episodes, a split by blocks, re-pinned prototypes), as recorded
    in bundle.json's data.warnings."""
    prototype_warnings: list[str] = field(default_factory=list)
    """Prototypes a person may misread (look-alikes, an unsure black box), as recorded with each prototype."""


def peak_rss_mb() -> float:
    """This process's peak resident memory. On Linux the address space's own high-water mark (VmHWM): getrusage's
    maxrss also counts the parent's peak when the process was started from a large one (a benchmark, a notebook)."""
    try:
        with open("/proc/self/status") as status:
            return next(int(line.split()[1]) for line in status if line.startswith("VmHWM:")) / 1024
    except (OSError, StopIteration, ValueError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / (2**20 if sys.platform == "darwin" else 1024)  # bytes / KiB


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
            self.peak_rss_mb[name] = peak_rss_mb()


def wrap(
    agent: str | Path,
    manifest_path: str | Path,
    out_dir: str | Path = "out",
    seed: int | None = None,
    trust: bool = False,
    show_progress: bool = False,
    vecnormalize: str | Path | None = None,
    force: bool = False,
    repin: bool = False,
    minari_out: str | None = None,
    ray_address: str | None = None,
) -> WrapResult:
    """Run the whole conversion; raise a PWConvertError (and write nothing) if any step fails.

    An existing bundle at the output path is replaced only with `force`, and only by a complete, validated one;
    a prototype whose manifest `sha256` pin differs from its chosen state fails the wrap unless `repin`.
    `minari_out`: once the bundle is written, the collected black-box data is also saved as this Minari dataset.
    `ray_address`: the Ray cluster that `data.backend: ray` collects on (None: a local Ray instance).
    """
    stage = _Stages()
    manifest = load_manifest(manifest_path)
    if seed is not None:
        manifest = manifest.with_seed(seed)
    if ray_address is not None:
        if manifest.data.backend != "ray":
            raise ManifestError(f"{manifest.path}: --ray-address names a Ray cluster, but data.backend is {manifest.data.backend}: set data.backend: ray, or leave the option out.")
        manifest = replace(manifest, data=replace(manifest.data, ray_address=ray_address))
    check_output(Path(out_dir), manifest.name, force)
    if minari_out is not None:
        check_new_dataset(minari_out)
    manifest, env, offline = env_or_dataset(manifest)  # offline: data.minari without the environment
    observation, action_space = spaces_of(env, manifest.env)
    renders = not offline and can_render(env)
    if not offline:
        env.close()
    check_manifest(manifest, observation, action_space)

    with stage("load"), status("loading the agent and checking the split", show_progress):
        black_box = load_black_box(agent, manifest.agent, observation, trust, vecnormalize, env=manifest.env)
        split_diff = check_against_env(black_box, manifest, observation, action_space, first_states(manifest, SPLIT_PROBE_STATES) if offline else None)
    actions = black_box.action_map(action_space)

    with stage("collect"):
        data = collect_black_box(black_box, manifest, actions, show_progress)
    splits = split_rows(data.episode, manifest.training.holdout, manifest.training.validation, manifest.training.seed)
    warnings = offline + data_warnings(data, splits)
    warnings += batchnorm_warnings(black_box, manifest, data, actions)

    with stage("select"):
        prototypes = select_prototypes(manifest, data, splits.train, action_space, observation, black_box.q_values)
        pins = check_pins(manifest, prototypes, data, repin)
        states = np.stack([p.state for p in prototypes])
        prototype_latents = black_box.latents(states)
        clarity = prototype_clarity(prototypes, data, black_box.outputs(states), prototype_latents, action_space.discrete, action_space.start, black_box.q_values)
    said = list(dict.fromkeys(w for c in clarity for w in c["warnings"]))  # a pair's warning is kept with both prototypes
    tell(pins + said)
    warnings += pins
    weights = np.zeros((action_space.size, len(prototypes)), np.float32)  # W' (M, P)
    for j, proto in enumerate(prototypes):
        weights[proto.action, j] = proto.spec.weight
    activations = () if action_space.discrete else tuple(a.activation or "identity" for a in manifest.actions)

    latents, targets = data.extras["latents"], actions.normalized(data.actions)
    agent_values = black_box.values_to_learn(data.extras["outputs"])
    with stage("train"):
        first = train_pwnet(prototype_latents, weights, activations, latents, targets, splits, manifest.training, actions, show_progress,
                            agent_values=agent_values)
    with stage("dagger"):
        rounds = dagger(first, prototype_latents, weights, activations, latents, targets, splits, manifest, black_box, actions, show_progress,
                        agent_values=agent_values)
    trained = rounds.trained
    policy = ExportedPolicy(trained.model, actions).eval()

    with stage("export"), status("exporting ONNX and checking it against torch", show_progress):
        model = export_policy(black_box, policy, graph_metadata(manifest, prototypes, action_space, observation.shape), uint8_input=observation.dtype == "uint8")
        probe = LatentProbe(model)
        export_check = check_export(probe, black_box, policy, data.obs[_spread(splits.test, CHECK_STATES)])
        graph = model.SerializeToString()  # the bytes every session of this wrap is made from
        work = multiply_adds(model)
        session_options, latencies = tune_session_options(graph, observation.shape, work)
        familiarity = _calibrate_familiarity(probe, data, splits, manifest.evaluation.familiarity_target)
        requires = runtime_requirements(model.ir_version, max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), onnxruntime.__version__)

    evaluation = None
    if manifest.evaluation.episodes > 0:
        with stage("evaluate"):
            evaluation = _evaluate(graph, black_box, manifest, actions, familiarity["threshold"], show_progress)

    run = WrapRun(
        manifest, observation, actions, black_box, split_diff, data, splits, prototypes, weights, first, rounds, trained, policy, probe,
        export_check, evaluation, session_options, latencies, work, familiarity, requires, warnings, clarity,
    )
    meta = bundle_meta(run)
    recording = None  # offline (no environment to drive): no episode, so no viewer.html or replay.mp4
    if not offline:
        with stage("replay"), status("recording the episode for viewer.html and replay.mp4", show_progress):
            # the bundle as an app opens it, before it exists on disk: the replay's numbers are the runtime's
            unwritten = Bundle(Path(f"{manifest.name}.pwnet"), meta, make_session(graph, session_options))
            recording = record_replay(unwritten, manifest.env, manifest.evaluation.seed)
            meta["replay"] = {**recording.summary(), "viewer": VIEWER, "movie": REPLAY}
    with stage("bundle"):
        scale = chart_scale([agent_input(manifest.env, p.state) for p in prototypes])  # one scale for every chart
        scenes = [prototype_scene(proto, manifest, data, renders) for proto in prototypes]
        names = [manifest.actions[proto.action].name for proto in prototypes]
        images = {
            entry["image"]: prototype_picture(proto, manifest, scene, name, scale=scale)
            for entry, proto, scene, name in zip(meta["prototypes"], prototypes, scenes, names)
        }
        images[SHEET] = prototype_sheet(  # drawn at the sheet's card size, not shrunk from the full pictures
            f"{manifest.name}: the prototypes behind each action",
            [a.name for a in manifest.actions],
            [(proto.action, proto.spec.name, proto.spec.weight, prototype_picture(proto, manifest, scene, name, CARD_WIDTH, scale))
             for proto, scene, name in zip(prototypes, scenes, names)],
        )
        vectors = test_vectors(run)
        contents = BundleContents(
            name=manifest.name,
            meta=meta,
            model=model,
            weights=weight_tensors(run),
            weights_metadata={"format": f"pwconvert-pwnet-{BUNDLE_FORMAT_VERSION}", "similarity_eps": repr(manifest.training.eps)},
            test_vectors=vectors,
            images=images,
            arrays={entry["state"]: proto.state for entry, proto in zip(meta["prototypes"], prototypes)},
            documents={
                MODEL_CARD: render_model_card,
                RESULTS: render_results,
                REPORT: lambda final: render_report(final, images, SHEET),
                **({VIEWER: lambda final: render_viewer(final, recording, images)} if recording else {}),
                TEST_VECTORS_JSON: lambda final: vectors_json(vectors, final),
            },
            files={REPLAY: recording.movie} if recording else {},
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
    if minari_out is not None:
        write_dataset(minari_out, data, manifest.env, f"pwconvert: the black-box data that {final.name} was trained on")
    return WrapResult(final, trained.metric, trained.fidelity, evaluation, export_check, reports[-1], stage.seconds, stage.peak_rss_mb, rounds.rounds, warnings, said)


def _spread(rows: np.ndarray, limit: int) -> np.ndarray:
    """At most `limit` of `rows`, evenly spread (pixel states are costly to push through the graph by thousands)."""
    return rows if len(rows) <= limit else rows[np.linspace(0, len(rows) - 1, limit).astype(int)]


def _calibrate_familiarity(probe: LatentProbe, data: Trajectories, splits: Splits, target: float) -> dict[str, Any]:
    """The familiarity threshold: a low quantile of the scores of the held-out states the black box visited.

    All held-out episodes (validation and test) calibrate it, at a quantile a little under the target rate so that
    new in-distribution episodes stay within the target; `wrap`'s evaluation measures that rate on fresh seeds.
    """
    rows = _spread(np.concatenate([splits.val, splits.test]), CALIBRATION_STATES)
    scores = probe.run(data.obs[rows])[1]["familiarity"]
    return {
        "score": "mean similarity to the prototypes",
        "threshold": float(np.quantile(scores, CALIBRATION_SHARE * target)),
        "target_rate": target,
        "calibration_quantile": CALIBRATION_SHARE * target,
        "calibration_states": int(len(rows)),
        "calibration_episodes": int(len(np.unique(data.episode[rows]))),
    }


def _evaluate(graph: bytes, black_box: BlackBox, manifest: Manifest, actions: ActionMap, threshold: float, show_progress: bool) -> dict[str, Any]:
    """Reward of the exported graph and of the black box on the same fresh seeds; fidelity and familiarity where the graph goes."""
    session = make_session(graph)
    feed = input_dtype(session)
    spec = manifest.evaluation

    def ours_policy(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        action, familiarity = session.run(["action", "familiarity"], {"obs": obs.astype(feed, copy=False)})
        return action, {"familiarity": familiarity}

    with Progress("evaluating", total=2 * spec.episodes, enabled=show_progress) as bar:
        ours = run_episodes(manifest.env, labelled(ours_policy, black_box, actions), seed=spec.seed, episodes=spec.episodes,
                            num_envs=manifest.data.num_envs, progress=bar, keep_obs=False, epsilon=spec.epsilon, processes=manifest.data.processes)
        theirs = run_episodes(manifest.env, lambda obs: black_box.act(obs, actions), seed=spec.seed, episodes=spec.episodes,
                              num_envs=manifest.data.num_envs, progress=bar, keep_obs=False, epsilon=spec.epsilon, processes=manifest.data.processes)
    return {
        "episodes": spec.episodes,
        "seed": spec.seed,
        "epsilon": spec.epsilon,
        "pwnet": ours.return_stats(),
        "black_box": theirs.return_stats(),
        "reward_difference": ours.return_difference(theirs),
        "fidelity_on_visited": actions.space.fidelity(ours.actions, ours.extras["reference"]),
        "on_policy": on_policy(actions.space, ours.actions, ours.extras["reference"], ours.extras["reference_outputs"], black_box.q_values,
                               ours.episode, ours.episode_seeds),
        "visited_states": len(ours),
        "unfamiliar_rate": float(np.mean(ours.extras["familiarity"] < threshold)),
    }
