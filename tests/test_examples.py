"""The bundled examples, wrapped with their own manifests, reach the fidelity and reward the issues ask for."""

from __future__ import annotations

import json

import pytest
from conftest import LUNARLANDER, ROOT

from pwconvert.pipeline.validate import validate_bundle


def test_lunarlander_sb3_example(lunarlander_wrap) -> None:
    """The paper: PW-Net 216.94 against the black box's 212.94, accuracy 97.63%."""
    result = lunarlander_wrap
    evaluation = result.evaluation
    assert evaluation["episodes"] == 30
    assert evaluation["pwnet"]["mean"] >= 0.95 * evaluation["black_box"]["mean"]
    assert evaluation["black_box"]["mean"] >= 200  # a competent black box, or the comparison means little
    assert evaluation["fidelity_on_visited"] >= 0.97
    assert result.fidelity["test"] >= 0.97
    meta = json.loads((result.bundle / "bundle.json").read_text())
    assert meta["source_agent"]["format"] == "sb3" and meta["source_agent"]["head"] == "action_net"
    assert validate_bundle(result.bundle, agent=LUNARLANDER / "agent.zip", episodes=5).passed


def test_cartpole_example_meets_the_paper(example_wrap) -> None:
    """The paper: 200/200 and 98.69%; here the black box scores 500, the maximum of CartPole-v1."""
    evaluation = example_wrap.evaluation
    assert evaluation["pwnet"]["mean"] >= 0.97 * evaluation["black_box"]["mean"]
    assert example_wrap.fidelity["test"] >= 0.985
    export = example_wrap.export  # wrap raises if the graph is beyond tolerance; this checks what the check covered
    assert export.states >= 1000 and set(export.max_abs_diff) == {"similarities", "action_values", "contributions", "familiarity"}
    assert max(export.max_abs_diff.values()) < 1e-4  # a fixed bound, not the tolerance that widens near prototypes


# A minute or more: out of the default run. `python benchmarks/bench_examples.py pendulum` wraps the example in full,
# and test_sb3's SAC and TD3 cases and test_cli's continuous run keep continuous wraps in the default run.
@pytest.mark.slow
def test_pendulum_continuous_example(tmp_path) -> None:
    """SAC with tanh squashing and unscaling: the wrapper learns the action before unscaling, in [-1, 1]."""
    from pwconvert.pipeline.wrap import wrap

    folder = ROOT / "examples" / "pendulum"
    result = wrap(folder / "agent.zip", folder / "manifest.yaml", tmp_path)
    evaluation = result.evaluation
    assert result.metric == "mse" and result.fidelity["test"] < 0.05
    reward, black_box = evaluation["pwnet"], evaluation["black_box"]
    assert abs(reward["mean"] - black_box["mean"]) <= max(black_box["se"], 0.02 * abs(black_box["mean"]))
    assert black_box["mean"] >= -200  # a competent black box


# Four minutes: out of the default run. `python benchmarks/bench_examples.py lunarlander_dqn` wraps the example in
# full and bench_dagger's `dqn` case measures it at five training seeds; test_dagger keeps DAgger in the default run.
@pytest.mark.slow
def test_lunarlander_dqn_example_meets_the_value_based_bar(tmp_path) -> None:
    """Issue 13's bar for a value-based agent, at the manifest's own training seed: on-policy agreement >= 95%, or
    >= 97% within 1% of the best Q-value with >= 75% exact; reward within 5% of the black box's over 30 episodes."""
    from pwconvert.pipeline.wrap import wrap

    folder = ROOT / "examples" / "lunarlander_dqn"
    result = wrap(folder / "agent.zip", folder / "manifest.yaml", tmp_path)
    evaluation = result.evaluation
    score = evaluation["on_policy"]
    assert evaluation["episodes"] == 30 and evaluation["black_box"]["mean"] >= 200  # a competent black box
    assert score["value"] >= 0.95 or (score["near_tie"] >= 0.97 and score["value"] >= 0.75), score
    assert evaluation["pwnet"]["mean"] >= evaluation["black_box"]["mean"] - 0.05 * abs(evaluation["black_box"]["mean"])
    assert validate_bundle(result.bundle, agent=folder / "agent.zip", episodes=5).passed
