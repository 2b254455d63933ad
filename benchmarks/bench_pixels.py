"""Inference of the pixel examples' bundles against their black boxes alone, in one run.

    pwconvert wrap examples/carracing/agent.pt examples/carracing/manifest.yaml -o out/
    pwconvert wrap examples/breakout/agent.pt examples/breakout/manifest.yaml -o out/
    python benchmarks/bench_pixels.py out/            # about 3 minutes; rewrites benchmarks/pixels.json and PIXELS.md

Wrapping a pixel example takes minutes (CarRacing renders ~150 frames/s), so this script takes the bundles
`pwconvert wrap` wrote instead of wrapping them itself. Both graphs get the same uint8 frames (random pixels) under
the same session settings; the black box alone is its encoder plus its own head (see bench_inference.black_box_graph)
with the same uint8 input and cast. They are timed in alternating short blocks and compared by the median ratio of
adjacent blocks (common.paired): on this shared machine separately timed minima moved by up to 15% between runs.

Besides the wrapped bundles, a sweep shows what the heads cost at each prototype size: graphs of the example's
shape (its black box, prototypes, W' and activations) with freshly initialised heads, since latency does not
depend on the trained values.
"""

from __future__ import annotations

import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_inference  # noqa: E402
from common import EXAMPLES, machine, paired, write_results  # noqa: E402

CASES = {"carracing": "agent.pt", "breakout": "agent.pt"}
BOUND = 1.25
"""The issue's bound on the bundle's batch-1 latency over the black box's."""
SWEEP_SIZES = (16, 32, 50, 64)


def black_box_alone(black_box, bundle) -> bytes:
    from pwconvert.pipeline.export import take_uint8

    model = bench_inference.black_box_graph(black_box, bundle.action_space)
    return (take_uint8(model) if bundle.input_dtype == np.uint8 else model).SerializeToString()


def sized_bundle(black_box, bundle, size: int) -> bytes:
    """The bundle's graph with heads of `size` units, initialised as training starts them."""
    from safetensors.numpy import load_file

    from pwconvert.pipeline.export import export_policy
    from pwconvert.pipeline.model import ExportedPolicy, PWNet

    meta = bundle.meta
    weights = torch.from_numpy(load_file(str(bundle.path / "weights.safetensors"))["weights"])
    activations = () if bundle.action_space.discrete else tuple(a.get("activation") or "identity" for a in meta["actions"])
    torch.manual_seed(0)
    latents = torch.from_numpy(black_box.latents(bench_inference.random_observations(bundle.observation_space, weights.shape[1])))
    model = PWNet(latents, weights, activations, size, meta["model"]["similarity_eps"])
    policy = ExportedPolicy(model, black_box.action_map(bundle.action_space)).eval()
    return export_policy(black_box, policy, {}, uint8_input=bundle.input_dtype == np.uint8).SerializeToString()


def compare(bundle_model, alone: bytes, obs: np.ndarray, threads: int) -> dict[str, float]:
    from pwconvert.runtime.sessions import make_session

    ours, theirs = (make_session(m, {"intra_op_num_threads": threads}) for m in (bundle_model, alone))
    feed = {"obs": obs}
    timing = paired(lambda: theirs.run(None, feed), lambda: ours.run(None, feed), rounds=150 if len(obs) == 1 else 12, block_seconds=0.02 if len(obs) == 1 else 0.1)
    return {"black_box_us": timing.a_us, "bundle_us": timing.b_us, "ratio": timing.ratio, "ratio_quartiles": list(timing.ratio_iqr)}


def measure(name: str, agent: str, bundle_path: Path) -> dict:
    from pwconvert.agents import load_black_box
    from pwconvert.manifest import AgentSpec
    from pwconvert.runtime import Bundle

    bundle = Bundle.load(bundle_path)
    black_box = load_black_box(EXAMPLES / name / agent, AgentSpec(head=bundle.meta["source_agent"]["head"]), bundle.observation_space)
    alone = black_box_alone(black_box, bundle)
    chosen = int(bundle.meta["runtime"]["intra_op_num_threads"])
    model = bundle_path / "model.onnx"
    entry: dict = {"prototype_size": int(bundle.meta["training"]["prototype_size"]), "threads_chosen_by_wrap": "one" if chosen == 1 else "onnxruntime's pool"}
    for batch in (1, 1024):
        obs = bench_inference.random_observations(bundle.observation_space, batch)
        entry[f"batch_{batch}"] = {label: compare(model, alone, obs, threads) for label, threads in (("chosen", chosen), ("one_thread", 1), ("pool", 0))}
    obs = bench_inference.random_observations(bundle.observation_space, 1)
    entry["sweep_batch_1"] = {str(size): compare(sized_bundle(black_box, bundle, size), alone, obs, 1) for size in SWEEP_SIZES}
    return entry


def main() -> None:
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    out = Path(sys.argv[1])
    results: dict = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine()}
    for name, agent in CASES.items():
        bundle = out / f"{name}.pwnet"
        if not (bundle / "bundle.json").is_file():
            raise SystemExit(f"{bundle} is not a bundle: run `pwconvert wrap examples/{name}/{agent} examples/{name}/manifest.yaml -o {out}` first")
        print(f"{name} ...", flush=True)
        results[name] = measure(name, agent, bundle)
    print(write_results(HERE / "pixels.json", results, report).read_text())


def report(r: dict) -> str:
    m = r["machine"]
    lines = [
        "# Pixel examples: bundle latency against the black box",
        "",
        f"Measured {r['measured']} on {m['cpu']} ({m['cores']} cores), onnxruntime {m['onnxruntime']}; rerun with "
        "`python benchmarks/bench_pixels.py out/` after wrapping both examples. Both graphs in the same process, the same "
        "uint8 frames, the same session settings, timed in alternating blocks; the ratio is the median of adjacent "
        "blocks' ratios (quartiles beside it), the times the fastest block of each (and their ratio). On onnxruntime's "
        "pool the blocks scatter widely on this 2-core VM, so a pool ratio moves by about 0.1 between repeats: the "
        "wrap's-choice and pool rows are the same setting measured twice when wrap chose the pool.",
        "",
        "| example | prototype size | batch | threads | black box ONNX (us) | bundle ONNX (us) | bundle / black box (quartiles) | fastest blocks | bound |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in CASES:
        e = r[name]
        for batch in (1, 1024):
            for label in ("chosen", "one_thread", "pool"):
                row = e[f"batch_{batch}"][label]
                threads = {"chosen": f"wrap's choice ({e['threads_chosen_by_wrap']})", "one_thread": "one", "pool": "pool"}[label]
                bound = f"<= {BOUND} {'met' if row['ratio'] <= BOUND else 'MISSED'}" if batch == 1 and label == "chosen" else ""
                q = row["ratio_quartiles"]
                lines.append(f"| {name} | {e['prototype_size']} | {batch} | {threads} | {row['black_box_us']:.0f} | {row['bundle_us']:.0f} | "
                             f"{row['ratio']:.3f}x ({q[0]:.2f}-{q[1]:.2f}) | {row['bundle_us'] / row['black_box_us']:.3f}x | {bound} |")
    lines += [
        "",
        "## What the heads cost at each prototype size (batch 1, one thread: the steadiest setting)",
        "",
        "Graphs of each example's shape with freshly initialised heads of the given size (latency does not depend on",
        "the trained values). The heads' first layer reads latent size x prototypes x prototype size weights per call,",
        "just evicted from the cache by the CNN, so its cost grows with the prototype size; the small nodes after it",
        "cost about the same at every size.",
        "",
        "| example | " + " | ".join(f"size {s}" for s in SWEEP_SIZES) + " |",
        "|---|" + "---|" * len(SWEEP_SIZES),
    ]
    for name in CASES:
        lines.append(f"| {name} | " + " | ".join(f"{r[name]['sweep_batch_1'][str(s)]['ratio']:.3f}x" for s in SWEEP_SIZES) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
