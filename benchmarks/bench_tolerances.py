"""The float32 error behind pwconvert.pipeline.tolerances.COMPONENT_ERROR, measured on the bundled examples.

    python benchmarks/bench_tolerances.py   # about 2 minutes on 2 cores; writes tolerances.json and TOLERANCES.md

The export check compares the bundle's ONNX graph with the torch wrapper on the graph's own latents z. Near a
prototype the similarity is steep in d^2 = |h - p|^2, so its tolerance rests on a bound for the float32 error of
each component of h - p, COMPONENT_ERROR * max(max|p|, 1) (per prototype). Per example (examples/*/manifest.yaml
with its agent), on a short collection (a step budget, not the manifest's episodes) and the manifest's own fit
(its stopping rule; no DAgger rounds), this measures that error three ways:

* onnx vs torch: the graph's h - p (the tensor feeding the squared distance) against PWNet's own h - p in float32,
  which is what the export check compares;
* torch vs float64 and onnx vs float64: each float32 computation against the same wrapper in float64 (the same
  float32 weights and prototypes, cast), which is how far float32 is from the exact function.

States: held-out states, each prototype's own state (d^2 near 0, where the similarity is steepest), and states
on the line from a prototype's state towards held-out states at distances 1e-4 ... 1 of the way (d^2 over many
decades). Errors are reported over all (state, prototype) pairs and over the steep ones (d^2 < STEEP_D2, where
d(sim)/d(d^2) exceeds about 100). Beside them: the largest share of the export tolerance the graph used
(compare_outputs' tolerance_used), overall and on the near-prototype states.
"""

from __future__ import annotations

import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import EXAMPLES, machine, write_results  # noqa: E402

STEPS = {"carracing": 600, "breakout": 800}
"""Collection budgets of the pixel examples (CarRacing renders about 150 frames a second); the others: DEFAULT_STEPS."""
DEFAULT_STEPS = 4000
STEEP_D2 = 1e-2
HELD_OUT = 500
FRACTIONS = np.logspace(-4, 0, 9)
"""Where the near-prototype states lie on the line from the prototype's state to a held-out state."""
PARTNERS = 8
"""Held-out states each prototype is joined to by such a line."""


def examples() -> list[tuple[str, Path]]:
    """(name, agent) of every example with a manifest."""
    found = []
    for manifest in sorted(EXAMPLES.glob("*/manifest.yaml")):
        agents = sorted(p for p in manifest.parent.glob("agent.*") if p.suffix in (".pt", ".zip", ".onnx"))
        if agents:
            found.append((manifest.parent.name, agents[0]))
    return found


def _collect(name: str, agent: Path):
    from pwconvert.agents import load_black_box
    from pwconvert.manifest import load_manifest
    from pwconvert.pipeline.collect import run_episodes
    from pwconvert.pipeline.envs import make_env, spaces_of
    from pwconvert.pipeline.select import select_prototypes
    from pwconvert.pipeline.train import split_rows

    manifest = load_manifest(agent.parent / "manifest.yaml")
    observation, space = spaces_of(make_env(manifest.env), manifest.env)
    black_box = load_black_box(agent, manifest.agent, observation)
    actions = black_box.action_map(space)
    data = run_episodes(manifest.env, lambda obs: black_box.act(obs, actions), seed=manifest.data.seed, steps=STEPS.get(name, DEFAULT_STEPS),
                        num_envs=manifest.data.num_envs)
    splits = split_rows(data.episode, manifest.training.holdout, manifest.training.validation, manifest.training.seed)
    prototypes = select_prototypes(manifest, data, splits.train, space, observation, black_box.q_values)
    weights = np.zeros((space.size, len(prototypes)), np.float32)
    for j, proto in enumerate(prototypes):
        weights[proto.action, j] = proto.spec.weight
    activations = () if space.discrete else tuple(a.activation or "identity" for a in manifest.actions)
    return manifest, observation, black_box, actions, data, splits, prototypes, weights, activations


def _states(data, splits, prototypes, observation) -> tuple[np.ndarray, np.ndarray]:
    """(states, near-prototype mask): held-out states, the prototypes' own states, and states on lines towards them."""
    rng = np.random.default_rng(0)
    test = np.asarray(data.obs[np.sort(rng.choice(splits.test, min(HELD_OUT, len(splits.test)), replace=False))])
    near = []
    for proto in prototypes:
        start = proto.state.astype(np.float64)
        near.append(start[None])
        for other in test[rng.choice(len(test), min(PARTNERS, len(test)), replace=False)]:
            line = start + FRACTIONS.reshape(-1, *[1] * start.ndim) * (other.astype(np.float64) - start)
            near.append(line)
    near = np.concatenate(near)
    if observation.dtype == np.uint8:
        near = np.clip(np.rint(near), 0, 255)
    near = near.astype(test.dtype)
    return np.concatenate([test, near]), np.r_[np.zeros(len(test), bool), np.ones(len(near), bool)]


def _difference_graph(model):
    """The bundle graph with z and the tensor h - p (the Add of the prototype shift) exposed as outputs."""
    import onnx

    from pwconvert.agents.onnx_graph import LATENT

    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    (node,) = [n for n in probe.graph.node if n.op_type == "Add" and "pwnet/shift" in n.input]
    for name in (LATENT, node.output[0]):
        probe.graph.output.append(onnx.helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, None))
    return probe, node.output[0]


def _torch_difference(pwnet, z: np.ndarray, dtype) -> np.ndarray:
    """PWNet's own h - p (B, P, D), in `dtype`: float32 as trained, or float64 from the same float32 numbers."""
    import copy

    import torch

    model = copy.deepcopy(pwnet).to(dtype)
    with torch.no_grad():
        h = model.heads.project(torch.as_tensor(z).to(dtype))  # (P, B, D)
        return (h - model.cached_prototypes.unsqueeze(1)).transpose(0, 1).numpy().astype(np.float64)


def _summary(errors: np.ndarray) -> dict[str, float]:
    flat = errors.ravel()
    return {"max": float(flat.max()), "p99_9": float(np.quantile(flat, 0.999)), "median": float(np.median(flat))}


def measure(name: str, agent: Path) -> dict:
    import torch

    from pwconvert.agents.onnx_graph import LATENT
    from pwconvert.pipeline import tolerances
    from pwconvert.pipeline.export import EXPORT_ATOL, EXPORT_RTOL, export_policy, torch_outputs
    from pwconvert.pipeline.model import ExportedPolicy
    from pwconvert.pipeline.train import train_pwnet
    from pwconvert.runtime import OUTPUTS
    from pwconvert.runtime.sessions import make_session, run_chunked

    started = time.perf_counter()
    manifest, observation, black_box, actions, data, splits, prototypes, weights, activations = _collect(name, agent)
    prototype_latents = black_box.latents(np.stack([p.state for p in prototypes]))
    trained = train_pwnet(prototype_latents, weights, activations, data.extras["latents"], actions.normalized(data.actions), splits, manifest.training, actions,
                          agent_values=black_box.values_to_learn(data.extras["outputs"]))
    policy = ExportedPolicy(trained.model, actions).eval()
    model = export_policy(black_box, policy, {}, uint8_input=observation.dtype == np.uint8)
    probe, u_name = _difference_graph(model)
    session = make_session(probe.SerializeToString())
    states, near = _states(data, splits, prototypes, observation)
    *outputs, z, u = run_chunked(session, [*OUTPUTS, LATENT, u_name], states)
    got = dict(zip(OUTPUTS, outputs))
    pwnet = policy.model
    p = pwnet.cached_prototypes.numpy()
    count, size = p.shape
    u = (u.reshape(len(states), count, size) if policy.block_diagonal else u.transpose(1, 0, 2)).astype(np.float64)  # (B, P, D)
    u32, u64 = _torch_difference(pwnet, z, torch.float32), _torch_difference(pwnet, z, torch.float64)
    scale = np.maximum(np.abs(p).max(axis=1), 1.0)[None, :, None]  # what COMPONENT_ERROR is relative to
    pairs = {"onnx_vs_torch": (u, u32), "torch_vs_float64": (u32, u64), "onnx_vs_float64": (u, u64)}
    errors = {kind: (np.abs(a - b) / scale).max(axis=-1) for kind, (a, b) in pairs.items()}  # (B, P): worst component per pair
    d2 = (u64**2).sum(axis=-1)  # (B, P)
    steep = d2 < STEEP_D2
    expected = torch_outputs(policy, z)
    action_scale = None if policy.discrete else policy.scale.numpy()

    def used(rows: np.ndarray) -> float:
        part = {k: v[rows] for k, v in got.items()}
        reference = {k: v[rows] for k, v in expected.items()}
        return tolerances.compare_outputs(part, reference, weights, action_scale, p, pwnet.eps, EXPORT_RTOL, EXPORT_ATOL).tolerance_used

    every = np.ones(len(states), bool)
    return {
        "agent": str(agent.relative_to(EXAMPLES.parent)),
        "states": int(len(states)),
        "near_prototype_states": int(near.sum()),
        "prototypes": int(count),
        "prototype_size": int(size),
        "max_abs_prototype_component": float(np.abs(p).max()),
        "max_abs_h_minus_p_component": float(np.abs(u64).max()),
        "training": {"epochs": len(trained.history), "steps": trained.steps, "stopped": trained.stopped, "fidelity_test": trained.fidelity["test"]},
        "smallest_d2": float(d2.min()),
        "steep_pairs": int(steep.sum()),
        "component_error": {kind: {"all": _summary(e), "steep": _summary(e[steep])} for kind, e in errors.items()},
        "tolerance_used": {"all": used(every), "near_prototype": used(near)},
        "seconds": time.perf_counter() - started,
    }


def main() -> None:
    from pwconvert.pipeline.tolerances import COMPONENT_ERROR

    started = time.perf_counter()
    results: dict = {
        "measured": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": machine(),
        "component_error_constant": COMPONENT_ERROR,
        "settings": {"steps": {**STEPS, "others": DEFAULT_STEPS}, "training": "the manifest's, no DAgger", "held_out_states": HELD_OUT,
                     "fractions": FRACTIONS.tolist(), "partners": PARTNERS, "steep_d2": STEEP_D2},
        "examples": {},
    }
    for name, agent in examples():
        print(f"{name} ...", flush=True)
        results["examples"][name] = measure(name, agent)
    measured = results["examples"].values()
    worst = {kind: max(r["component_error"][kind]["all"]["max"] for r in measured) for kind in ("onnx_vs_torch", "torch_vs_float64", "onnx_vs_float64")}
    worst["onnx_vs_torch_steep"] = max(r["component_error"]["onnx_vs_torch"]["steep"]["max"] for r in measured)
    results["worst_component_error"] = worst
    results["headroom"] = COMPONENT_ERROR / worst["onnx_vs_torch"]
    results["benchmark_seconds"] = time.perf_counter() - started
    print(write_results(HERE / "tolerances.json", results, report).read_text())


def report(r: dict) -> str:
    m = r["machine"]
    lines = [
        "# Float32 error of h - p, the basis of COMPONENT_ERROR",
        "",
        f"Measured {r['measured']} on {m['cpu']} ({m['cores']} cores), torch {m['torch']}, onnxruntime {m['onnxruntime']}, "
        f"in {r['benchmark_seconds']:.0f} s; rerun with `python benchmarks/bench_tolerances.py`. An error is the largest |difference| "
        "over the components of h - p of one (state, prototype) pair, divided by max(max|p|, 1) of that prototype: the unit of "
        f"`pwconvert.pipeline.tolerances.COMPONENT_ERROR` ({r['component_error_constant']:g} in this run). Each example: a short "
        "collection and the manifest's own fit without DAgger (see the script's docstring). Steep pairs: "
        f"d^2 < {r['settings']['steep_d2']:g}. Tolerance used: the export check's largest |onnx - torch| / tolerance "
        "(below 1 passes), on all states and on the near-prototype ones.",
        "",
        "| example | states (near prototype) | P x D | epochs | max abs p | max abs h - p | steep pairs | onnx vs torch: max (99.9%) | steep: max | "
        "torch vs float64: max | onnx vs float64: max | tolerance used: all / near |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, e in r["examples"].items():
        c = e["component_error"]
        lines.append(
            f"| {name} | {e['states']} ({e['near_prototype_states']}) | {e['prototypes']} x {e['prototype_size']} | {e['training']['epochs']} | "
            f"{e['max_abs_prototype_component']:.3g} | {e['max_abs_h_minus_p_component']:.3g} | {e['steep_pairs']} | "
            f"{c['onnx_vs_torch']['all']['max']:.2e} ({c['onnx_vs_torch']['all']['p99_9']:.2e}) | {c['onnx_vs_torch']['steep']['max']:.2e} | "
            f"{c['torch_vs_float64']['all']['max']:.2e} | {c['onnx_vs_float64']['all']['max']:.2e} | "
            f"{e['tolerance_used']['all']:.3f} / {e['tolerance_used']['near_prototype']:.3f} |"
        )
    w = r["worst_component_error"]
    lines += [
        "",
        f"Worst over the examples, onnx vs torch: {w['onnx_vs_torch']:.2e} over all pairs, {w['onnx_vs_torch_steep']:.2e} over the steep "
        f"ones; torch vs float64 {w['torch_vs_float64']:.2e}; onnx vs float64 {w['onnx_vs_float64']:.2e}. COMPONENT_ERROR "
        f"({r['component_error_constant']:g}) is {r['headroom']:.2f} times the worst onnx-vs-torch error.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
