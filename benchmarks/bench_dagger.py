"""How much wrap's headline varies with the training seed: the default pipeline (first fit, then DAgger) at several.

    python benchmarks/bench_dagger.py [CASE ...]   # default: every case; dqn-paper and ppo under 10 minutes each on 2 cores, dqn about 20
    python benchmarks/bench_dagger.py --rewrite    # measure nothing: rewrite the summaries and DAGGER.md from dagger.json

bench_fidelity.py runs DAgger at one training seed. Its outcome on a value-based agent moves from run to run
(which round is kept, how often the kept wrapper ends in a state the agent never visits), so one run cannot say
whether a bound is met by the method or by the draw. Here, per example, on the same collected data, split and
prototypes: the default first fit and DAgger rounds at each training seed, then the kept wrapper drives the 30
evaluation episodes (wrap's seeds) with the black box labelling every state it visits, beside the black box's own
reward on those seeds. The first seed is bench_fidelity's.

Thirty episodes cannot check a 5% reward bound on an agent whose returns spread widely: the black box's own mean
moves by more than that from one 30 seeds to the next. So both also run LONG_RUN episodes (the 30 are its first),
and the bound is checked there too, with the wrapper's return minus the black box's paired by seed
(Trajectories.return_difference) and its standard error.

Every round's wrapper, kept or not, also drives the 30 evaluation episodes, to show whether meeting the bar's
agreement part decides whether the reward there meets the bound.

The DQN is measured with its example's manifest (four `confident` prototypes per action, as `pwconvert init` writes
for a value-based agent) and with manifest_paper.yaml (the paper's one `class_mean` prototype per action, the setup
bench_fidelity compares with the authors' loop): a wrapper with one prototype per action fits this agent's choices
on only part of its own training states. The cases measured replace their entries in dagger.json; DAGGER.md is
rewritten from it.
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

from bench_fidelity import EPISODES, _pct, _reward, _train, _warm_up, seed_spread  # noqa: E402
from common import EXAMPLES, example_data, machine, split_text, write_results  # noqa: E402

SEEDS = 5
LONG_RUN = 300
"""Episodes of the long run, from wrap's first evaluation seed: its first EPISODES are the evaluation's."""
CASES = {
    # key: (title, example, agent file, manifest file in the example's folder)
    "dqn": ("LunarLander-v3, DQN (SB3), the example's manifest: 4 prototypes per action", "lunarlander_dqn", "agent.zip", "manifest.yaml"),
    "dqn-paper": ("LunarLander-v3, DQN (SB3), manifest_paper.yaml: 1 class_mean prototype per action", "lunarlander_dqn", "agent.zip",
                  "manifest_paper.yaml"),
    "ppo": ("LunarLander-v3, PPO (SB3)", "lunarlander", "agent.zip", "manifest.yaml"),
}
REWARD_BOUND = 0.05
"""The issue's bound: the wrapper's mean reward within 5% of the black box's."""
POLICY_BAR = 0.99
"""The issue's on-policy agreement bar for a policy agent (PPO, A2C)."""
VALUE_BAR = (0.95, 0.97, 0.75)
"""The issue's bar for a value-based agent: exact on-policy agreement at least the first, or agreement within 1% of
the best action value at least the second with exact agreement at least the third."""


def _seed(data, seed: int, black_box) -> dict:
    from pwconvert.pipeline.attribution import attribute_rewards
    from pwconvert.pipeline.dagger import dagger, wrapper_policy

    manifest = replace(data.manifest, training=replace(data.manifest.training, seed=seed))
    first = _train(data, manifest.training)
    wrappers = []
    rounds = dagger(first, data.prototype_latents, data.weights, (), data.latents, data.targets, data.splits, manifest, data.black_box, data.actions,
                    agent_values=data.agent_values, on_measured=lambda _, trained: wrappers.append(trained.model))
    driven = long_run(wrapper_policy(rounds.trained.model, data.black_box, data.actions), data.manifest)
    evaluation, theirs = _first(driven, EPISODES), _first(black_box, EPISODES)
    split = attribute_rewards(data.manifest.env, lambda obs: data.black_box.act(obs, data.actions), evaluation, theirs) if data.actions.space.discrete else None
    on_policy = _scored(data, evaluation, theirs)
    every_round = []
    for model, measured in zip(wrappers, rounds.rounds):  # the kept wrapper has driven the evaluation episodes already
        if measured["round"] == rounds.kept:
            score = on_policy
        else:
            score = _scored(data, long_run(wrapper_policy(model, data.black_box, data.actions), data.manifest, EPISODES), theirs)
        every_round.append({"round": measured["round"], "measured": {key: measured[key] for key in ("value", "se", "near_tie", "per_episode") if key in measured},
                            "evaluation": score})
    return {"seed": seed, "kept_round": rounds.kept, "rounds": len(rounds.rounds), "held_out": rounds.trained.fidelity["test"],
            "training": rounds.trained.fidelity["train"],
            "seconds": first.seconds + sum(r.get("train_seconds", 0.0) for r in rounds.rounds),
            "on_policy": on_policy, "long_run": _scored(data, driven, black_box), "reward_attribution": split, "every_round": every_round}


def long_run(policy, manifest, episodes: int = LONG_RUN):
    """`policy`'s first `episodes` episodes from wrap's first evaluation seed (a run of EPISODES is the evaluation's)."""
    from pwconvert.pipeline.collect import run_episodes

    return run_episodes(manifest.env, policy, seed=manifest.evaluation.seed, episodes=episodes, num_envs=16, keep_obs=False)


def within_bound(reward: dict, black_box: dict) -> bool:
    """Whether a mean reward is within REWARD_BOUND of the black box's (return_stats of each)."""
    return reward["mean"] >= black_box["mean"] - REWARD_BOUND * abs(black_box["mean"])


def _first(visited, episodes: int):
    """The first `episodes` episodes of a run (rows are ordered by episode)."""
    rows = visited.episode < episodes
    cut = lambda array: None if array is None else array[rows]  # noqa: E731
    return replace(visited, actions=visited.actions[rows], episode=visited.episode[rows], step=visited.step[rows], rewards=cut(visited.rewards),
                   executed=cut(visited.executed), explored=cut(visited.explored),
                   extras={key: value[rows] for key, value in visited.extras.items()}, episode_seeds=visited.episode_seeds[:episodes],
                   episode_returns=visited.episode_returns[:episodes], episode_lengths=visited.episode_lengths[:episodes],
                   episode_complete=visited.episode_complete[:episodes])


def _scored(data, visited, black_box) -> dict:
    """The wrapper's agreement where it drove, its reward, and that reward minus the black box's, paired by seed."""
    from pwconvert.pipeline.fidelity import on_policy

    score = on_policy(data.actions.space, visited.actions, visited.extras["reference"], visited.extras["reference_outputs"], data.black_box.q_values)
    return {**score, "reward": visited.return_stats(), "reward_difference": visited.return_difference(black_box)}


def run(key: str) -> dict:
    """A case's per-seed rows, with the time and machine it was measured on (over_seeds sums them up)."""
    title, example, agent, manifest = CASES[key]
    _warm_up()
    data = example_data(example, agent, manifest_path=EXAMPLES / example / manifest)
    base = data.manifest.training.seed
    black_box = long_run(lambda obs: data.black_box.act(obs, data.actions), data.manifest)
    rows = []
    for k in range(SEEDS):
        print(f"{title}, training seed {base + k} ...", flush=True)
        rows.append(_seed(data, base + k, black_box))
    return {"measured": datetime.now(timezone.utc).isoformat(timespec="seconds"), "machine": machine(),
            "prototypes": len(data.prototype_latents), "black_box_reward": _first(black_box, EPISODES).return_stats(),
            "black_box_long_run": black_box.return_stats(), "seeds": rows}


def meets_agreement_bar(score: dict) -> bool:
    """Whether an on-policy score (fidelity.on_policy's) meets the issue's agreement bar: POLICY_BAR, or VALUE_BAR
    where the score has agreement up to near-ties."""
    if "near_tie" not in score:
        return score["value"] >= POLICY_BAR
    exact, near_tie, with_exact = VALUE_BAR
    return score["value"] >= exact or (score["near_tie"] >= near_tie and score["value"] >= with_exact)


STOPPING_RULES = (("per_episode", 2), ("per_episode", 1), ("per_episode", 3), ("pooled", 2), ("pooled", 3))
"""(what DAgger compares rounds by, patience) replayed on each case's measured rounds: pwconvert's rule first, then
other patiences, then the pooled figure DAgger compared by before."""


def replay(rounds: list[dict], statistic: str, patience: int, budget: int) -> tuple[int, int] | None:
    """(kept round, last round run) had DAgger compared `rounds`' measurements by `statistic` ("per_episode" or
    "pooled") with `patience`, as pipeline.dagger does; None where it would have run a round these did not measure.
    The wrappers are the same whatever the rule (a round's training does not depend on it), so this is what the rule
    would have kept."""
    from pwconvert.pipeline.fidelity import better, improved

    best, best_se, misses, kept = None, 0.0, 0, 0
    for r in rounds:
        measured = r["measured"] if statistic == "pooled" else r["measured"]["per_episode"]
        misses = 0 if improved("accuracy", measured["value"], measured["se"], best, best_se) else misses + 1
        if better("accuracy", measured["value"], best):
            best, best_se, kept = measured["value"], measured["se"], r["round"]
        if misses >= patience or r["round"] == budget or best == 1.0:
            return kept, r["round"]
    return None


def stopping_rules(seeds: list[dict], budget: int) -> list[dict]:
    """STOPPING_RULES replayed at every seed: each rule's kept and last rounds, and how its kept wrappers did on the
    evaluation episodes; rules that need a figure these rounds lack, or a round they did not run, are left out."""
    rules = []
    for statistic, patience in STOPPING_RULES:
        if statistic == "per_episode" and not all("per_episode" in r["measured"] for s in seeds for r in s["every_round"]):
            continue
        replayed = [replay(s["every_round"], statistic, patience, budget) for s in seeds]
        if None in replayed:
            continue
        chosen = [s["every_round"][kept] for s, (kept, _) in zip(seeds, replayed)]
        rules.append({"statistic": statistic, "patience": patience, "kept": [kept for kept, _ in replayed], "last": [last for _, last in replayed],
                      "on_policy": sum(r["evaluation"]["value"] for r in chosen) / len(chosen), "meets_bar": sum(r["meets_bar"] for r in chosen)})
    return rules


def over_seeds(case: dict, budget: int) -> dict:
    """`case` with, per seed, whether its reward meets the bound (over the evaluation's episodes and over the long
    run) and whether it meets the issue's whole bar (agreement and the evaluation's reward), the spread over seeds
    of each headline figure, and (with every round measured) the stopping rules replayed on DAgger's `budget`."""
    seeds = []
    for s in case["seeds"]:
        bound = within_bound(s["on_policy"]["reward"], case["black_box_reward"])
        seeds.append({**s, "within_bound": bound, "long_run_within_bound": within_bound(s["long_run"]["reward"], case["black_box_long_run"]),
                      "meets_bar": bound and meets_agreement_bar(s["on_policy"])})
    figures = {"on_policy": [s["on_policy"]["value"] for s in seeds], "reward": [s["on_policy"]["reward"]["mean"] for s in seeds],
               "long_run_reward": [s["long_run"]["reward"]["mean"] for s in seeds],
               "long_run_difference": [s["long_run"]["reward_difference"]["mean"] for s in seeds], "seconds": [s["seconds"] for s in seeds],
               "training": [s["training"] for s in seeds]}
    if "near_tie" in seeds[0]["on_policy"]:
        figures["near_tie"] = [s["on_policy"]["near_tie"] for s in seeds]
    spread = {key: seed_spread(values, mean="mean") for key, values in figures.items()}
    summary = {**case, "seeds": seeds, "over_seeds": {"count": len(seeds), "within_bound": sum(s["within_bound"] for s in seeds),
                                                      "long_run_within_bound": sum(s["long_run_within_bound"] for s in seeds),
                                                      "meets_bar": sum(s["meets_bar"] for s in seeds), **spread}}
    every = [r for s in seeds for r in s.get("every_round", [])]
    if every:
        for r in every:
            r["within_bound"] = within_bound(r["evaluation"]["reward"], case["black_box_reward"])
            r["meets_bar"] = r["within_bound"] and meets_agreement_bar(r["evaluation"])
        agreeing = [r for r in every if meets_agreement_bar(r["evaluation"])]
        differences = [r["evaluation"]["reward_difference"]["mean"] for r in agreeing]
        summary["every_round"] = {"wrappers": len(every), "meet_agreement_bar": len(agreeing), "of_them_within_bound": sum(r["within_bound"] for r in agreeing),
                                  "of_them_difference": {"min": min(differences), "max": max(differences)} if differences else None}
        summary["stopping_rules"] = stopping_rules(seeds, budget)
        if all("per_episode" in r["measured"] for r in every):  # how noisy each figure is, on the same rounds
            summary["measured_se"] = {"per_episode": float(np.mean([r["measured"]["per_episode"]["se"] for r in every])),
                                      "pooled": float(np.mean([r["measured"]["se"] for r in every]))}
    return summary


def _summary(spread: dict[str, float], show) -> str:
    """Mean ± standard error (min to max) over the seeds, each figure as `show` prints it."""
    return f"{show(spread['mean'])} ± {show(spread['standard_error'])} ({show(spread['min'])} to {show(spread['max'])})"


def _difference(stats: dict | None) -> str:
    return "n/a" if stats is None else f"{stats['mean']:+.1f} ± {stats['se']:.1f}"


def report(r: dict) -> str:
    lines = [
        "# DAgger over training seeds: how much one wrap's headline varies",
        "",
        "Rerun with `python benchmarks/bench_dagger.py [CASE ...]`; the cases: " + "; ".join(f"`{key}`, {title}" for key, (title, *_) in CASES.items()) + ". "
        f"Per training seed: the default first fit and DAgger rounds on the same collected data, split and prototypes; the kept wrapper "
        f"then drives the {r['episodes']} evaluation episodes, beside the black box on the same seeds, and goes on to {r['long_run']} "
        f"episodes in all (the black box too). A reward meets the bound when it is at least {100 * (1 - REWARD_BOUND):.0f}% of the black "
        f"box's mean over the same episodes. Rewards are means with their standard errors; \"minus the black box\" is the wrapper's return "
        "less the black box's, paired by seed, with the standard error of that paired mean; over the evaluation episodes it is split "
        "(`pwconvert evaluate --attribute`, pipeline.attribution) into what the black box itself returns after replaying the wrapper's episode "
        "through its first action that is not the black box's (\"first different action\") and what the wrapper's play after that adds "
        "(\"later play\"); \"not measured\": a case measured before the split existed. \"The bar\" is the issue's: on-policy "
        f"agreement at least {POLICY_BAR:.0%} for a policy agent; for a value-based one at least {VALUE_BAR[0]:.0%}, or at least "
        f"{VALUE_BAR[1]:.0%} within 1% of the best action value with exact agreement at least {VALUE_BAR[2]:.0%}; and the reward over the "
        f"{r['episodes']} evaluation episodes within the bound.",
    ]
    for name, c in r["cases"].items():
        value_based = "near_tie" in c["seeds"][0]["on_policy"]
        m = c["machine"]
        lines += ["", f"## {name}", "",
                  f"Measured {c['measured']} on {m['cpu']} ({m['cores']} cores), torch {m['torch']}; {c['prototypes']} prototypes in all. "
                  f"Black box: reward {_reward(c['black_box_reward'])} over the {r['episodes']} evaluation episodes, "
                  f"{_reward(c['black_box_long_run'])} over {r['long_run']}.", "",
                  f"| training seed | kept round of rounds run | training / held-out accuracy | on-policy accuracy | within 1% of best value | reward ({r['episodes']}) "
                  f"| minus the black box | of it | within 5% | reward ({r['long_run']}) | minus the black box | within 5% | training time | meets the bar |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for s in c["seeds"]:
            score, long = s["on_policy"], s["long_run"]
            tie = _pct(score["near_tie"]) if value_based else "-"
            lines.append(f"| {s['seed']} | {s['kept_round']} of {s['rounds'] - 1} | {_pct(s['training'])} / {_pct(s['held_out'])} | {_pct(score['value'])} | {tie} | "
                         f"{_reward(score['reward'])} | {_difference(score['reward_difference'])} | {split_text(s.get('reward_attribution'))} | "
                         f"{'yes' if s['within_bound'] else 'no'} | "
                         f"{_reward(long['reward'])} | {_difference(long['reward_difference'])} | {'yes' if s['long_run_within_bound'] else 'no'} | "
                         f"{s['seconds']:.1f} s | {'yes' if s['meets_bar'] else 'no'} |")
        spread = c["over_seeds"]
        number = lambda v: f"{v:.1f}"  # noqa: E731
        summary = [f"training accuracy {_summary(spread['training'], _pct)}", f"on-policy accuracy {_summary(spread['on_policy'], _pct)}"]
        if value_based:
            summary.append(f"within 1% of the best value {_summary(spread['near_tie'], _pct)}")
        summary += [f"reward over {r['episodes']} episodes {_summary(spread['reward'], number)}, within 5% at {spread['within_bound']} of "
                    f"{spread['count']} seeds",
                    f"reward over {r['long_run']} episodes {_summary(spread['long_run_reward'], number)} (minus the black box "
                    f"{_summary(spread['long_run_difference'], number)}), within 5% at {spread['long_run_within_bound']} of {spread['count']} seeds",
                    f"training time {_summary(spread['seconds'], number)} s", f"the bar met at {spread['meets_bar']} of {spread['count']} seeds"]
        lines += ["", f"Over the {spread['count']} seeds (mean ± standard error, min to max): {'; '.join(summary)}."]
        if "every_round" in c:
            lines += _every_round_table(c, r["episodes"], value_based)
        if c.get("stopping_rules"):
            lines += _stopping_rules_table(c["stopping_rules"], c.get("measured_se"))
    lines.append("")
    return "\n".join(lines)


def _stopping_rules_table(rules: list[dict], measured_se: dict | None) -> list[str]:
    """Which round each stopping rule would have kept on the rounds above."""
    lines = ["", "Stopping rules replayed on the rounds above: a rule decides only when the rounds end and which is kept, so on these "
             "measurements it keeps what it would have kept. \"Per episode\": the mean of a round's episodes' agreements, each episode "
             "weighing the same (pwconvert's); \"pooled\": over the round's states (pwconvert's before). A rule that would have gone "
             "on past the rounds measured here is left out.", "",
             "| rounds compared by | patience | last round run, per seed | kept round, per seed | on-policy accuracy of the kept (mean over seeds) | meets the bar |",
             "|---|---|---|---|---|---|"]
    for rule in rules:
        compared = "per episode" if rule["statistic"] == "per_episode" else "pooled"
        lines.append(f"| {compared} | {rule['patience']} | {', '.join(map(str, rule['last']))} | {', '.join(map(str, rule['kept']))} | "
                     f"{_pct(rule['on_policy'])} | {rule['meets_bar']} of {len(rule['kept'])} |")
    if measured_se:
        lines += ["", f"A round's standard error, averaged over every round above: {_pct(measured_se['per_episode'])} per episode, "
                  f"{_pct(measured_se['pooled'])} pooled (episodes as the units in both)."]
    return lines


def _every_round_table(c: dict, episodes: int, value_based: bool) -> list[str]:
    """Every DAgger round's wrapper (kept or not) on the evaluation episodes, and what they say about the bound."""
    e = c["every_round"]
    spread = "" if e["of_them_difference"] is None else (f", their reward minus the black box's from {e['of_them_difference']['min']:+.1f} to "
                                                         f"{e['of_them_difference']['max']:+.1f}")
    lines = ["", f"Every round's wrapper, kept or not, on the same {episodes} evaluation episodes: of {e['wrappers']} wrappers, "
             f"{e['meet_agreement_bar']} meet the bar's agreement part, and of those {e['of_them_within_bound']} meet the reward bound{spread}. "
             "\"DAgger measured\" is the round's own measurement on its few fresh episodes: first the mean of their agreements, "
             "each episode weighing the same, which picks the kept round and ends the rounds, then the agreement pooled over their states "
             "(in a case measured before DAgger compared rounds by the mean, the pooled figure alone, which did both).", "",
             "| training seed | round | kept | DAgger measured | on-policy accuracy | within 1% of best value | minus the black box | within 5% | meets the bar |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in c["seeds"]:
        for r in s.get("every_round", []):
            measured, score = r["measured"], r["evaluation"]
            pooled = [f"pooled {_pct(measured['value'])}"] if "per_episode" in measured else []
            within = [f"{_pct(measured['near_tie'])} within 1%"] if "near_tie" in measured else []
            seen = _pct(measured.get("per_episode", measured)["value"]) + (f" ({', '.join(pooled + within)})" if pooled + within else "")
            lines.append(f"| {s['seed']} | {r['round']} | {'yes' if r['round'] == s['kept_round'] else ''} | {seen} | {_pct(score['value'])} | "
                         f"{_pct(score['near_tie']) if value_based else '-'} | {_difference(score['reward_difference'])} | "
                         f"{'yes' if r['within_bound'] else 'no'} | {'yes' if r['meets_bar'] else 'no'} |")
    return lines


def _budget(key: str) -> int:
    """The case's DAgger round budget (its manifest's `training.dagger`)."""
    from pwconvert.manifest import load_manifest

    _, example, _, manifest = CASES[key]
    return load_manifest(EXAMPLES / example / manifest).training.dagger


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cases", nargs="*", metavar="CASE", help=", ".join(CASES))
    parser.add_argument("--rewrite", action="store_true", help="measure nothing: rewrite dagger.json's summaries and DAGGER.md from its stored seeds")
    args = parser.parse_args()
    keys = [] if args.rewrite else args.cases or list(CASES)
    if unknown := [key for key in keys if key not in CASES]:
        parser.error(f"unknown case {', '.join(unknown)}; the cases are {', '.join(CASES)}")
    path = HERE / "dagger.json"
    for key in keys or [None]:  # each case is written as soon as it is measured
        cases = json.loads(path.read_text())["cases"] if path.exists() else {}
        if key is not None:
            cases[CASES[key][0]] = run(key)
        results = {"episodes": EPISODES, "long_run": LONG_RUN, "policy_bar": POLICY_BAR, "value_bar": dict(zip(("exact", "near_tie", "with_exact"), VALUE_BAR)),
                   "cases": {title: over_seeds(cases[title], _budget(key)) for key, (title, *_) in CASES.items() if title in cases}}
        print(f"wrote {path} and {write_results(path, results, report)}", flush=True)


if __name__ == "__main__":
    main()
