"""Hub conventions: the model card's `model-index` (Hugging Face) and results.json (RL Baselines3 Zoo), checked
against the figures bundle.json records."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path
from typing import Any

import yaml

from pwconvert.explain.card import render_model_card, render_results
from pwconvert.runtime import Bundle


def card_header(card: str) -> dict[str, Any]:
    found = re.match(r"---\n(.*?)\n---\n", card, re.S)
    assert found is not None, "the model card has no YAML header"
    return yaml.safe_load(found.group(1))


def reward(value: str) -> tuple[float, float]:
    mean, std = re.fullmatch(r"(-?[\d.]+) \+/- ([\d.]+)", value).groups()
    return float(mean), float(std)


def test_the_model_index_carries_reward_and_fidelity(example_wrap) -> None:
    meta = Bundle.load(example_wrap.bundle).meta
    header = card_header((example_wrap.bundle / "README.md").read_text())
    (entry,) = header["model-index"]
    assert entry["name"] == meta["name"]
    (result,) = entry["results"]
    assert result["task"]["type"] == "reinforcement-learning"
    assert result["dataset"] == {"name": "CartPole-v1", "type": "CartPole-v1"}
    metrics = {m["name"]: m for m in result["metrics"]}
    evaluation, fidelity = meta["metrics"]["evaluation"], meta["metrics"]["fidelity"]
    ours = reward(metrics["mean_reward"]["value"])
    assert metrics["mean_reward"]["type"] == "mean_reward"
    assert ours == (round(evaluation["pwnet"]["mean"], 2), round(evaluation["pwnet"]["std"], 2))
    assert reward(metrics["mean_reward of the black box (same seeds)"]["value"]) == (round(evaluation["black_box"]["mean"], 2), round(evaluation["black_box"]["std"], 2))
    visited = metrics["fidelity: accuracy vs the black box on the states the bundle visits"]
    held_out = metrics["fidelity: accuracy vs the black box on held-out episodes"]
    assert visited["type"] == held_out["type"] == "accuracy"
    assert abs(visited["value"] - fidelity["on_policy"]) < 1e-6 and abs(held_out["value"] - fidelity["test"]) < 1e-6
    assert all(m["verified"] is False for m in result["metrics"])


def test_results_json_is_rl_zoo_shaped(example_wrap) -> None:
    meta = Bundle.load(example_wrap.bundle).meta
    results = json.loads((example_wrap.bundle / "results.json").read_text())
    ours = meta["metrics"]["evaluation"]["pwnet"]
    assert results["mean_reward"] == ours["mean"] and results["std_reward"] == ours["std"]
    assert results["n_eval_episodes"] == ours["episodes"] == meta["metrics"]["evaluation"]["episodes"]
    assert results["is_deterministic"] is True and results["env_id"] == meta["env"]["id"]
    assert results["black_box"]["mean_reward"] == meta["metrics"]["evaluation"]["black_box"]["mean"]
    assert results["fidelity"] == {"metric": "accuracy", "on_policy": meta["metrics"]["fidelity"]["on_policy"], "held_out": meta["metrics"]["fidelity"]["test"]}
    assert "results.json" in meta["files"]


def test_a_bundle_without_evaluation_reports_fidelity_only(example_wrap) -> None:
    meta = copy.deepcopy(Bundle.load(example_wrap.bundle).meta)
    meta["metrics"]["evaluation"] = None  # evaluation.episodes: 0
    del meta["metrics"]["fidelity"]["on_policy"]
    (result,) = card_header(render_model_card(meta))["model-index"][0]["results"]
    assert [m["type"] for m in result["metrics"]] == ["accuracy"]
    results = json.loads(render_results(meta))
    assert results["mean_reward"] is None and results["n_eval_episodes"] is None and results["fidelity"]["on_policy"] is None


def test_evaluate_keeps_the_hub_files_in_step(bundle_copy: Path) -> None:
    """`pwconvert evaluate` re-renders the card and results.json and re-hashes them: the bundle still loads."""
    from pwconvert.pipeline.evaluate import evaluate_bundle

    evaluate_bundle(bundle_copy, episodes=2)
    meta = Bundle.load(bundle_copy).meta
    assert card_header((bundle_copy / "README.md").read_text())["model-index"][0]["name"] == meta["name"]
    assert json.loads((bundle_copy / "results.json").read_text())["mean_reward"] == meta["metrics"]["evaluation"]["pwnet"]["mean"]
