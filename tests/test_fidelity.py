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
