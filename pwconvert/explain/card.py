"""The bundle's model card, `README.md`: what the agent does, its prototypes, fidelity and reward.

A YAML header as on model hubs, then text a person reads: the decision rule, every prototype with its
picture and weight, how closely the wrapper follows the black box, and how to run it.
"""

from __future__ import annotations

import json
import math
from typing import Any

import yaml


def score_text(stats: dict[str, Any] | None) -> str:
    if not stats or stats.get("mean") is None or math.isnan(stats["mean"]):
        return "n/a"
    return f"{stats['mean']:.2f} ± {stats['se']:.2f}"


def difference_text(stats: dict[str, Any] | None) -> str:
    """`-3.10 ± 1.20 (30 paired episodes)`: a return minus the black box's, paired by seed (Trajectories.return_difference)."""
    if not stats:
        return "n/a"
    return f"{stats['mean']:+.2f} ± {stats['se']:.2f} ({stats['episodes']} paired episodes)"


def split_figures(attribution: dict[str, Any]) -> tuple[str, str, str] | None:
    """A reward attribution (pipeline.attribution) as text: (first different action, later play, how many episodes
    differ); None where it is unavailable."""
    if "unavailable" in attribution:
        return None
    first, later = attribution["first_difference"], attribution["later_play"]
    return f"{first['mean']:+.2f} ± {first['se']:.2f}", f"{later['mean']:+.2f} ± {later['se']:.2f}", f"{attribution['differing']} of {attribution['episodes']} episodes differ"


def attribution_rows(attribution: dict[str, Any]) -> list[tuple[str, str]]:
    """(measure, value) rows of a reward attribution, for the CLI's table."""
    if (figures := split_figures(attribution)) is None:
        return [("reward difference attributed", f"unavailable: {attribution['unavailable']}")]
    first, later, differ = figures
    return [("of it: the black box's own play after the first different action", f"{first} ({differ})"), ("of it: the bundle's later play", later)]


def _split_text(attribution: dict[str, Any] | None) -> str:
    """`; of it, ... is the black box's own play after ...`: the card's words for a reward attribution."""
    if not attribution:
        return ""
    if (figures := split_figures(attribution)) is None:
        return f"; not split at the first different action: {attribution['unavailable']}"
    first, later, differ = figures
    return f"; of it, {first} is the black box's own play after the bundle's first different action ({differ}) and {later} the bundle's later play"


def dagger_figures(rounds: list[dict[str, Any]]) -> tuple[list[float], bool]:
    """Each DAgger round's figure as DAgger compared rounds, the mean over its episodes, and True; or, for rounds
    recorded before DAgger compared by it, the figure pooled over their states, and False."""
    compared = all("per_episode" in r for r in rounds)
    return [r["per_episode"]["value"] if compared else r["value"] for r in rounds], compared


def fidelity_text(value: float | None, metric: str) -> str:
    if value is None:
        return "n/a"
    return f"{100 * value:.2f}%" if metric == "accuracy" else f"{value:.4g}"


def on_policy_text(score: dict[str, Any]) -> str:
    """`89.54% ± 1.20%`: the on-policy figure, with its standard error (episodes as the units) where measured."""
    text = fidelity_text(score["value"], score["metric"])
    return f"{text} ± {fidelity_text(score['se'], score['metric'])}" if "se" in score else text


def worst_episodes_row(score: dict[str, Any], episodes: int) -> tuple[str, str] | None:
    """(measure, value): how much of the on-policy shortfall its worst episodes hold, and their seeds to replay them
    (pipeline.fidelity.worst_episodes); None where nothing falls short or it was not measured."""
    worst = score.get("worst_episodes")
    if not worst:
        return None
    metric = score["metric"]
    detail = "; ".join(f"seed {w['seed']}: {fidelity_text(w['value'], metric)} over {w['states']} states" for w in worst)
    if metric == "accuracy":  # counts: a handful of disagreements in all is not a pattern
        held, total = (round(sum((1 - w["value"]) * w["states"] for w in worst)), round((1 - score["value"]) * score["states"]))
        return f"its disagreements in its {len(worst)} worst of {episodes} episodes", f"{held} of {total} ({detail})"
    return (f"its squared error in its {len(worst)} worst of {episodes} episodes",
            f"{100 * sum(w['share'] for w in worst):.0f}% ({detail})")


def render_model_card(meta: dict[str, Any]) -> str:
    fid = meta["metrics"]["fidelity"]
    metric = fid["metric"]
    evaluation = meta["metrics"].get("evaluation") or {}
    env_id = meta["env"]["id"]
    header = {
        "library_name": "pwconvert",
        "tags": ["reinforcement-learning", "interpretability", "prototype-wrapper-network", "onnx", env_id],
        "pipeline_tag": "reinforcement-learning",
        "metrics": [{"name": f"{metric} vs black box (held-out episodes)", "value": round(fid["test"], 6)}],
    }
    if "on_policy" in fid:
        header["metrics"].insert(0, {"name": f"{metric} vs black box (states the bundle visits)", "value": round(fid["on_policy"], 6)})
    if evaluation.get("pwnet"):
        header["metrics"].append({"name": f"mean episode reward ({evaluation['episodes']} episodes)", "value": round(evaluation["pwnet"]["mean"], 4)})
    header["model-index"] = model_index(meta)
    discrete = meta["action_space"]["type"] == "discrete"
    rule = (
        "For each action, a' = Σ W' · similarity to that action's prototypes; the agent takes the action with the largest a'."
        if discrete
        else "For each action dimension, a' = Σ W' · similarity to its prototypes, passed through the dimension's activation and clipped to the action bounds."
    )
    lines = [
        "---",
        yaml.safe_dump(header, sort_keys=False).rstrip(),
        "---",
        "",
        f"# {meta['name']}: an interpretable {env_id} agent",
        "",
        f"A Prototype-Wrapper Network (PW-Net) made by pwconvert {meta['pwconvert_version']} around a "
        f"{meta['source_agent']['format']} black box (`{meta['source_agent']['file']}`). Every decision is explained by "
        "construction: the agent acts because the current state looks like one of the prototype states below.",
        "",
        f"**Decision rule.** {rule} Similarity is log((d² + 1)/(d² + ε)) with ε = {meta['model']['similarity_eps']:g}, "
        f"at most {meta['model']['max_similarity']:.3f} (the state *is* the prototype).",
        "",
        "## Prototypes",
        "",
        "![prototype sheet: each action's prototypes with their weights](sheet.png)",
        "",
        "The same, with fidelity and reward, as one page: [report.html](report.html).",
        "",
        *replay_lines(meta),
        "| # | action | prototype | W' | how chosen | black box's confidence there (percentile among its action's states) |",
        "|---|---|---|---|---|---|",
    ]
    for i, proto in enumerate(meta["prototypes"]):
        action = meta["actions"][proto["action"]]["name"]
        lines.append(f"| {i} | {action} | {proto['name']} | {proto['weight']:+g} | `{describe_selection(proto)}` | {confidence_text(proto)} |")
    lines.append("")
    cautions = list(dict.fromkeys(w for proto in meta["prototypes"] for w in proto.get("warnings") or ()))
    lines += [*(f"- **warning**: {w}" for w in cautions), *([""] if cautions else [])]
    for i, proto in enumerate(meta["prototypes"]):
        action = meta["actions"][proto["action"]]["name"]
        lines += [f"### {i}. {proto['name']} → {action} (W' {proto['weight']:+g})", "", f"![{proto['name']}]({proto['image']})", ""]
    lines += [
        "## Fidelity and reward",
        "",
        FIDELITY_NOTE,
        "",
        "| measure | value |",
        "|---|---|",
        *(f"| {name} | {value} |" for name, value in fidelity_rows(meta)),
    ]
    latest = meta["metrics"].get("evaluate")
    if latest:
        line = f"Latest `pwconvert evaluate` ({latest['episodes']} episodes from seed {latest['seed']}): reward {score_text(latest['bundle_reward'])}"
        if latest.get("black_box_reward"):
            line += f" against the black box's {score_text(latest['black_box_reward'])}"
            if "reward_difference" in latest:
                line += f" (paired by seed, this bundle minus the black box: {difference_text(latest['reward_difference'])}{_split_text(latest.get('reward_attribution'))})"
            line += f"; {latest['fidelity']['metric']} {on_policy_text(latest['fidelity'])} on the visited states"
        lines += ["", line + "."]
    familiarity = meta.get("familiarity")
    if familiarity:
        lines += [
            "",
            "## Unfamiliar states",
            "",
            f"A state whose mean similarity to the prototypes is below {familiarity['threshold']:.3f} is flagged unfamiliar "
            f"(calibrated on {familiarity['calibration_states']} held-out states to flag at most {100 * familiarity['target_rate']:.0f}% "
            "of in-distribution states); `bundle.explain(obs).unfamiliar` and `pwconvert explain` report it.",
        ]
        if evaluation.get("unfamiliar_rate") is not None:
            lines.append(f"In the {evaluation['episodes']} evaluation episodes, {100 * evaluation['unfamiliar_rate']:.1f}% of the visited states were flagged.")
    lines += [
        "",
        "## Use it",
        "",
        "```python",
        "from pwconvert.runtime import Bundle  # numpy + onnxruntime only",
        f'bundle = Bundle.load("{meta["name"]}.pwnet")',
        "action = bundle.act(obs)          # what env.step takes",
        "why = bundle.explain(obs)         # similarities, contributions W' * sim, deciding prototype",
        "```",
        "",
        "Or with onnxruntime alone: `model.onnx` takes `obs` (float32, [batch, "
        + ", ".join(str(d) for d in meta["observation_space"]["shape"])
        + "]) and returns `action`, `action_values` and `similarities` (prototype order as above).",
        "",
        "## Provenance",
        "",
        f"- black box: `{meta['source_agent']['file']}` ({meta['source_agent']['format']}), sha256 `{meta['source_agent']['sha256']}`, "
        f"latent z = {latent_text(meta['source_agent'])}, latent size {meta['source_agent']['latent_size']}",
        f"- data: {meta['data']['episodes']} episodes, {meta['data']['states']} states, seed {meta['data']['seed']}; "
        f"split by {meta['data']['split']['unit']}{exploration_text(meta)}",
        *(f"- **warning**: {w}" for w in meta["data"].get("warnings") or ()),
        f"- training: {training_text(meta['training'])}, batch {meta['training']['batch_size']}, "
        f"lr {meta['training']['lr']:g}, prototype size {meta['training']['prototype_size']}, seed {meta['training']['seed']}",
        f"- validate with `pwconvert validate {meta['name']}.pwnet`",
        "",
    ]
    return "\n".join(lines)


def _reward_text(stats: dict[str, Any]) -> str:
    """`500.00 +/- 0.00`: mean and standard deviation, the form the Hugging Face RL leaderboard parses."""
    return f"{stats['mean']:.2f} +/- {stats['std']:.2f}" if "std" in stats else f"{stats['mean']:.2f}"


def model_index(meta: dict[str, Any]) -> list[dict[str, Any]]:
    """The Hugging Face `model-index`: one reinforcement-learning result on the env id, with the bundle's reward
    (wrap's evaluation episodes), the black box's on the same seeds, and the fidelity to the black box."""
    fid, evaluation, env_id = meta["metrics"]["fidelity"], meta["metrics"].get("evaluation") or {}, meta["env"]["id"]
    metric = fid["metric"]
    metrics = []
    if evaluation.get("pwnet"):
        metrics.append({"type": "mean_reward", "value": _reward_text(evaluation["pwnet"]), "name": "mean_reward", "verified": False})
    if evaluation.get("black_box"):
        metrics.append({"type": "mean_reward", "value": _reward_text(evaluation["black_box"]), "name": "mean_reward of the black box (same seeds)", "verified": False})
    if "on_policy" in fid:
        metrics.append({"type": metric, "value": round(fid["on_policy"], 6), "name": f"fidelity: {metric} vs the black box on the states the bundle visits", "verified": False})
    metrics.append({"type": metric, "value": round(fid["test"], 6), "name": f"fidelity: {metric} vs the black box on held-out episodes", "verified": False})
    task = {"type": "reinforcement-learning", "name": "reinforcement-learning"}
    return [{"name": meta["name"], "results": [{"task": task, "dataset": {"name": env_id, "type": env_id}, "metrics": metrics}]}]


def render_results(meta: dict[str, Any]) -> str:
    """`results.json` as RL Baselines3 Zoo writes it beside an agent (mean_reward, std_reward, n_eval_episodes,
    is_deterministic), from wrap's evaluation episodes, with the black box's reward and the fidelity added."""
    fid, evaluation = meta["metrics"]["fidelity"], meta["metrics"].get("evaluation") or {}
    ours, theirs = evaluation.get("pwnet") or {}, evaluation.get("black_box") or {}
    results = {
        "env_id": meta["env"]["id"],
        "mean_reward": ours.get("mean"),
        "std_reward": ours.get("std"),
        "n_eval_episodes": ours.get("episodes"),
        "is_deterministic": not evaluation.get("epsilon") if evaluation else None,
        "eval_seed": evaluation.get("seed"),
        "black_box": {"mean_reward": theirs.get("mean"), "std_reward": theirs.get("std"), "n_eval_episodes": theirs.get("episodes")},
        "fidelity": {"metric": fid["metric"], "on_policy": fid.get("on_policy"), "held_out": fid["test"]},
    }
    return json.dumps(results, indent=2) + "\n"


def replay_lines(meta: dict[str, Any]) -> list[str]:
    """The recorded episode, where the bundle carries one: the interactive viewer and the movie."""
    replay = meta.get("replay")
    if not replay:
        return []
    ending = "until the episode ended" if replay["ended"] else f"its first {replay['steps']} steps"
    return [
        f"**Watch it decide.** One episode (seed {replay['seed']}, {ending}, return {replay['return']:.2f}), step by step with "
        f"the action, the similarity to every prototype and the familiarity flag: [{replay['viewer']}]({replay['viewer']}) "
        f"(interactive, works offline) and [{replay['movie']}]({replay['movie']}).",
        "",
    ]


def exploration_text(meta: dict[str, Any]) -> str:
    """`; epsilon 0.05 while collecting (labels: the black box's greedy action), 0.05 in evaluation; 30 distinct episodes`."""
    data, evaluation = meta["data"], meta["metrics"].get("evaluation") or {}
    parts = []
    if data.get("epsilon"):
        parts.append(f"epsilon {data['epsilon']:g} while collecting (labels: the black box's greedy action)")
    if evaluation.get("epsilon"):
        parts.append(f"epsilon {evaluation['epsilon']:g} in the evaluation episodes (the same random actions for the bundle and the black box)")
    if "distinct_episodes" in data:
        parts.append(f"{data['distinct_episodes']} distinct episodes")
    return "".join(f"; {p}" for p in parts)


def confidence_text(proto: dict[str, Any]) -> str:
    """`91`: the share of the action's visited states where the black box was at most as sure as at the prototype."""
    rank = proto.get("confidence_percentile")
    return "-" if rank is None else f"{100 * rank:.0f}"


def describe_selection(proto: dict[str, Any]) -> str:
    selection = proto["selection"]
    text = ", ".join(f"{k}: {v}" for k, v in selection.items())
    if proto.get("dataset_index") is not None:
        text += f" → state #{proto['dataset_index']} (episode {proto['episode']}, step {proto['step']})"
    return text


def latent_text(source: dict[str, Any]) -> str:
    """Where z comes from: the input of the head layer, or the output of the layer named by agent.latent."""
    if source.get("head") is None:
        return f"output of `{source.get('latent')}` (agent.latent)"
    return f"input of the head layer `{source['head']}`"


FIDELITY_NOTE = (
    "Fidelity is measured against the black box's own action. The headline is on the states this bundle visits when it "
    "drives (the evaluation episodes, each state labelled by the black box), where its explanations are used; the "
    "held-out figure is on black-box episodes the heads never saw."
)


def fidelity_rows(meta: dict[str, Any]) -> list[tuple[str, str]]:
    """(measure, value) rows, the on-policy headline first; shared by the model card and the report."""
    fid = meta["metrics"]["fidelity"]
    metric = fid["metric"]
    evaluation = meta["metrics"].get("evaluation") or {}
    rows = []
    if evaluation.get("on_policy"):
        score = evaluation["on_policy"]
        rows.append((f"**{metric} vs black box on the states this bundle visits** ({score['states']} states)", f"**{on_policy_text(score)}**"))
        if "near_tie" in score:
            rows.append((f"its action within {100 * score['near_tie_margin']:.0f}% of the black box's best action value", fidelity_text(score["near_tie"], "accuracy")))
        if worst := worst_episodes_row(score, evaluation["episodes"]):
            rows.append(worst)
    rows += [
        (f"{metric} vs black box, held-out black-box episodes", fidelity_text(fid.get("test"), metric)),
        (f"{metric} vs black box, training episodes", fidelity_text(fid.get("train"), metric)),
    ]
    if evaluation.get("pwnet"):
        explored = f", epsilon {evaluation['epsilon']:g}" if evaluation.get("epsilon") else ""
        rows += [
            (f"reward, this bundle ({evaluation['episodes']} episodes{explored})", score_text(evaluation["pwnet"])),
            ("reward, black box (same seeds" + (", same random actions)" if explored else ")"), score_text(evaluation.get("black_box"))),
        ]
        if "reward_difference" in evaluation:
            rows.append(("reward, this bundle minus the black box (paired by seed)", difference_text(evaluation["reward_difference"])))
    dagger = meta["metrics"].get("dagger") or {}
    if len(dagger.get("rounds", [])) > 1:
        figures, compared = dagger_figures(dagger["rounds"])
        path = " → ".join(fidelity_text(value, metric) for value in figures)
        how = ", the mean over its episodes" if compared else ""
        rows.append((f"DAgger: on-policy {metric} per round{how} (round {dagger['kept_round']} kept)", path))
    return rows


def _polish_text(polished: dict[str, Any] | None) -> str:
    """`, L-BFGS polish on the 3150 states fitted worst (30 iterations)`, or what of it was undone and why."""
    if not polished:
        return ""
    kept, tried = polished["iterations"], polished.get("tried", polished["iterations"])
    if not polished["kept"]:
        outcome = "undone: the training loss did not fall"
    elif kept < tried:
        outcome = f"{kept} iterations kept; the {tried - kept} after them undone: they did not lower the training loss"
    else:
        outcome = f"{kept} iterations"
    return f", L-BFGS polish on the {polished['rows']} states fitted worst ({outcome})"


def training_text(training: dict[str, Any]) -> str:
    """`70 epochs (stopped: patience; best 55)`, the polish, what the heads learned, and the DAgger setting."""
    run = training.get("epochs_run", training.get("epochs"))
    why = f"stopped: {training['stopped']}; " if training.get("stopped") else ""
    tau = training.get("value_targets_temperature")
    learned = f", learning the agent's action values (softmax at temperature {tau:.3g})" if tau else ""
    polish = _polish_text(training.get("polished"))
    dagger = f", then up to {training['dagger']} DAgger rounds" if training.get("dagger") else ""
    return f"{run} epochs ({why}best {training['best_epoch']}){polish}{learned}{dagger}"
