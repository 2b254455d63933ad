"""Rerun every benchmark and rewrite benchmarks/results.json and benchmarks/RESULTS.md.

    python benchmarks/run.py            # about 10 minutes on 2 cores (RESULTS.md gives the last run's time)

Every figure is measured in this run, each against its baseline measured in the same run.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bench_collection  # noqa: E402
import bench_inference  # noqa: E402
import bench_training  # noqa: E402
import bench_wrap  # noqa: E402
from common import machine, write_results  # noqa: E402


def main() -> None:
    started = time.perf_counter()
    results: dict = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine()}
    with tempfile.TemporaryDirectory() as out:
        print("end to end ...", flush=True)
        results["wrap"] = bench_wrap.run(Path(out))
        print("inference ...", flush=True)
        results["inference"] = bench_inference.run({name: Path(r["bundle"]) for name, r in results["wrap"].items()}, bench_inference.cnn_case(Path(out)))
    print("collection ...", flush=True)
    results["collection"] = bench_collection.run()
    print("training ...", flush=True)
    results["training"] = bench_training.run()
    results["benchmark_seconds"] = time.perf_counter() - started
    write_results(HERE / "results.json", results, report)
    print(f"wrote {HERE / 'results.json'} and {HERE / 'RESULTS.md'} in {results['benchmark_seconds']:.0f} s")


def report(r: dict) -> str:
    m = r["machine"]
    t = r["training"]
    lines = [
        "# pwconvert benchmarks",
        "",
        f"Measured {r['measured']} on {m['cpu']} ({m['cores']} cores), Python {m['python']}, torch {m['torch']} "
        f"({m['torch_threads']} threads), onnxruntime {m['onnxruntime']}. Rerun with `python benchmarks/run.py` "
        f"({r['benchmark_seconds']:.0f} s this time). Every ratio compares two measurements of the same run.",
        "",
        "## Training (LunarLander example latents)",
        "",
        f"{t['data']['train']} training latents ({t['data']['latent']}-d), {t['data']['prototypes']} prototypes of size "
        f"{t['data']['prototype_size']}, {t['data']['epochs']} epochs, same split and seed for both.",
        "",
        "| trainer | batch | s / epoch | held-out accuracy |",
        "|---|---|---|---|",
        f"| paper-style loop (one module per prototype, prototypes re-encoded every batch) | 32 | {t['reference']['seconds_per_epoch']:.3f} | {100 * t['reference']['test_accuracy']:.2f}% |",
        f"| pwconvert, batched heads | 32 | {t['pwconvert_batch_32']['seconds_per_epoch']:.3f} | {100 * t['pwconvert_batch_32']['test_accuracy']:.2f}% |",
        f"| pwconvert, batched heads (default) | {t['pwconvert']['batch_size']} | {t['pwconvert']['seconds_per_epoch']:.3f} | {100 * t['pwconvert']['test_accuracy']:.2f}% |",
        "",
        f"**Speed-up: {t['speedup']:.1f}x** per epoch at {'equal or better' if t['pwconvert']['test_accuracy'] >= t['reference']['test_accuracy'] else 'lower'} fidelity. "
        f"Achieved {t['gflops']['achieved']:.1f} GFLOP/s against the machine's {t['gflops']['matmul_1024']:.0f} GFLOP/s "
        f"(1024x1024 float32 matmul): {100 * t['gflops']['fraction']:.0f}%; the matrices are small (batch x {t['data']['latent']} by "
        f"{t['data']['latent']} x {t['data']['prototypes'] * t['data']['prototype_size']}), so per-operation overhead, not arithmetic, bounds a step.",
        "",
        "| latents | prototypes | pwconvert s / epoch | paper-style s / epoch (extrapolated) | ratio |",
        "|---|---|---|---|---|",
        *(f"| {row['latents']:,} | {row['prototypes']} | {row['pwconvert_seconds_per_epoch']:.3f} | {row['reference_seconds_per_epoch_extrapolated']:.2f} | {row['speedup']:.0f}x |" for row in t["scaling"]),
        "",
        "## Collection (30 episodes of the black box)",
        "",
        "| environment | raw env, random actions | naive torch loop, 1 env | pwconvert, 1 env | 8 envs | 16 envs (default) | 16 envs / raw |",
        "|---|---|---|---|---|---|---|",
    ]
    for env_id, c in r["collection"].items():
        lines.append(
            f"| {env_id} | {c['raw_env_random_actions']:,.0f} | {c['naive_torch_single_env']:,.0f} | {c['pwconvert_1_envs']:,.0f} | "
            f"{c['pwconvert_8_envs']:,.0f} | {c['pwconvert_16_envs']:,.0f} | {100 * c['ratio_to_raw_16_envs']:.0f}% |"
        )
    lines += ["", "Steps per second; the best of 5 interleaved rounds for each.", "", "## Inference (microseconds per call, fastest of repeated blocks)", ""]
    lines += [f"Default session settings: `{json.dumps(r['inference']['session_options'])}`; `pwconvert wrap` times the bundle at batch 1 "
              "with one thread and with onnxruntime's pool and records the faster in bundle.json; both graphs are timed under that choice.", ""]
    lines += ["| environment | batch | threads (wrap's choice) | bundle ONNX | black box ONNX | overhead | bundle, 1 thread | bundle, ORT pool | black box, ORT pool | black box torch eager | `Bundle.act` |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for env_id, entry in r["inference"].items():
        if not isinstance(entry, dict) or "batch_1" not in entry:
            continue
        for batch in ("batch_1", "batch_1024"):
            row = entry[batch]
            lines.append(
                f"| {env_id} | {batch.split('_')[1]} | {row['threads_chosen_by_wrap']} | {row['bundle_onnx_chosen_us']:.1f} | {row['black_box_onnx_chosen_us']:.1f} | {row['overhead_vs_black_box_onnx']:.2f}x | "
                f"{row['bundle_onnx_one_thread_us']:.1f} | {row['bundle_onnx_ort_default_threads_us']:.1f} | {row['black_box_onnx_ort_default_threads_us']:.1f} | {row['black_box_torch_eager_us']:.1f} | {row['bundle_runtime_act_us']:.1f} |"
            )
    inference = r["inference"]
    lines += ["", f"onnxruntime's fixed cost per call (a graph of one Identity): {inference['fixed_cost_us']:.1f} us. Nodes after "
              "onnxruntime's graph optimisation, from its profiler at batch 1 (median kernel time each, profiler overhead included):", ""]
    for env_id, entry in inference.items():
        if isinstance(entry, dict) and "profile_batch_1" in entry:
            for which, profile in entry["profile_batch_1"].items():
                kernels = ", ".join(f"{name.split()[0]} {t:.0f}" for name, t in profile["median_kernel_us"].items())
                lines.append(f"- {env_id}, {which.replace('_', ' ')}: {profile['nodes_after_optimisation']} nodes: {kernels}")
    lines += ["", "## End to end: `pwconvert wrap` on the examples", "", "| example | wall s (process) | peak memory MB | " + " | ".join(r["wrap"]["cartpole"]["stages"]) + " |", "|---|---|---|" + "---|" * len(r["wrap"]["cartpole"]["stages"])]
    for name, w in r["wrap"].items():
        lines.append(f"| {name} | {w['wall_seconds']:.1f} | {w['peak_rss_mb_process']:.0f} | " + " | ".join(f"{w['stages'][s]:.2f}" for s in w["stages"]) + " |")
    lines += ["", "Stage columns are seconds; imports and interpreter start-up make up the rest of the wall time.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
