"""`pwconvert validate`: the CI gate for a bundle, as a checklist that runs every check and reports each.

Each check prints one line with its measured value and tolerance. A check that cannot run (a missing file, an
unreadable graph) fails with the reason rather than stopping the others.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pwconvert.pipeline.tolerances import compare_outputs, similarity_tolerance
from pwconvert.pipeline.vectors import ATOL as VECTOR_ATOL
from pwconvert.pipeline.vectors import RTOL as VECTOR_RTOL
from pwconvert.pipeline.vectors import expected_tolerances, read_vectors_json, tolerance_inputs
from pwconvert.progress import Progress, status
from pwconvert.runtime import OUTPUTS
from pwconvert.runtime.integrity import BUNDLE_JSON, MODEL, TEST_VECTORS, TEST_VECTORS_JSON, WEIGHTS, file_hashes, read_meta
from pwconvert.runtime.sessions import input_dtype, make_session
from pwconvert.schema_validation import schema_errors
from pwconvert.spaces import ActionSpace

SELF_SIMILARITY_TOL = 1e-3
WEIGHTS_TOL = 1e-3
ACCURACY_DROP = 0.02
"""--agent: fresh-rollout accuracy may fall this far below the bundle's recorded on-policy accuracy."""
CONFIDENCE_Z = 3.09
"""--agent, discrete: the fresh accuracy fails only when even its one-sided 99.9% upper confidence bound (Wilson score)
lies below the allowed accuracy, so a few disagreements among a few dozen fresh states are not mistaken for a drop."""
MSE_FACTOR = 2.0
"""--agent: fresh-rollout MSE may be this many times the bundle's recorded on-policy MSE (plus 1e-3)."""


Outcome = tuple[Any, ...]  # (passed, measured[, tolerance]) of one check


@dataclass
class Check:
    name: str
    passed: bool
    measured: str
    tolerance: str = ""

    def line(self) -> str:
        tol = f"  (tolerance {self.tolerance})" if self.tolerance else ""
        return f"{'PASS' if self.passed else 'FAIL'}  {self.name:<18} {self.measured}{tol}"


@dataclass
class Report:
    path: Path
    checks: list[Check] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return bool(self.checks) and all(c.passed for c in self.checks)

    def failures(self) -> list[Check]:
        return [c for c in self.checks if not c.passed]

    def text(self) -> str:
        verdict = "bundle is valid" if self.passed else f"{len(self.failures())} check(s) failed"
        return "\n".join([*(c.line() for c in self.checks), f"{self.path}: {verdict}"])


class _Context:
    """What the checks share, loaded lazily so one broken file fails only the checks that need it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._cache: dict[str, Any] = {}

    def _get(self, key: str, make: Callable[[], Any]) -> Any:
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    @property
    def meta(self) -> dict[str, Any]:
        return self._get("meta", lambda: read_meta(self.path))

    @property
    def model(self) -> Any:
        import onnx

        return self._get("model", lambda: onnx.load(str(self.path / MODEL), load_external_data=False))

    @property
    def session(self) -> Any:
        return self._get("session", lambda: make_session(self.path / MODEL))

    @property
    def vectors(self) -> dict[str, np.ndarray]:
        def load() -> dict[str, np.ndarray]:
            with np.load(self.path / TEST_VECTORS, allow_pickle=False) as data:
                return {k: data[k] for k in data.files}

        return self._get("vectors", load)

    @property
    def action_space(self) -> ActionSpace:
        return ActionSpace.from_json(self.meta["action_space"])

    def run(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return dict(zip(OUTPUTS, self.session.run(list(OUTPUTS), {"obs": obs.astype(input_dtype(self.session))})))


def _schema(ctx: _Context) -> Outcome:
    problems = schema_errors(ctx.meta, "bundle")
    return (not problems, "; ".join(problems) or "bundle.json matches schemas/bundle.schema.json")


def _files(ctx: _Context) -> Outcome:
    from pwconvert.runtime.integrity import integrity, meta_text

    problems = []
    if (ctx.path / BUNDLE_JSON).read_text() != meta_text(ctx.meta):
        problems.append(f"{BUNDLE_JSON}: not the text pwconvert wrote for its content (edited?)")
    recorded_integrity = ctx.meta.get("integrity") or {}
    for key, value in integrity(ctx.meta).items():
        if recorded_integrity.get(key) != value:
            problems.append(f"{BUNDLE_JSON}: {key} differs ({'content' if key == 'content_sha256' else 'run section'} changed)")
    recorded: dict[str, str] = ctx.meta.get("files") or {}
    actual = file_hashes(ctx.path)
    missing = sorted(set(recorded) - set(actual))
    changed = sorted(f for f in set(recorded) & set(actual) if recorded[f] != actual[f])
    unlisted = sorted(set(actual) - set(recorded))
    problems += [f"{f}: missing" for f in missing] + [f"{f}: sha256 differs" for f in changed] + [f"{f}: not listed in {BUNDLE_JSON}" for f in unlisted]
    return (not problems and bool(recorded), "; ".join(problems) or f"{len(recorded)} files match their sha256")


def _onnx_check(ctx: _Context) -> Outcome:
    import onnx

    model = ctx.model
    external = [t.name for t in model.graph.initializer if t.data_location == onnx.TensorProto.EXTERNAL]
    onnx.checker.check_model(model, full_check=True)
    return (not external, f"external data in {external}" if external else "full check passed, one file, no external data")


def _metadata(ctx: _Context) -> Outcome:
    props = {p.key: p.value for p in ctx.model.metadata_props}
    meta = ctx.meta
    expected = {
        "pwconvert_bundle": str(meta["pwconvert_bundle"]),
        "action_names": [a["name"] for a in meta["actions"]],
        "prototype_names": [p["name"] for p in meta["prototypes"]],
        "prototype_weights": [p["weight"] for p in meta["prototypes"]],
    }
    wrong = []
    for key, value in expected.items():
        got = props.get(key)
        parsed = got if isinstance(value, str) else (json.loads(got) if got is not None else None)
        if parsed != value:
            wrong.append(f"{key}: graph has {got!r}")
    requires = meta["model"].get("requires") or {}
    opset = max(o.version for o in ctx.model.opset_import if o.domain in ("", "ai.onnx"))
    if (requires.get("onnx_ir_version"), requires.get("opset")) != (ctx.model.ir_version, opset):
        wrong.append(f"model.requires says IR {requires.get('onnx_ir_version')}, opset {requires.get('opset')}; the graph is IR {ctx.model.ir_version}, opset {opset}")
    return (not wrong, "; ".join(wrong) or "ONNX metadata_props and model.requires agree with bundle.json")


def _interface(ctx: _Context) -> Outcome:
    meta = ctx.meta
    obs_shape = tuple(meta["observation_space"]["shape"])
    inputs = ctx.session.get_inputs()
    problems = []
    dtype = meta["model"]["input"]["dtype"]
    wanted = "tensor(uint8)" if dtype == "uint8" else "tensor(float)"
    if [i.name for i in inputs] != ["obs"] or inputs[0].type != wanted or tuple(inputs[0].shape[1:]) != obs_shape:
        problems.append(f"input is {[(i.name, i.type, i.shape) for i in inputs]}, expected obs {dtype} [batch, {', '.join(map(str, obs_shape))}]")
    names = [o.name for o in ctx.session.get_outputs()]
    if names != list(OUTPUTS):
        problems.append(f"outputs are {names}, expected {list(OUTPUTS)}")
    vectors = ctx.vectors["obs"]
    space = ctx.action_space
    m, p = space.size, len(meta["prototypes"])
    for batch in (1, 5):
        out = ctx.run(np.resize(vectors, (batch, *obs_shape)))
        want = {
            "action": ((batch,), np.int64) if space.discrete else ((batch, m), np.float32),
            "action_values": ((batch, m), np.float32),
            "similarities": ((batch, p), np.float32),
            "contributions": ((batch, p), np.float32),
            "familiarity": ((batch,), np.float32),
        }
        for name, (shape, dtype) in want.items():
            if out[name].shape != shape or out[name].dtype != dtype:
                problems.append(f"batch {batch}: {name} is {out[name].dtype}{list(out[name].shape)}, expected {np.dtype(dtype)}{list(shape)}")
    return (not problems, "; ".join(problems) or f"obs -> {', '.join(OUTPUTS)}; dynamic batch (1, 5)")


def _test_vectors(ctx: _Context) -> Outcome:
    v = ctx.vectors
    weights, scale, eps = tolerance_inputs(ctx.meta)
    result = compare_outputs(ctx.run(v["obs"]), v, weights, scale, v["prototypes"], eps, VECTOR_RTOL, VECTOR_ATOL)
    worst = max(result.max_abs_diff.values())
    measured = f"{len(v['obs'])} states, max |diff| {worst:.2g} ({100 * result.tolerance_used:.0f}% of tolerance)"
    return (result.passed, measured + (f"; {'; '.join(result.problems)}" if result.problems else ""), f"{VECTOR_ATOL:g} + {VECTOR_RTOL:g}*|x|, float32-aware")


def _test_vectors_json(ctx: _Context) -> Outcome:
    """test_vectors.json (what clients in other languages check against) says what the .npz says, and the graph meets it."""
    obs, expected, tolerances = read_vectors_json((ctx.path / TEST_VECTORS_JSON).read_text())
    v = ctx.vectors
    problems = [] if np.array_equal(obs, v["obs"]) and obs.dtype == v["obs"].dtype else ["obs differ from test_vectors.npz"]
    recomputed = expected_tolerances(v, ctx.meta)
    for name in OUTPUTS:
        if not np.array_equal(expected[name], v[name]):
            problems.append(f"{name}: expected values differ from test_vectors.npz")
        if not np.array_equal(tolerances[name], recomputed[name]):
            problems.append(f"{name}: tolerances are not the float32-aware ones of rtol {VECTOR_RTOL:g}, atol {VECTOR_ATOL:g}")
    got = ctx.run(obs)
    outside = {name: int(np.sum(np.abs(got[name].astype(np.float64) - expected[name]) > tolerances[name])) for name in OUTPUTS}
    problems += [f"{name}: {count} entries beyond their tolerance" for name, count in outside.items() if count]
    return (not problems, "; ".join(problems) or f"{len(obs)} states, every output entry within its recorded tolerance", "per entry, as recorded")


def _prototypes(ctx: _Context) -> Outcome:
    """Each prototype's own state through the graph: its similarity to its prototype is log(1/eps), up to float32.

    At d^2 = 0 the similarity's slope is 1/eps, so the float32 error of h - p, which grows with the prototype's
    size, moves it by far more than SELF_SIMILARITY_TOL on a large prototype: the tolerance adds that term, as the
    export check's does (tolerances.similarity_tolerance, on the prototypes the test vectors record). A prototype
    that does not come from its state is still caught: its similarity falls by whole units, not by float32 error."""
    meta = ctx.meta
    shape = tuple(meta["observation_space"]["shape"])
    states = np.stack([np.load(ctx.path / p["state"], allow_pickle=False).astype(np.float32).reshape(shape) for p in meta["prototypes"]])
    sims = ctx.run(states)["similarities"]
    own = sims[np.arange(len(states)), np.arange(len(states))]
    eps = meta["model"]["similarity_eps"]
    target = math.log(1.0 / eps)
    prototypes = ctx.vectors["prototypes"].astype(np.float64)
    tolerance = similarity_tolerance(np.full((1, len(prototypes)), target), prototypes, eps, 0.0, SELF_SIMILARITY_TOL)[0]  # at d^2 = 0
    gap = np.abs(own - target)
    used = float(np.max(gap / tolerance))
    return (used <= 1.0, f"{len(states)} prototypes: own similarity within {float(np.max(gap)):.2g} of log(1/eps) = {target:.4f} "
            f"({100 * used:.0f}% of tolerance)", f"{SELF_SIMILARITY_TOL:g}, float32-aware")


def _weights(ctx: _Context) -> Outcome:
    from safetensors.numpy import load_file

    w = {k: v.astype(np.float64) for k, v in load_file(str(ctx.path / WEIGHTS)).items()}
    z = ctx.vectors["latents"].astype(np.float64)
    h = np.einsum("bl,pld->bpd", z, w["heads.w1"]) + w["heads.b1"]
    h = (h - h.mean(-1, keepdims=True)) / np.sqrt(h.var(-1, keepdims=True) + 1e-5)
    h = np.einsum("bpd,pde->bpe", np.maximum(h, 0.0), w["heads.w2"]) + w["heads.b2"]
    d2 = np.sum((h - w["prototypes"]) ** 2, axis=-1)
    eps = ctx.meta["model"]["similarity_eps"]
    sims = np.log((d2 + 1.0) / (d2 + eps))
    values = sims @ w["weights"].T
    # The test vectors are float32: near a prototype their similarities carry float32 error that the slope of the
    # similarity amplifies, so the tolerance widens there as the export check's does (pwconvert.pipeline.tolerances).
    sim_tolerance = similarity_tolerance(ctx.vectors["similarities"], w["prototypes"], eps, WEIGHTS_TOL, WEIGHTS_TOL)
    value_tolerance = WEIGHTS_TOL + sim_tolerance @ np.abs(w["weights"]).T
    sim_gap, value_gap = np.abs(sims - ctx.vectors["similarities"]), np.abs(values - ctx.vectors["action_values"])
    gap = max(float(np.max(value_gap)), float(np.max(sim_gap)))
    used = max(float(np.max(sim_gap / sim_tolerance)), float(np.max(value_gap / value_tolerance)))
    return (used <= 1.0, f"weights.safetensors recomputes the test vectors within {gap:.2g} ({100 * used:.0f}% of tolerance)", f"{WEIGHTS_TOL:g} + {WEIGHTS_TOL:g}*|x|, float32-aware")


def _action_space(ctx: _Context) -> Outcome:
    obs = ctx.vectors["obs"].astype(np.float64)
    rng = np.random.default_rng(0)
    scale = np.maximum(np.abs(obs).max(axis=0), 1.0)
    probes = np.concatenate([obs, obs + rng.normal(0.0, 0.5, obs.shape) * scale])
    if ctx.vectors["obs"].dtype == np.uint8:
        probes = np.clip(np.round(probes), 0, 255)
    actions = ctx.run(probes)["action"]
    inside = ctx.action_space.contains(actions)
    return (bool(inside.all()), f"{int(inside.sum())}/{len(inside)} actions (test and perturbed states) inside the action space")


def _agent_source(ctx: _Context, agent: Path) -> Outcome:
    from pwconvert.runtime.integrity import sha256_file

    same = sha256_file(agent) == ctx.meta["source_agent"]["sha256"]
    return (same, f"{agent.name} sha256 {'matches' if same else 'differs from'} the bundle's source agent")


def _agent_fidelity(ctx: _Context, agent: Path, trust: bool, episodes: int, seed: int, vecnormalize: Path | None, show_progress: bool = False) -> Outcome:
    """Run the bundle on fresh seeds and compare its actions with the black box's on the states it visits."""
    from pwconvert.agents import check_vecnormalize, load_black_box
    from pwconvert.manifest import AgentSpec, EnvSpec
    from pwconvert.pipeline.collect import labelled, run_episodes
    from pwconvert.pipeline.envs import make_env, spaces_of

    meta = ctx.meta
    spec = EnvSpec.from_json(meta["env"])
    source = meta["source_agent"]
    check_vecnormalize(source, vecnormalize, ctx.path)
    observation, space = spaces_of(make_env(spec), spec)
    agent_spec = AgentSpec.from_source(source)
    with status("loading the agent", show_progress):
        black_box = load_black_box(agent, agent_spec, observation, trust, vecnormalize, env=spec)
    policy = labelled(lambda obs: (ctx.run(obs)["action"], {}), black_box, black_box.action_map(space))
    with Progress("episodes", total=episodes, enabled=show_progress) as bar:
        # explore as wrap's evaluation did, so the fresh figure is the recorded one's situation
        epsilon = float((meta["metrics"].get("evaluation") or {}).get("epsilon", 0.0))
        visited = run_episodes(spec, policy, seed=seed, episodes=episodes, keep_obs=False, progress=bar, epsilon=epsilon)
    expected = visited.extras["reference"]
    # The same statistic as the recorded one: fidelity where the bundle drives (wrap's evaluation episodes); a bundle
    # wrapped without evaluation records only fidelity on black-box states, the nearest it has.
    fidelity = meta["metrics"]["fidelity"]
    recorded, which = (fidelity["on_policy"], "on-policy") if "on_policy" in fidelity else (fidelity["test"], "held-out")
    score = space.fidelity(visited.actions, expected)
    if space.discrete:
        upper = wilson_upper(score, len(visited), CONFIDENCE_Z)
        return (
            upper >= recorded - ACCURACY_DROP,
            f"accuracy {score:.4f} on {len(visited)} fresh states the bundle visits (99.9% upper bound {upper:.4f})",
            f"upper bound >= {recorded - ACCURACY_DROP:.4f}, the recorded {which} accuracy - {ACCURACY_DROP}",
        )
    bound = recorded * MSE_FACTOR + 1e-3
    return (score <= bound, f"MSE {score:.4g} on {len(visited)} fresh states the bundle visits", f"<= {bound:.4g}, {MSE_FACTOR:g} x the recorded {which} MSE + 0.001")


def wilson_upper(rate: float, n: int, z: float) -> float:
    """The Wilson score interval's upper end for a success rate observed on n trials."""
    if n == 0:
        return 1.0
    centre = rate + z * z / (2 * n)
    spread = z * math.sqrt(rate * (1 - rate) / n + z * z / (4 * n * n))
    return min(1.0, (centre + spread) / (1 + z * z / n))


BUNDLE_CHECKS: tuple[tuple[str, Callable[[_Context], Outcome]], ...] = (
    ("schema", _schema),
    ("sha256", _files),
    ("onnx-checker", _onnx_check),
    ("metadata", _metadata),
    ("interface", _interface),
    ("test-vectors", _test_vectors),
    ("test-vectors-json", _test_vectors_json),
    ("prototype-states", _prototypes),
    ("weights", _weights),
    ("action-space", _action_space),
)


def validate_bundle(
    path: Path, agent: Path | None = None, trust: bool = False, episodes: int = 10, seed: int = 2_000_000, vecnormalize: Path | None = None,
    show_progress: bool = False,
) -> Report:
    """Run every check on the bundle at `path` (and, with `agent`, fidelity against it on fresh rollouts, with a
    progress bar over those episodes when `show_progress`)."""
    ctx = _Context(Path(path))
    report = Report(Path(path))
    for name, check in BUNDLE_CHECKS:
        report.checks.append(_guarded(name, lambda: check(ctx)))
    if agent is not None:
        report.checks.append(_guarded("agent-source", lambda: _agent_source(ctx, Path(agent))))
        report.checks.append(_guarded("agent-fidelity", lambda: _agent_fidelity(ctx, Path(agent), trust, episodes, seed, vecnormalize, show_progress)))
    return report


def _guarded(name: str, run: Callable[[], Outcome]) -> Check:
    try:
        passed, measured, *tolerance = run()
        return Check(name, bool(passed), measured, *tolerance)
    except Exception as exc:  # noqa: BLE001 - a broken bundle fails the check, it does not crash the gate
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return Check(name, False, f"could not run: {message}")
