"""Shared helpers for the benchmarks: the machine's description, timing, the example data, and writing results."""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def machine() -> dict[str, object]:
    """What the numbers were measured on."""
    import onnxruntime
    import torch

    cpu = "unknown"
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "onnxruntime": onnxruntime.__version__,
        "platform": platform.platform(),
    }


def per_call(fn: Callable[[], object], min_seconds: float = 1.0, warmup: int = 20) -> float:
    """Seconds per call: the fastest of repeated timed blocks (at least `min_seconds` in all).

    The fastest block, as `timeit` advises: on this shared machine other work only ever adds time.
    """
    for _ in range(warmup):
        fn()
    calls, blocks, started = 1, [], time.perf_counter()
    while True:  # grow the block until one block takes ~10 ms
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        if time.perf_counter() - t > 0.01:
            break
        calls *= 2
    while time.perf_counter() - started < min_seconds or len(blocks) < 5:
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        blocks.append((time.perf_counter() - t) / calls)
    return float(np.min(blocks))


def matmul_gflops(size: int = 1024, seconds: float = 1.0) -> float:
    """The machine's own float32 matmul throughput with torch (all threads): the roof to compare with."""
    import torch

    a, b = torch.randn(size, size), torch.randn(size, size)
    return 2 * size**3 / per_call(lambda: a @ b, seconds, warmup=3) / 1e9


@dataclass
class ExampleData:
    """Latents, imitation targets, splits and prototype latents of an example, as `pwconvert wrap` builds them."""

    manifest: object
    black_box: object
    actions: object
    latents: np.ndarray
    targets: np.ndarray
    splits: object
    prototype_latents: np.ndarray
    weights: np.ndarray
    agent_values: np.ndarray | None
    """The black box's action values on the data for a value-based agent (pwconvert's trainer learns them), else None."""


def example_data(name: str, agent: str, manifest_path: Path | None = None, agent_path: Path | None = None) -> ExampleData:
    """An example's data as `wrap` collects it (or another agent and manifest's, given their paths)."""
    from pwconvert.agents import load_black_box
    from pwconvert.manifest import load_manifest
    from pwconvert.pipeline.collect import run_episodes
    from pwconvert.pipeline.envs import make_env, spaces_of
    from pwconvert.pipeline.select import select_prototypes
    from pwconvert.pipeline.train import split_rows

    manifest = load_manifest(manifest_path or EXAMPLES / name / "manifest.yaml")
    observation, space = spaces_of(make_env(manifest.env), manifest.env)
    black_box = load_black_box(agent_path or EXAMPLES / name / agent, manifest.agent, observation)
    actions = black_box.action_map(space)
    data = run_episodes(manifest.env, lambda obs: black_box.act(obs, actions), seed=manifest.data.seed, episodes=manifest.data.episodes, num_envs=manifest.data.num_envs)
    splits = split_rows(data.episode, manifest.training.holdout, manifest.training.validation, manifest.training.seed)
    prototypes = select_prototypes(manifest, data, splits.train, space, observation, black_box.q_values)
    weights = np.zeros((space.size, len(prototypes)), np.float32)
    for j, proto in enumerate(prototypes):
        weights[proto.action, j] = proto.spec.weight
    return ExampleData(
        manifest, black_box, actions, data.extras["latents"], actions.normalized(data.actions), splits,
        black_box.latents(np.stack([p.state for p in prototypes])), weights, black_box.values_to_learn(data.extras["outputs"]),
    )


@dataclass(frozen=True)
class Paired:
    """Two callables timed in alternating short blocks: `ratio` is the median over rounds of b's block time over
    the adjacent a block's, so load that drifts during the run (this is a shared VM) falls on both alike."""

    a_us: float
    b_us: float
    ratio: float
    ratio_iqr: tuple[float, float]


def paired(fa: Callable[[], object], fb: Callable[[], object], rounds: int = 150, block_seconds: float = 0.02) -> Paired:
    """Per-call microseconds of `fa` and `fb` (the fastest block of each) and the median paired ratio b / a.

    Each block starts after a 10 ms pause: onnxruntime's pool workers spin for a while after a call, and on two
    cores one session's spinning workers would slow the next block of the other.
    """
    calls = max(1, round(block_seconds / max(per_call(fa, min_seconds=0.05, warmup=20), per_call(fb, min_seconds=0.05, warmup=20))))
    a, b = np.empty(rounds), np.empty(rounds)
    for r in range(rounds):
        order = ((a, fa), (b, fb)) if r % 2 == 0 else ((b, fb), (a, fa))  # neither always runs first
        for times, fn in order:
            time.sleep(0.01)
            t = time.perf_counter()
            for _ in range(calls):
                fn()
            times[r] = (time.perf_counter() - t) / calls
    ratios = b / a
    return Paired(1e6 * float(a.min()), 1e6 * float(b.min()), float(np.median(ratios)), (float(np.quantile(ratios, 0.25)), float(np.quantile(ratios, 0.75))))


def split_text(attribution: dict | None) -> str:
    """A reward attribution (`pwconvert evaluate --attribute`) in a results table; "not measured" where there is none."""
    from pwconvert.explain.card import split_figures

    if attribution is None:
        return "not measured"
    if (figures := split_figures(attribution)) is None:
        return f"unavailable: {attribution['unavailable']}"
    return "first different action {}; later play {} ({})".format(*figures)


def dagger_path(rounds: list[dict], shown: Callable[[float], str]) -> str:
    """A wrap's DAgger rounds, first fit first, as DAgger compared them (card.dagger_figures); "(pooled)" where they
    were measured before DAgger compared by the mean over episodes."""
    from pwconvert.explain.card import dagger_figures

    figures, compared = dagger_figures(rounds)
    path = " -> ".join(map(shown, figures))
    return path if compared else f"{path} (pooled)"


def write_results(path: Path, results: dict, report: Callable[[dict], str]) -> Path:
    """`results` as JSON at `path`, and `report(results)` beside it as the upper-cased stem's Markdown (fidelity.json,
    FIDELITY.md): every figure in a doc is rewritten from the JSON it came from. Returns the Markdown's path."""
    path.write_text(json.dumps(results, indent=2) + "\n")
    markdown = path.with_name(path.stem.upper() + ".md")
    markdown.write_text(report(results))
    return markdown
