"""Worker processes for the environments, measured two ways, each with `processes` 1 and the default (every core for
pixel observations):

    python benchmarks/bench_parallel.py rollouts carracing 4   # the black box drives 4 episodes, per setting: minutes
    python benchmarks/bench_parallel.py wrap carracing         # two full CarRacing wraps: tens of minutes on 2 busy cores
    python benchmarks/bench_parallel.py env carracing          # the raw environment alone, one process: seconds

`rollouts`: examples/NAME's black box drives EPISODES seeded episodes (collection and evaluation are such runs), the
two settings alternating REPEATS times; states per second, and whether the two collected the same data. `wrap`: the
example's wrap in a fresh process on a copy of its manifest that differs only in data.processes; wall and stage times,
and whether the two bundles are the same. `env`: the raw environment stepped with a fixed action (no policy), the
floor under every rollout. All record the machine's load. Writes benchmarks/parallel.json (that entry
replaced) and benchmarks/PARALLEL.md, whose projection for a 10M-state collection is arithmetic on the measured
rates, labelled as projected.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_examples import agent_of  # noqa: E402
from bench_wrap import _CHILD  # noqa: E402
from common import EXAMPLES, machine, write_results  # noqa: E402

RESULTS = HERE / "parallel.json"
PROJECTED_STATES = 10_000_000
PROJECTED_CORES = (2, 16, 64, 256)
SETTINGS = {"one process": 1, "default (every core for pixels)": None}
REPEATS = 2
"""Rollout runs per setting, alternating, the best kept: this machine's timings wander with other users' work."""


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def wrap_with(name: str, processes: int | None, folder: Path) -> dict:
    """examples/NAME wrapped in a fresh process with data.processes set (None: the key left out)."""
    manifest = yaml.safe_load((EXAMPLES / name / "manifest.yaml").read_text())
    manifest.setdefault("data", {}).pop("processes", None)
    if processes is not None:
        manifest["data"]["processes"] = processes
    path = folder / f"manifest-{processes}.yaml"
    path.write_text(yaml.safe_dump(manifest, sort_keys=False))
    load_before = os.getloadavg()[0]
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", _CHILD, str(EXAMPLES / name / agent_of(name)), str(path), str(folder / f"out-{processes}")],
                          capture_output=True, text=True, check=True)
    report = json.loads(done.stdout.strip().splitlines()[-1])
    bundle = Path(report.pop("bundle"))
    meta = json.loads((bundle / "bundle.json").read_text())
    report.update({
        "processes": processes,
        "wall_seconds": time.perf_counter() - started,
        "load_average": [load_before, os.getloadavg()[0]],
        "states": meta["data"]["states"],
        "content_sha256": {f: _digest(bundle / f) for f in ("weights.safetensors", "test_vectors.npz")},
    })
    return report


def rollouts(name: str, episodes: int) -> dict:
    """The example's black box driving `episodes` seeded episodes, per setting, alternating REPEATS times."""
    import numpy as np

    from pwconvert.agents import load_black_box
    from pwconvert.manifest import load_manifest
    from pwconvert.pipeline.collect import run_episodes
    from pwconvert.pipeline.envpool import worker_count
    from pwconvert.pipeline.envs import make_env, spaces_of

    manifest = load_manifest(EXAMPLES / name / "manifest.yaml")
    env = make_env(manifest.env)
    observation, action_space = spaces_of(env, manifest.env)
    env.close()
    black_box = load_black_box(EXAMPLES / name / agent_of(name), manifest.agent, observation, False, env=manifest.env)
    actions = black_box.action_map(action_space)
    width = min(manifest.data.num_envs, episodes)
    runs: dict[str, dict] = {label: {"processes": worker_count(p, width, int(np.prod(observation.shape))), "seconds": [], "load_average": []} for label, p in SETTINGS.items()}
    digests = {}
    for _ in range(REPEATS):
        for label, processes in SETTINGS.items():
            print(f"{name}: {label} ...", flush=True)
            load_before = os.getloadavg()[0]
            started = time.perf_counter()
            data = run_episodes(manifest.env, lambda obs: black_box.act(obs, actions), seed=manifest.evaluation.seed, episodes=episodes,
                                num_envs=manifest.data.num_envs, processes=processes)
            runs[label]["seconds"].append(time.perf_counter() - started)
            runs[label]["load_average"].append([load_before, os.getloadavg()[0]])
            runs[label]["states"] = len(data)
            digests[label] = hashlib.sha256(np.asarray(data.obs).tobytes() + data.actions.tobytes() + data.extras["latents"].tobytes()).hexdigest()
    for run in runs.values():
        run["states_per_second"] = run["states"] / min(run["seconds"])
    return {"episodes": episodes, "repeats": REPEATS, "same_data": len(set(digests.values())) == 1, "runs": runs}


ENV_SECONDS = 10.0


def raw_env(name: str) -> dict:
    """Steps per second of examples/NAME's environment alone in this process, with the action space's middle action."""
    from pwconvert.manifest import load_manifest
    from pwconvert.pipeline.envs import make_env

    manifest = load_manifest(EXAMPLES / name / "manifest.yaml")
    env = make_env(manifest.env)
    space = env.action_space
    action = ((space.low + space.high) / 2).astype(space.dtype) if hasattr(space, "low") else int(space.start)
    load_before = os.getloadavg()[0]
    env.reset(seed=manifest.data.seed)
    steps, started = 0, time.perf_counter()
    while time.perf_counter() - started < ENV_SECONDS:
        _, _, terminated, truncated, _ = env.step(action)
        steps += 1
        if terminated or truncated:
            env.reset()
    seconds = time.perf_counter() - started
    env.close()
    return {"steps": steps, "seconds": seconds, "steps_per_second": steps / seconds, "load_average": [load_before, os.getloadavg()[0]]}


def main() -> None:
    if len(sys.argv) < 3 or sys.argv[1] not in ("rollouts", "wrap", "env"):
        raise SystemExit(__doc__)
    mode, name = sys.argv[1], sys.argv[2]
    results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    entry = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine(), "cores_usable": len(os.sched_getaffinity(0))}
    if mode == "rollouts":
        entry.update(rollouts(name, int(sys.argv[3]) if len(sys.argv) > 3 else 4))
    elif mode == "env":
        entry.update(raw_env(name))
    else:
        runs = {}
        with tempfile.TemporaryDirectory() as out:
            for label, processes in SETTINGS.items():
                print(f"{name}: {label} ...", flush=True)
                runs[label] = wrap_with(name, processes, Path(out))
        hashes = {json.dumps(r["content_sha256"], sort_keys=True) for r in runs.values()}
        entry.update({"same_bundle_content": len(hashes) == 1, "runs": runs})
    results[f"{mode}/{name}"] = entry
    print(write_results(RESULTS, dict(sorted(results.items())), report_md).read_text())


def _loads(pairs: list[list[float]]) -> str:
    return ", ".join(f"{a:.1f}/{b:.1f}" for a, b in pairs)


def report_md(results: dict) -> str:
    lines = [
        "# Environments in worker processes",
        "",
        "From `python benchmarks/bench_parallel.py MODE NAME` (benchmarks/parallel.json), each setting: `processes` 1, and the default "
        "(every usable core for pixel observations). Load: the machine's 1-minute load average before/after each run; on a shared "
        "machine a load above its core count leaves no core free for the workers, so these are the figures of a busy machine.",
        "",
    ]
    for key, entry in results.items():
        mode, name = key.split("/", 1)
        where = f"{entry['measured']}, {entry['cores_usable']} usable cores"
        if mode == "rollouts":
            lines += [f"## {name}: the black box drives {entry['episodes']} episodes ({where})", "",
                      "| setting | worker processes | states | best of the runs | states/s | load before/after, per run | same data |", "|---|---|---|---|---|---|---|"]
            for label, r in entry["runs"].items():
                lines.append(f"| {label} | {r['processes']} | {r['states']} | {min(r['seconds']):.1f} s (of {', '.join(f'{x:.1f}' for x in r['seconds'])}) | "
                             f"{r['states_per_second']:.1f} | {_loads(r['load_average'])} | {'yes' if entry['same_data'] else 'NO'} |")
            one = entry["runs"]["one process"]["states_per_second"]
            lines += ["", f"**Projected, not measured**: {PROJECTED_STATES:,} states of {name} at the one-process rate ({one:.1f} states/s, "
                      "environment and black box together) times the number of cores, as if the workers scaled linearly on idle cores; the "
                      "policy runs in the wrap's own process, so scaling stops once it, not the environment, is the bottleneck.", "",
                      "| cores | projected collection time |", "|---|---|"]
            lines += [f"| {cores} | {PROJECTED_STATES / (one * cores) / 3600:.1f} h |" for cores in PROJECTED_CORES]
        elif mode == "env":
            lines += [f"## {name}: the raw environment alone, one process ({where})", "",
                      f"{entry['steps_per_second']:.1f} steps/s ({entry['steps']} steps in {entry['seconds']:.1f} s, a fixed action, no policy; "
                      f"load before/after {_loads([entry['load_average']])}): no rollout of this environment can be faster per core."]
        else:
            lines += [f"## {name}: the whole wrap ({where})", "",
                      "| setting | wrap wall | collect | dagger | evaluate | load before/after | same bundle content |", "|---|---|---|---|---|---|---|"]
            for label, r in entry["runs"].items():
                s = r["stages"]
                lines.append(f"| {label} | {r['wall_seconds']:.0f} s | {s['collect']:.0f} s | {s.get('dagger', 0):.0f} s | {s.get('evaluate', 0):.0f} s | "
                             f"{_loads([r['load_average']])} | {'yes' if entry['same_bundle_content'] else 'NO'} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
