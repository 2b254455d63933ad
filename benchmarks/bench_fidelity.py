"""Fidelity where it matters: pwconvert's default training and DAgger against the paper authors' training loop.

    python benchmarks/bench_fidelity.py     # about 40 minutes on 2 cores; writes fidelity.json and FIDELITY.md

Per agent, on the same cached latents, split and prototypes: pwconvert's default fit (the stopping rule, one
thread), its DAgger rounds, and a re-implementation of the authors' loop (one head module per prototype,
prototypes re-encoded every batch, batch 32, 100 epochs, an evaluation pass after every epoch keeping the best).
Each wrapper then drives 30 fresh episodes (the evaluation seeds wrap uses) with the black box labelling every
state it visits: on-policy agreement, the near-tie agreement for value-based agents, and reward beside the black
box's on the same seeds. For value-based agents, whose default fit learns their action values, the same fit on the
actions alone (`value_temperature: 0`, the paper's loss) is measured too. Every first fit, the authors' loop's
included, is repeated at more training seeds: one fit's held-out accuracy varies by seed by more than the trainers
differ. Then training time with 1 and 2 torch threads, idle and beside a busy
process.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))  # the dueling agent of the tests, built from the CartPole example

from common import EXAMPLES, example_data, machine, write_results  # noqa: E402
from reference_trainer import accuracy, train_reference  # noqa: E402

EPISODES = 30
REFERENCE_EPOCHS = 100
THREAD_REPEATS = 3
SEEDS = 5
"""Training seeds for the held-out comparison of first fits: a fit's held-out accuracy varies from seed to seed (by
several points on near-tied action values, by tenths of a point on the PPO agents), for both trainers, so the means
come with their standard errors."""


def _cases(folder: Path) -> dict[str, tuple[str, str, Path | None, Path | None]]:
    """name -> (example folder, agent file, manifest path, agent path); the dueling net is written to `folder`."""
    import yaml
    from agents_for_tests import DuelingAgent

    dueling = folder / "dueling.pt"
    torch.jit.script(DuelingAgent().eval()).save(str(dueling))
    manifest = yaml.safe_load((EXAMPLES / "cartpole" / "manifest.yaml").read_text())
    manifest["agent"] = {"latent": "features"}
    (folder / "dueling.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    return {
        "CartPole-v1, PPO (TorchScript)": ("cartpole", "agent.pt", None, None),
        "LunarLander-v3, PPO (SB3)": ("lunarlander", "agent.zip", None, None),
        "LunarLander-v3, DQN (SB3)": ("lunarlander_dqn", "agent.zip", EXAMPLES / "lunarlander_dqn" / "manifest_paper.yaml", None),
        "CartPole-v1, dueling Q-net via agent.latent (TorchScript)": ("cartpole", "", folder / "dueling.yaml", dueling),
    }


def _drive(policy, data, seed: int) -> dict:
    """Run `policy` (obs -> (action, extras with the black box's labels)) for EPISODES episodes."""
    from pwconvert.pipeline.collect import run_episodes
    from pwconvert.pipeline.fidelity import on_policy

    visited = run_episodes(data.manifest.env, policy, seed=seed, episodes=EPISODES, num_envs=16, keep_obs=False)
    score = on_policy(data.actions.space, visited.actions, visited.extras["reference"], visited.extras["reference_outputs"], data.black_box.q_values)
    return {**score, "reward": visited.return_stats()}


def _reference_policy(model, data):
    def act(obs):
        reference, extras = data.black_box.act(obs, data.actions)
        with torch.no_grad():
            ours = model(torch.as_tensor(extras["latents"])).argmax(dim=1).numpy() + data.actions.space.start
        return ours, {"reference": reference, "reference_outputs": extras["outputs"]}

    return act


def _case(data) -> dict:
    from pwconvert.pipeline.collect import run_episodes
    from pwconvert.pipeline.dagger import dagger, wrapper_policy

    config, splits = data.manifest.training, data.splits
    seed = data.manifest.evaluation.seed
    first = _train(data, config)
    rounds = dagger(first, data.prototype_latents, data.weights, (), data.latents, data.targets, splits, data.manifest, data.black_box, data.actions,
                    agent_values=data.agent_values)
    ref_model, ref_seconds = _authors_loop(data, config.seed)
    held_out = _held_out(ref_model, data)
    values = data.agent_values is not None
    actions_alone = _train(data, replace(config, value_temperature=0.0)) if values else None
    seeds = _seeds(data, first, actions_alone, held_out, ref_seconds)
    black_box = run_episodes(data.manifest.env, lambda obs: data.black_box.act(obs, data.actions), seed=seed, episodes=EPISODES, num_envs=16, keep_obs=False)
    return {
        "states": int(len(data.latents)), "train": int(len(splits.train)), "test": int(len(splits.test)),
        "black_box_reward": black_box.return_stats(),
        "pwconvert_first_fit": {
            "seconds": first.seconds, "epochs": len(first.history), "steps": first.steps, "stopped": first.stopped, "held_out": first.fidelity["test"],
            "polish": first.polish, "on_policy": _drive(wrapper_policy(first.model, data.black_box, data.actions), data, seed),
        },
        **({"pwconvert_actions_alone": {
            "seconds": actions_alone.seconds, "epochs": len(actions_alone.history), "steps": actions_alone.steps, "stopped": actions_alone.stopped,
            "held_out": actions_alone.fidelity["test"],
            "on_policy": _drive(wrapper_policy(actions_alone.model, data.black_box, data.actions), data, seed),
        }} if values else {}),
        "pwconvert_first_fit_temperature": first.temperature,
        "pwconvert_dagger": {
            "kept_round": rounds.kept, "rounds": rounds.rounds, "retrain_seconds": sum(r.get("train_seconds", 0.0) for r in rounds.rounds),
            "held_out": rounds.trained.fidelity["test"],
            "on_policy": _drive(wrapper_policy(rounds.trained.model, data.black_box, data.actions), data, seed),
        },
        "authors_loop": {
            "seconds": ref_seconds, "epochs": REFERENCE_EPOCHS, "batch_size": 32,
            "held_out": held_out,
            "on_policy": _drive(_reference_policy(ref_model, data), data, seed),
        },
        "seeds": seeds,
    }


def _authors_loop(data, seed: int):
    """(model, seconds) of the authors' loop on the case's latents, on one thread as pwconvert's fit."""
    config, splits = data.manifest.training, data.splits
    torch.set_num_threads(1)
    started = time.perf_counter()
    model, _ = train_reference(data.prototype_latents, data.weights, data.latents, data.targets, splits.train, REFERENCE_EPOCHS, seed,
                               size=config.prototype_size, eval_rows=splits.val)
    return model, time.perf_counter() - started


def _held_out(model, data) -> float:
    return accuracy(model, data.latents[data.splits.test], data.targets[data.splits.test])


def _seeds(data, first, actions_alone, ref_held_out: float, ref_seconds: float) -> dict:
    """Held-out accuracy and training time of the trainers at SEEDS training seeds (the first as above): pwconvert's
    default fit, the same fit on the actions alone (the paper's loss; value-based agents only), and the authors' loop."""
    config = data.manifest.training
    rows = {"seeds": [config.seed + k for k in range(SEEDS)],
            "pwconvert_first_fit": [{"held_out": first.fidelity["test"], "seconds": first.seconds}],
            "authors_loop": [{"held_out": ref_held_out, "seconds": ref_seconds}]}
    if actions_alone is not None:
        rows["pwconvert_actions_alone"] = [{"held_out": actions_alone.fidelity["test"], "seconds": actions_alone.seconds}]
    for seed in rows["seeds"][1:]:
        fit = _train(data, replace(config, seed=seed))
        rows["pwconvert_first_fit"].append({"held_out": fit.fidelity["test"], "seconds": fit.seconds})
        if actions_alone is not None:
            fit = _train(data, replace(config, seed=seed, value_temperature=0.0))
            rows["pwconvert_actions_alone"].append({"held_out": fit.fidelity["test"], "seconds": fit.seconds})
        model, seconds = _authors_loop(data, seed)
        rows["authors_loop"].append({"held_out": _held_out(model, data), "seconds": seconds})
    for trainer in [t for t in ("pwconvert_first_fit", "pwconvert_actions_alone", "authors_loop") if t in rows]:
        scores = [r["held_out"] for r in rows[trainer]]
        rows[trainer + "_mean"] = {**seed_spread(scores), "seconds": statistics.mean(r["seconds"] for r in rows[trainer])}
    return rows


def seed_spread(scores: list[float], mean: str = "held_out") -> dict[str, float]:
    """A figure of fits at several training seeds (held-out accuracy unless said): its mean (under `mean`), standard
    error, min and max."""
    return {mean: statistics.mean(scores), "standard_error": statistics.stdev(scores) / len(scores) ** 0.5, "min": min(scores), "max": max(scores)}


def _train(data, config):
    from pwconvert.pipeline.train import train_pwnet

    return train_pwnet(data.prototype_latents, data.weights, (), data.latents, data.targets, data.splits, config, data.actions, agent_values=data.agent_values)


def _polish_text(fit: dict) -> str:
    """`, polish kept`, `, polish undone` or `, polish kept 20 of 30 iterations`: what of the L-BFGS polish after the
    epochs lowered the training loss and stayed."""
    polish = fit.get("polish")
    if not polish:
        return ""
    kept, tried = polish["iterations"], polish.get("tried", polish["iterations"])
    return ", polish undone" if not polish["kept"] else ", polish kept" if kept == tried else f", polish kept {kept} of {tried} iterations"


def _threads(data) -> dict:
    """Seconds of the default fit with 1 and 2 torch threads, idle and beside one busy process (median of repeats)."""
    result = {"load_average_before": os.getloadavg()[0]}
    for load in ("idle", "one busy process"):
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if load != "idle" else None
        try:
            time.sleep(0.5 if busy else 0)
            for threads in (1, 2):
                times = [_train(data, replace(data.manifest.training, threads=threads)).seconds for _ in range(THREAD_REPEATS)]
                result[f"{load}, {threads} thread{'s' if threads > 1 else ''}"] = statistics.median(times)
        finally:
            if busy is not None:
                busy.kill()
                busy.wait()
    return result


def _warm_up() -> float:
    """Seconds of torch's one-time work on the first optimizer a process builds (it imports torch._dynamo then).

    Paid once, before any timed fit: otherwise it lands on whichever trainer runs first, not on training.
    """
    started = time.perf_counter()
    torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))])
    return time.perf_counter() - started


def run() -> dict:
    results: dict = {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine(), "episodes": EPISODES, "cases": {},
                     "warm_up_seconds": _warm_up()}
    with tempfile.TemporaryDirectory() as folder:
        for name, (example, agent, manifest, agent_path) in _cases(Path(folder)).items():
            print(name, "...", flush=True)
            data = example_data(example, agent, manifest, agent_path)
            results["cases"][name] = _case(data)
            if name.startswith("LunarLander-v3, PPO"):
                print("threads ...", flush=True)
                results["threads"] = {"case": name, **_threads(data)}
    return results


def _pct(value: float) -> str:
    return f"{100 * value:.2f}%"


def _reward(stats: dict | None) -> str:
    return "n/a" if stats is None else f"{stats['mean']:.1f} ± {stats['se']:.1f}"


def report(r: dict) -> str:
    from pwconvert.explain.card import dagger_figures

    m = r["machine"]
    lines = [
        "# Fidelity: pwconvert's default training and DAgger against the authors' loop",
        "",
        f"Measured {r['measured']} on {m['cpu']} ({m['cores']} cores), torch {m['torch']}. Rerun with "
        "`python benchmarks/bench_fidelity.py`. Same latents, split and prototypes for every trainer; each wrapper drives "
        f"{r['episodes']} fresh episodes (wrap's evaluation seeds) and the black box labels every state it visits. "
        f"Torch's one-time work on a process's first optimizer ({r['warm_up_seconds']:.1f} s: it imports torch._dynamo) is done "
        "before any timed fit, so neither trainer's time includes it.",
        "",
        "| agent | trainer | training time | held-out accuracy | on-policy accuracy | within 1% of best value | reward (black box) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, c in r["cases"].items():
        bb = _reward(c["black_box_reward"])
        rows = [
            ("authors' loop (batch 32, 100 epochs)", c["authors_loop"]["seconds"], c["authors_loop"]),
            (f"pwconvert default fit ({c['pwconvert_first_fit']['epochs']} epochs, {c['pwconvert_first_fit']['stopped']}{_polish_text(c['pwconvert_first_fit'])}"
             + (", learning the values)" if c.get("pwconvert_first_fit_temperature") else ")"), c["pwconvert_first_fit"]["seconds"], c["pwconvert_first_fit"]),
            *([(f"pwconvert fit on the actions alone (value_temperature 0; {c['pwconvert_actions_alone']['epochs']} epochs)",
                c["pwconvert_actions_alone"]["seconds"], c["pwconvert_actions_alone"])] if "pwconvert_actions_alone" in c else []),
            (f"pwconvert + DAgger (kept round {c['pwconvert_dagger']['kept_round']})", c["pwconvert_first_fit"]["seconds"] + c["pwconvert_dagger"]["retrain_seconds"], c["pwconvert_dagger"]),
        ]
        for trainer, seconds, part in rows:
            score = part["on_policy"]
            tie = _pct(score["near_tie"]) if "near_tie" in score else "-"
            lines.append(f"| {name} | {trainer} | {seconds:.1f} s | {_pct(part['held_out'])} | {_pct(score['value'])} | {tie} | {_reward(score['reward'])} ({bb}) |")
    lines += ["", "Training-time ratio of the authors' loop to pwconvert's default fit (same latents, one thread each):", ""]
    for name, c in r["cases"].items():
        lines.append(f"- {name}: {c['authors_loop']['seconds'] / c['pwconvert_first_fit']['seconds']:.0f}x")
    seeded = {name: c["seeds"] for name, c in r["cases"].items() if "seeds" in c}
    if seeded:
        lines += ["", "Held-out accuracy of the first fit over training seeds (mean ± standard error, min-max; the rows above are the first seed):", "",
                  "| agent | seeds | authors' loop | pwconvert default fit | pwconvert on the actions alone | mean time: authors / ours |", "|---|---|---|---|---|---|"]
        spread = lambda m: f"{_pct(m['held_out'])} ± {_pct(m['standard_error'])} ({_pct(m['min'])}-{_pct(m['max'])})"  # noqa: E731
        for name, sd in seeded.items():
            a, b, c = sd["authors_loop_mean"], sd["pwconvert_first_fit_mean"], sd.get("pwconvert_actions_alone_mean")
            lines.append(f"| {name} | {', '.join(map(str, sd['seeds']))} | {spread(a)} | {spread(b)} | {spread(c) if c else '-'} | "
                         f"{a['seconds']:.1f} s / {b['seconds']:.1f} s ({a['seconds'] / b['seconds']:.0f}x) |")
    lines += ["", "DAgger rounds (on-policy accuracy of the wrapper that drove each round's episodes, before training on them: the mean "
              "over the round's episodes, by which DAgger compares rounds, or, marked \"pooled\", over its states where measured before "
              "DAgger compared by the mean; near-ties pooled):", ""]
    for name, c in r["cases"].items():
        rounds = c["pwconvert_dagger"]["rounds"]
        figures, compared = dagger_figures(rounds)
        path = " -> ".join(_pct(value) + (f" ({_pct(x['near_tie'])} near-tie)" if "near_tie" in x else "") for value, x in zip(figures, rounds))
        lines.append(f"- {name}: {path}" + ("" if compared else " (pooled)"))
    t = r["threads"]
    lines += ["", f"## Training threads ({t['case']}, default fit, median of {THREAD_REPEATS})", "",
              f"'idle' means no process started by the benchmark; the machine's 1-minute load average before it was {t['load_average_before']:.2f}.", "",
              "| machine | 1 thread | 2 threads |", "|---|---|---|"]
    for load in ("idle", "one busy process"):
        lines.append(f"| {load} | {t[f'{load}, 1 thread']:.2f} s | {t[f'{load}, 2 threads']:.2f} s |")
    lines.append("")
    return "\n".join(lines)


def main() -> None:
    results = run()
    write_results(HERE / "fidelity.json", results, report)
    print(f"wrote {HERE / 'fidelity.json'} and {HERE / 'FIDELITY.md'}")


if __name__ == "__main__":
    main()
