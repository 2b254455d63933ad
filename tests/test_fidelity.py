"""On-policy fidelity measures: exact agreement, and agreement up to near-ties for value-based agents."""

from __future__ import annotations

import numpy as np
import pytest

from pwconvert.pipeline.fidelity import near_tie_agreement, on_policy
from pwconvert.spaces import ActionSpace


def test_near_ties_count_within_one_percent_of_the_best_value() -> None:
    values = np.array([[10.0, 9.95, 5.0], [10.0, 9.8, 5.0], [-10.0, -10.05, -20.0], [0.0, 0.0, -1.0]])
    assert near_tie_agreement(values, np.array([1, 1, 1, 1])) == pytest.approx(3 / 4)  # 9.8 is 2% below 10
    assert near_tie_agreement(values, np.array([0, 0, 0, 0])) == 1.0  # the best action is always within
    assert near_tie_agreement(values, np.array([2, 2, 2, 2])) == 0.0
    assert near_tie_agreement(values, np.array([3, 3, 3, 3]), start=2) == pytest.approx(3 / 4)  # actions 2.. are indices 0..


def test_on_policy_reports_near_ties_only_for_value_based_discrete_agents() -> None:
    space = ActionSpace("discrete", 3)
    outputs = np.array([[1.0, 0.999, 0.0], [0.0, 1.0, 0.0]])
    chosen, reference = np.array([1, 1]), np.array([0, 1])
    value_based = on_policy(space, chosen, reference, outputs, q_values=True)
    assert value_based["value"] == 0.5 and value_based["near_tie"] == 1.0 and value_based["states"] == 2
    assert "near_tie" not in on_policy(space, chosen, reference, outputs, q_values=False)


def test_the_worst_episodes_hold_the_most_disagreements_and_name_their_seeds() -> None:
    from pwconvert.pipeline.fidelity import worst_episodes

    space = ActionSpace("discrete", 2)
    episode = np.repeat([0, 1, 2, 3], [10, 100, 5, 20])
    reference = np.zeros(len(episode), np.int64)
    chosen = reference.copy()
    chosen[np.flatnonzero(episode == 0)[:1]] = 1  # 1 of 10 wrong
    chosen[np.flatnonzero(episode == 1)[:40]] = 1  # 40 of 100: the long episode holds most of the shortfall
    chosen[np.flatnonzero(episode == 3)[:2]] = 1  # 2 of 20
    seeds = np.array([7, 8, 9, 10])
    score = on_policy(space, chosen, reference, None, q_values=False, episode=episode, seeds=seeds)
    worst = score["worst_episodes"]
    assert [w["seed"] for w in worst] == [8, 10, 7]  # most first
    assert [w["states"] for w in worst] == [100, 20, 10]
    assert [w["value"] for w in worst] == pytest.approx([0.6, 0.9, 0.9])
    assert [w["share"] for w in worst] == pytest.approx([40 / 43, 2 / 43, 1 / 43])
    terms = space.fidelity_terms(chosen, reference)
    assert [w["seed"] for w in worst_episodes(terms, "accuracy", episode, seeds, count=4)] == [8, 10, 7]  # seed 9's has no shortfall
    assert "worst_episodes" not in on_policy(space, chosen, reference, None, q_values=False, episode=episode)  # no seeds: not measured
    assert worst_episodes(np.ones(len(episode)), "accuracy", episode, seeds) == []  # nothing falls short

    continuous = ActionSpace("box", 1, low=np.array([-1.0]), high=np.array([1.0]))
    errors = on_policy(continuous, np.array([[0.0], [0.5], [0.1]]), np.zeros((3, 1)), None, q_values=False,
                       episode=np.array([0, 0, 1]), seeds=np.array([3, 4]))["worst_episodes"]
    assert [w["seed"] for w in errors] == [3, 4] and [w["share"] for w in errors] == pytest.approx([0.25 / 0.26, 0.01 / 0.26])
    assert errors[0]["value"] == pytest.approx(0.125)  # that episode's own MSE


def test_the_card_shows_the_standard_error_and_the_worst_episodes() -> None:
    from pwconvert.explain.card import fidelity_rows

    score = {"metric": "accuracy", "value": 92 / 135, "states": 135, "se": 0.012,  # 43 disagreements, 41 of them in two episodes
             "worst_episodes": [{"seed": 8, "states": 100, "value": 0.6, "share": 40 / 43}, {"seed": 7, "states": 10, "value": 0.9, "share": 1 / 43}]}
    meta = {"metrics": {"fidelity": {"metric": "accuracy", "test": 0.95, "train": 0.97}, "evaluation": {"episodes": 4, "on_policy": score}}}
    rows = dict(fidelity_rows(meta))
    assert rows["**accuracy vs black box on the states this bundle visits** (135 states)"] == "**68.15% ± 1.20%**"
    assert rows["its disagreements in its 2 worst of 4 episodes"] == "41 of 43 (seed 8: 60.00% over 100 states; seed 7: 90.00% over 10 states)"
    meta["metrics"]["evaluation"]["on_policy"] = {**score, "metric": "mse", "value": 0.02, "se": 0.001,
                                                  "worst_episodes": [{"seed": 8, "states": 100, "value": 0.05, "share": 0.75}]}
    meta["metrics"]["fidelity"]["metric"] = "mse"
    rows = dict(fidelity_rows(meta))
    assert rows["**mse vs black box on the states this bundle visits** (135 states)"] == "**0.02 ± 0.001**"
    assert rows["its squared error in its 1 worst of 4 episodes"] == "75% (seed 8: 0.05 over 100 states)"
    del score["se"], score["worst_episodes"]
    meta["metrics"]["evaluation"]["on_policy"], meta["metrics"]["fidelity"]["metric"] = score, "accuracy"
    rows = dict(fidelity_rows(meta))
    assert rows["**accuracy vs black box on the states this bundle visits** (135 states)"] == "**68.15%**"
    assert not any("worst" in label for label in rows)
