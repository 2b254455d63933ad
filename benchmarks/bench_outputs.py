"""Batch-1 latency of each example's bundle graph against its black box alone, without wrapping anything.

    python benchmarks/bench_outputs.py            # a few minutes on 2 cores; rewrites benchmarks/outputs.json and OUTPUTS.md

The bundle graph carries the explanation outputs (contributions, familiarity) beside the action; this measures
what the whole graph costs against the agent exported alone (its encoder, its own head, argmax or clipping: see
bench_inference.black_box_graph), for the MLP and the pixel examples. Each graph is built as `wrap` builds it from
the example's manifest (its black box, prototypes, W', activations, prototype size) with freshly initialised
heads on random prototype states, since latency does not depend on the trained values. Both graphs get the same
input under one thread, timed in alternating blocks (common.paired): the ratio is the median of adjacent blocks'.
"""

from __future__ import annotations

import json
import os
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_inference  # noqa: E402
from common import EXAMPLES, machine, paired, write_results  # noqa: E402

CASES = {"cartpole": "agent.pt", "lunarlander": "agent.zip", "carracing": "agent.pt", "breakout": "agent.pt"}
BOUNDS = {"mlp": 1.5, "pixels": 1.25}
"""The issue's goals for the bundle / black box ratio at batch 1."""


def graphs(name: str, agent: str) -> tuple[bytes, bytes, bytes, np.ndarray, bool]:
    """(bundle graph, black box graph, their shared encoder alone, one observation, pixels?) for an example, built
    from its manifest."""
    import onnx

    from pwconvert.agents import load_black_box
    from pwconvert.manifest import load_manifest
    from pwconvert.pipeline.envs import make_env, spaces_of
    from pwconvert.pipeline.export import export_policy, take_uint8
    from pwconvert.pipeline.model import ExportedPolicy, PWNet

    manifest = load_manifest(EXAMPLES / name / "manifest.yaml")
    observation, space = spaces_of(make_env(manifest.env), manifest.env)
    black_box = load_black_box(EXAMPLES / name / agent, manifest.agent, observation, env=manifest.env)
    specs = [(i, p) for i, action in enumerate(manifest.actions) for p in action.prototypes]
    weights = torch.zeros((space.size, len(specs)))
    for j, (i, proto) in enumerate(specs):
        weights[i, j] = proto.weight
    activations = () if space.discrete else tuple(a.activation or "identity" for a in manifest.actions)
    torch.manual_seed(0)
    latents = torch.from_numpy(black_box.latents(bench_inference.random_observations(observation, len(specs))))
    model = PWNet(latents, weights, activations, manifest.training.prototype_size, manifest.training.eps)
    pixels = observation.dtype == "uint8"
    bundle = export_policy(black_box, ExportedPolicy(model, black_box.action_map(space)).eval(), {}, uint8_input=pixels)
    alone = bench_inference.black_box_graph(black_box, space)
    alone = take_uint8(alone) if pixels else alone
    encoder = onnx.ModelProto()
    encoder.CopyFrom(black_box.encoder)
    encoder = take_uint8(encoder) if pixels else encoder
    obs = bench_inference.random_observations(observation, 1)
    return bundle.SerializeToString(), alone.SerializeToString(), encoder.SerializeToString(), obs, pixels


def measure(name: str, agent: str) -> dict:
    from pwconvert.runtime.sessions import make_session

    bundle, alone, encoder, obs, pixels = graphs(name, agent)
    ours, theirs, shared = make_session(bundle), make_session(alone), make_session(encoder)
    outputs = [o.name for o in ours.get_outputs()]
    feed = {"obs": obs}
    timing = paired(lambda: theirs.run(None, feed), lambda: ours.run(None, feed), rounds=150, block_seconds=0.02)
    action = paired(lambda: theirs.run(None, feed), lambda: ours.run(["action"], feed), rounds=150, block_seconds=0.02)
    alone_encoder = paired(lambda: theirs.run(None, feed), lambda: shared.run(None, feed), rounds=150, block_seconds=0.02)
    kind = "pixels" if pixels else "mlp"
    return {
        "kind": kind, "outputs": outputs, "black_box_us": timing.a_us, "bundle_us": timing.b_us, "ratio": timing.ratio,
        "ratio_quartiles": list(timing.ratio_iqr), "bound": BOUNDS[kind], "met": timing.ratio <= BOUNDS[kind],
        "action_only": {"black_box_us": action.a_us, "bundle_us": action.b_us, "ratio": action.ratio, "ratio_quartiles": list(action.ratio_iqr),
                        "met": action.ratio <= BOUNDS[kind]},
        "encoder_alone": {"black_box_us": alone_encoder.a_us, "encoder_us": alone_encoder.b_us, "ratio": alone_encoder.ratio},
        "nodes_after_optimisation": {which: bench_inference.node_profile(graph, obs)["nodes_after_optimisation"] for which, graph in (("black_box", alone), ("bundle", bundle))},
    }


def report(r: dict) -> str:
    m = r["machine"]
    lines = [
        "# The bundle graph against its black box at batch 1 (explanation outputs included)",
        "",
        f"Measured {r['measured']} on {m['cpu']} ({m['cores']} cores, load average {r['load_average_1min']:.1f} at the start"
        f"{': other work shared the machine' if r['load_average_1min'] >= 1 else ''}), onnxruntime {m['onnxruntime']}, one thread; rerun with "
        "`python benchmarks/bench_outputs.py`. Heads freshly initialised (latency does not depend on the trained values); "
        "the ratio is the median of adjacent blocks' ratios (quartiles beside it). 'All outputs' fetches the five outputs, "
        "as `explain` does; 'action only' fetches the action, as `act` does (pwconvert.runtime, js/). Nodes: what "
        "onnxruntime runs after its own graph optimizations. Encoder alone: the agent's graph up to z, which the black box "
        "and the bundle share; the rest of the black box is its own head and argmax (or clipping), the rest of the bundle "
        "the PW-Net. In black-box units, the PW-Net on the action path costs (action-only ratio - encoder ratio), against "
        "(1 - encoder ratio) for the agent's own head; the bound leaves it (bound - encoder ratio). Shown for MLPs only: a CNN's head is within timing noise of nothing.",
        "",
        "| example | kind | black box ONNX (us) | bundle, all outputs (us) | ratio (quartiles) | bundle, action only (us) | ratio (quartiles) | bound | encoder alone / black box | PW-Net / own head (action path) | nodes: black box / bundle |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in CASES:
        e = r[name]
        q = e["ratio_quartiles"]
        a = e["action_only"]
        qa = a["ratio_quartiles"]
        enc = e["encoder_alone"]["ratio"]
        share = f"{(a['ratio'] - enc) / (1 - enc):.1f}x (the bound allows {(e['bound'] - enc) / (1 - enc):.1f}x)" if e["kind"] == "mlp" else "-"
        verdict = " / ".join(f"{label} {'met' if ok else 'missed'}" for label, ok in (("all", e["met"]), ("action", a["met"])))
        lines.append(f"| {name} | {e['kind']} | {e['black_box_us']:.1f} | {e['bundle_us']:.1f} | {e['ratio']:.3f}x ({q[0]:.2f}-{q[1]:.2f}) | "
                     f"{a['bundle_us']:.1f} | {a['ratio']:.3f}x ({qa[0]:.2f}-{qa[1]:.2f}) | <= {e['bound']}: {verdict} | "
                     f"{enc:.3f}x | {share} | "
                     f"{e['nodes_after_optimisation']['black_box']} / {e['nodes_after_optimisation']['bundle']} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    results: dict = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine(), "threads": 1, "batch": 1,
                     "load_average_1min": os.getloadavg()[0]}
    for name, agent in CASES.items():
        print(f"{name} ...", flush=True)
        results[name] = measure(name, agent)
        print(json.dumps(results[name]), flush=True)
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else HERE / "outputs.json"
    print(f"wrote {out} and {write_results(out, results, report)}")


if __name__ == "__main__":
    main()
