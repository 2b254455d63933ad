"""Unfamiliar-state rates of the example bundles, in distribution and out of it (wind, observation noise).

    python benchmarks/bench_unfamiliar.py      # about 2 minutes on 2 cores; rewrites benchmarks/unfamiliar.json and UNFAMILIAR.md

Wraps the CartPole and LunarLander examples (as `pwconvert wrap` does, into a temporary folder), then lets each
bundle drive 20 new episodes per condition through `pwconvert.runtime`: in distribution; LunarLander with wind and
turbulence (environment kwargs); and with Gaussian noise added to every observation the bundle sees. The rate is
the share of the visited states that `Bundle.unfamiliar` flags (familiarity below the bundle's calibrated
threshold). The black box plays the same seeds under the same condition, for its reward beside the bundle's.
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import EXAMPLES, machine, write_results  # noqa: E402

EPISODES = 20
WIND = {"enable_wind": True, "wind_power": 15.0, "turbulence_power": 1.5}
# example -> condition -> (environment kwargs, observation noise sigma, seed of the first episode)
CONDITIONS = {
    "lunarlander": {
        "in distribution": ({}, 0.0, 7000),
        "wind and turbulence": (WIND, 0.0, 8000),
        "observation noise": ({}, 0.1, 9000),
    },
    "cartpole": {
        "in distribution": ({}, 0.0, 7000),
        "observation noise": ({}, 0.05, 9000),
    },
}
AGENTS = {"cartpole": "agent.pt", "lunarlander": "agent.zip"}


def _noisy(policy, sigma: float, seed: int):
    """`policy` fed each observation plus N(0, sigma^2) noise (the environment itself is unchanged)."""
    rng = np.random.default_rng(seed)

    def noisy(obs: np.ndarray):
        if sigma:
            obs = (obs + rng.normal(0.0, sigma, obs.shape)).astype(obs.dtype)
        return policy(obs)

    return noisy


def measure(name: str, bundle_path: Path) -> dict:
    from pwconvert.agents import load_black_box
    from pwconvert.manifest import AgentSpec, EnvSpec
    from pwconvert.pipeline.collect import run_episodes
    from pwconvert.runtime import Bundle

    bundle = Bundle.load(bundle_path)
    env = EnvSpec.from_json(bundle.meta["env"])
    black_box = load_black_box(EXAMPLES / name / AGENTS[name], AgentSpec.from_source(bundle.meta["source_agent"]), bundle.observation_space)
    actions = black_box.action_map(bundle.action_space)
    threshold = bundle.familiarity_threshold

    def ours(obs: np.ndarray):
        out = bundle.run(obs)
        return out["action"], {"familiarity": out["familiarity"]}

    def theirs(obs: np.ndarray):
        return black_box.act(obs, actions)

    entry: dict = {"threshold": threshold, "target_rate": bundle.meta["familiarity"]["target_rate"], "episodes": EPISODES, "conditions": {}}
    for condition, (kwargs, sigma, seed) in CONDITIONS[name].items():
        spec = dataclasses.replace(env, kwargs={**env.kwargs, **kwargs})
        driven = run_episodes(spec, _noisy(ours, sigma, seed), seed=seed, episodes=EPISODES, num_envs=16, keep_obs=False)
        played = run_episodes(spec, _noisy(theirs, sigma, seed), seed=seed, episodes=EPISODES, num_envs=16, keep_obs=False)
        entry["conditions"][condition] = {
            "env_kwargs": kwargs,
            "noise_sigma": sigma,
            "seed": seed,
            "states": len(driven),
            "unfamiliar_rate": float(np.mean(driven.extras["familiarity"] < threshold)),
            "bundle_reward": driven.return_stats(),
            "black_box_reward": played.return_stats(),
        }
    return entry


def main() -> None:
    from pwconvert.pipeline.wrap import wrap

    started = time.perf_counter()
    results: dict = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine()}
    with tempfile.TemporaryDirectory() as out:
        for name, agent in AGENTS.items():
            print(f"{name} ...", flush=True)
            bundle = wrap(EXAMPLES / name / agent, EXAMPLES / name / "manifest.yaml", out).bundle
            results[name] = measure(name, bundle)
    results["seconds"] = time.perf_counter() - started
    print(write_results(HERE / "unfamiliar.json", results, report).read_text())


def report(r: dict) -> str:
    m = r["machine"]
    lines = [
        "# Unfamiliar states: how often the example bundles flag the states they drive into",
        "",
        f"Measured {r['measured']} on {m['cpu']} ({m['cores']} cores); rerun with `python benchmarks/bench_unfamiliar.py` "
        f"({r['seconds']:.0f} s this time). Each example is wrapped afresh; its bundle drives {EPISODES} new episodes per "
        "condition, and the black box plays the same seeds under the same condition. Noise is added to the observations "
        "the policy sees, not to the environment.",
        "",
        "| example | condition | states | unfamiliar | bundle reward | black box reward |",
        "|---|---|---|---|---|---|",
    ]
    for name in AGENTS:
        for condition, c in r[name]["conditions"].items():
            extra = ", ".join(f"{k}: {v}" for k, v in c["env_kwargs"].items()) or (f"sigma {c['noise_sigma']}" if c["noise_sigma"] else "")
            label = f"{condition} ({extra})" if extra else condition
            lines.append(f"| {name} | {label} | {c['states']} | {100 * c['unfamiliar_rate']:.1f}% | "
                         f"{c['bundle_reward']['mean']:.1f} ± {c['bundle_reward']['se']:.1f} | {c['black_box_reward']['mean']:.1f} ± {c['black_box_reward']['se']:.1f} |")
    lines += ["", "The threshold is each bundle's own (calibrated by `pwconvert wrap` on held-out states for a "
              f"{100 * r['cartpole']['target_rate']:.0f}% target rate in distribution).", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
