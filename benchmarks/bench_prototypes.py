"""Are the default prototypes clear to a person? `select: confident` against the paper's `class_mean`.

    python benchmarks/bench_prototypes.py [--seeds N] [EXAMPLE ...]   # default: cartpole lunarlander lunarlander_dqn, 1 seed; ~10 min per seed on 2 cores

Per example, on one collection of the example's data (as wrap collects it), every prototype of the manifest is
chosen once with each selector, and measured: the percentile of the black box's confidence at the prototype among
all visited states where it chose that action (its probability; the action-value margin for value-based agents);
the smallest observation distance between prototypes of different actions, over the median distance of random
pairs of visited states; the smallest step gap between two prototypes of one episode; and the fidelity of the
wrapper trained as wrap trains it (first fit, then DAgger): on the held-out episodes, and on-policy over the
evaluation episodes with the black box labelling every visited state; with `--seeds N`, at N training seeds (the
manifest's and the next ones: the mean, with the range, is reported). The examples measured replace their entries
in prototypes.json; PROTOTYPES.md is rewritten from it.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import EXAMPLES, machine, write_results  # noqa: E402

SELECTORS = ("class_mean", "confident")
DEFAULT = {"cartpole": "agent.pt", "lunarlander": "agent.zip", "lunarlander_dqn": "agent.zip"}
MANIFESTS = {"lunarlander_dqn": "manifest_paper.yaml"}
"""An example's manifest where it is not manifest.yaml: the DQN's own has four prototypes per action, where
`class_mean` would take four neighbouring states, so the selectors are compared at the paper's one per action."""


def _with_selector(manifest, selector: str):
    """The manifest with every prototype chosen by `selector`."""
    from pwconvert.manifest import StateChoice

    state = StateChoice("select", selector=selector)
    return replace(manifest, actions=tuple(replace(a, prototypes=tuple(replace(p, state=state) for p in a.prototypes)) for a in manifest.actions))


def _clarity(data, chosen, space, q_values: bool, scale: float) -> dict:
    """Confidence percentiles, distinctness and step gaps of one selection (all on the visited states)."""
    from pwconvert.pipeline import scores

    outputs, labels = data.extras["outputs"], data.actions - space.start
    percentiles = []
    for p in chosen:
        own = outputs[labels == p.action]
        score = (lambda o, a=p.action: scores.margins(o, a, True)) if q_values else (lambda o, a=p.action: scores.probabilities(o, a))
        percentiles.append(float(scores.percentile(score(own), score(outputs[[p.row]]))[0]))
    pairs = [(i, j) for i in range(len(chosen)) for j in range(i)]
    distances = [float(np.linalg.norm(scores.flat(chosen[i].state[None]) - scores.flat(chosen[j].state[None]))) for i, j in pairs if chosen[i].action != chosen[j].action]
    gaps = [abs(int(data.step[chosen[i].row]) - int(data.step[chosen[j].row])) for i, j in pairs if data.episode[chosen[i].row] == data.episode[chosen[j].row]]
    return {
        "prototypes": [{"action": p.action, "row": p.row, "episode": int(data.episode[p.row]), "step": int(data.step[p.row]), "confidence_percentile": q}
                       for p, q in zip(chosen, percentiles)],
        "min_confidence_percentile": min(percentiles),
        "min_distance_over_median_pair": min(distances) / scale if distances else None,
        "min_step_gap_same_episode": min(gaps) if gaps else None,
    }


def _fidelity(manifest, data, splits, black_box, actions, chosen) -> dict:
    """Train as wrap trains (first fit, DAgger), then drive the evaluation episodes."""
    from pwconvert.pipeline.collect import run_episodes
    from pwconvert.pipeline.dagger import dagger, wrapper_policy
    from pwconvert.pipeline.fidelity import on_policy
    from pwconvert.pipeline.train import train_pwnet

    latents, targets = data.extras["latents"], actions.normalized(data.actions)
    prototype_latents = black_box.latents(np.stack([p.state for p in chosen]))
    weights = np.zeros((actions.space.size, len(chosen)), np.float32)
    for j, p in enumerate(chosen):
        weights[p.action, j] = p.spec.weight
    agent_values = black_box.values_to_learn(data.extras["outputs"])
    first = train_pwnet(prototype_latents, weights, (), latents, targets, splits, manifest.training, actions, agent_values=agent_values)
    trained = dagger(first, prototype_latents, weights, (), latents, targets, splits, manifest, black_box, actions, agent_values=agent_values).trained
    spec = manifest.evaluation
    visited = run_episodes(manifest.env, wrapper_policy(trained.model, black_box, actions), seed=spec.seed, episodes=spec.episodes,
                           num_envs=manifest.data.num_envs, keep_obs=False)
    score = on_policy(actions.space, visited.actions, visited.extras["reference"], visited.extras["reference_outputs"], black_box.q_values)
    return {"held_out": trained.fidelity["test"], "on_policy": score["value"], **({"on_policy_near_tie": score["near_tie"]} if "near_tie" in score else {}),
            "reward": visited.return_stats()}


def _seeded(manifest, data, splits, black_box, actions, chosen, seeds: int) -> dict:
    """_fidelity at `seeds` training seeds: the means, the range and every seed's figures."""
    listed = [manifest.training.seed + k for k in range(seeds)]
    runs = [_fidelity(replace(manifest, training=replace(manifest.training, seed=seed)), data, splits, black_box, actions, chosen) for seed in listed]
    mean = {key: float(np.mean([r[key] for r in runs])) for key in ("held_out", "on_policy", "on_policy_near_tie") if key in runs[0]}
    span = {f"{key}_range": [min(r[key] for r in runs), max(r[key] for r in runs)] for key in mean}
    return {**mean, **span, "seeds": listed, "per_seed": runs}


def _example(name: str, agent: str, seeds: int) -> dict:
    from pwconvert.agents import load_black_box
    from pwconvert.manifest import load_manifest
    from pwconvert.pipeline import scores
    from pwconvert.pipeline.collect import run_episodes
    from pwconvert.pipeline.envs import make_env, spaces_of
    from pwconvert.pipeline.select import select_prototypes
    from pwconvert.pipeline.train import split_rows

    manifest = load_manifest(EXAMPLES / name / MANIFESTS.get(name, "manifest.yaml"))
    observation, space = spaces_of(make_env(manifest.env), manifest.env)
    black_box = load_black_box(EXAMPLES / name / agent, manifest.agent, observation)
    actions = black_box.action_map(space)
    data = run_episodes(manifest.env, lambda obs: black_box.act(obs, actions), seed=manifest.data.seed, episodes=manifest.data.episodes, num_envs=manifest.data.num_envs)
    splits = split_rows(data.episode, manifest.training.holdout, manifest.training.validation, manifest.training.seed)
    scale = scores.typical_distance(data.obs, np.arange(len(data)), seed=1)  # another draw than the selector's, over all visited states
    result = {"agent": f"examples/{name}/{agent}", "states": len(data), "confidence": "action-value margin" if black_box.q_values else "probability",
              "median_pair_distance": scale, "selectors": {}}
    for selector in SELECTORS:
        print(f"  {selector} ...", flush=True)
        chosen = select_prototypes(_with_selector(manifest, selector), data, splits.train, space, observation, black_box.q_values)
        result["selectors"][selector] = {**_clarity(data, chosen, space, black_box.q_values, scale),
                                         **_seeded(manifest, data, splits, black_box, actions, chosen, seeds)}
    return result


def report(r: dict) -> str:
    machines = sorted({f"{e['machine']['cpu']} ({e['machine']['cores']} cores), torch {e['machine']['torch']}" for e in r["examples"].values()})
    lines = [
        "# Prototype clarity: `select: confident` against `class_mean`",
        "",
        f"Measured on {'; '.join(machines)}, each example on the date beside it. Rerun with "
        "`python benchmarks/bench_prototypes.py --seeds N`, N the number of training seeds listed. Per example one collection of the manifest's episodes; every "
        "prototype chosen with each selector. Confidence percentile: share of the visited states where the black box "
        "chose the prototype's action whose confidence (probability; action-value margin for value-based agents) is at "
        "or below the prototype's (the worst prototype's is shown). Distance: smallest observation distance between "
        "prototypes of different actions over the median distance of random pairs of visited states. Step gap: "
        "smallest gap between two prototypes of one episode (- : no two share an episode). Fidelity: trained as wrap "
        "trains (first fit and DAgger), held out and on the wrapper's own evaluation episodes: the mean over the "
        "training seeds listed, with the range when there are several.",
        "",
        "| example (measured) | selector | prototypes (episode:step, confidence percentile) | min confidence percentile | min distance / median pair | min step gap | training seeds | held-out fidelity | on-policy fidelity |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, e in r["examples"].items():
        for selector, s in e["selectors"].items():
            protos = ", ".join(f"{p['episode']}:{p['step']} ({100 * p['confidence_percentile']:.0f}%)" for p in s["prototypes"])
            gap = "-" if s["min_step_gap_same_episode"] is None else str(s["min_step_gap_same_episode"])
            lines.append(f"| {name} ({e['confidence']}; {e['measured'][:10]}) | {selector} | {protos} | {100 * s['min_confidence_percentile']:.1f}% | "
                         f"{s['min_distance_over_median_pair']:.2f} | {gap} | {', '.join(map(str, s['seeds']))} | {_figure(s, 'held_out')} | {_figure(s, 'on_policy')} |")
    lines.append("")
    return "\n".join(lines)


def _figure(s: dict, key: str) -> str:
    if len(s["seeds"]) == 1:
        return f"{100 * s[key]:.2f}%"
    low, high = s[key + "_range"]
    return f"{100 * s[key]:.2f}% ({100 * low:.2f}-{100 * high:.2f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=1, help="training seeds per selection")
    parser.add_argument("examples", nargs="*", default=list(DEFAULT))
    args = parser.parse_args()
    path = HERE / "prototypes.json"
    results = {"examples": json.loads(path.read_text())["examples"] if path.is_file() else {}}
    for name in args.examples:
        print(f"{name} ...", flush=True)
        entry = _example(name, DEFAULT.get(name) or next(p.name for p in (EXAMPLES / name).glob("agent.*")), args.seeds)
        results["examples"][name] = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine(), **entry}
    print(write_results(path, results, report).read_text())


if __name__ == "__main__":
    main()
