"""evaluate --attribute: the black box replayed into the bundle's episode after its first different action."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import EXAMPLE_AGENT, LUNARLANDER
from typer.testing import CliRunner

import pwconvert.pipeline.attribution as attribution
from pwconvert.agents import load_black_box
from pwconvert.cli.app import app
from pwconvert.manifest import load_manifest
from pwconvert.pipeline.collect import labelled, run_episodes
from pwconvert.pipeline.envs import make_env, spaces_of
from pwconvert.pipeline.validate import validate_bundle
from pwconvert.schema_validation import schema_errors

FLIP_EVERY = 250
"""The flipping policy takes another action than the black box on every 250th state it meets (about one per episode)."""


def _lunarlander():
    manifest = load_manifest(LUNARLANDER / "manifest.yaml")
    observation, space = spaces_of(make_env(manifest.env), manifest.env)
    black_box = load_black_box(LUNARLANDER / "agent.zip", manifest.agent, observation)
    actions = black_box.action_map(space)
    return manifest.env, (lambda obs: black_box.act(obs, actions)), black_box, actions


def _flipping(policy):
    """The black box, but on every FLIP_EVERY-th state one action up (one environment, so states come in order)."""
    calls = [0]

    def act(obs):
        chosen, extras = policy(obs)
        calls[0] += 1
        if calls[0] % FLIP_EVERY == 0:
            chosen = (chosen + 1) % 4
        return chosen, extras

    return act


@pytest.mark.parametrize("epsilon", [0.0, 0.1])
def test_an_episode_with_one_different_action_is_all_the_black_boxs_own_play_after_it(epsilon: float) -> None:
    env, theirs_policy, black_box, actions = _lunarlander()
    ours = run_episodes(env, labelled(_flipping(theirs_policy), black_box, actions), seed=77, episodes=4, num_envs=1, keep_obs=False, epsilon=epsilon)
    theirs = run_episodes(env, theirs_policy, seed=77, episodes=4, num_envs=1, keep_obs=False, epsilon=epsilon)
    result = attribution.attribute_rewards(env, theirs_policy, ours, theirs)
    assert schema_errors({"pwconvert_evaluation": 1, "bundle": "b", "env": env.id, "episodes": 4, "seed": 77, "states": len(ours), "bundle_reward": {"mean": 0, "se": 0, "returns": [0.0]},
                          "unfamiliar_rate": None, "agent": {"file": "a", "sha256": "0" * 64, "is_source": True}, "black_box_reward": {"mean": 0, "se": 0, "returns": [0.0]},
                          "fidelity": {"metric": "accuracy", "value": 1.0, "states": len(ours), "on": "s"}, "reward_attribution": result}, "evaluation") == []
    different = (ours.actions != ours.extras["reference"]) & (~ours.explored if ours.explored is not None else True)
    flips = np.bincount(ours.episode[different], minlength=4)
    records = {r["episode"]: r for r in result["per_episode"]}
    assert sorted(records) == list(np.flatnonzero(flips)) and result["differing"] == len(records)
    single = [e for e in records if flips[e] == 1]
    assert single, "the flipping policy should leave at least one episode with a single different action"
    for e in single:  # after its one flip the policy is the black box, so the replayed black box returns what it did
        assert records[e]["black_box_after"] == records[e]["bundle_return"] != records[e]["black_box_return"]
    assert result["first_difference"]["mean"] + result["later_play"]["mean"] == pytest.approx(ours.return_difference(theirs)["mean"])


def test_an_environment_that_does_not_repeat_itself_gets_no_split(monkeypatch: pytest.MonkeyPatch) -> None:
    env, theirs_policy, black_box, actions = _lunarlander()
    ours = run_episodes(env, labelled(_flipping(theirs_policy), black_box, actions), seed=77, episodes=2, num_envs=1, keep_obs=False)
    theirs = run_episodes(env, theirs_policy, seed=77, episodes=2, num_envs=1, keep_obs=False)
    replay = attribution.continue_episode
    monkeypatch.setattr(attribution, "continue_episode", lambda *args: (lambda got: (got[0], got[1] + 0.5))(replay(*args)))
    result = attribution.attribute_rewards(env, theirs_policy, ours, theirs)
    assert list(result) == ["unavailable"] and "did not repeat its recorded rewards" in result["unavailable"]


def test_the_cli_splits_the_difference_records_it_and_needs_the_black_box(bundle_copy: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["evaluate", str(bundle_copy), "--agent", str(EXAMPLE_AGENT), "--episodes", "3", "--attribute", "--json"])
    assert result.exit_code == 0, result.output
    evaluation = json.loads(result.stdout)  # the "updated" line goes to stderr
    assert schema_errors(evaluation, "evaluation") == [] and evaluation["reward_attribution"]["episodes"] == 3
    assert "the bundle's later play" in (bundle_copy / "README.md").read_text()  # the card says it
    report = validate_bundle(bundle_copy)  # bundle.json's metrics.evaluate, attribution included, is by its schema
    assert report.passed, report.text()
    missing = runner.invoke(app, ["evaluate", str(bundle_copy), "--attribute", "--no-record"])
    assert missing.exit_code == 2 and "needs --agent" in missing.output and "Traceback" not in missing.output


def test_wrap_points_to_the_split_only_under_a_gap_beyond_five_percent_with_discrete_actions() -> None:
    def evaluation(ours: float, theirs: float) -> dict:
        return {"pwnet": {"mean": ours, "se": 1.0}, "black_box": {"mean": theirs, "se": 1.0}}

    command = "pwconvert evaluate out/acrobot.pwnet --agent agent.zip"
    hint = attribution.gap_hint(evaluation(-83.6, -78.8), True, command)
    assert hint is not None and f"`{command} --attribute`" in hint
    assert attribution.gap_hint(evaluation(-82.0, -78.8), True, command) is None  # 4% below: within the bound
    assert f"`{command} --attribute`" in (attribution.gap_hint(evaluation(180.0, 240.0), True, command) or "")
    assert attribution.gap_hint(evaluation(180.0, 240.0), False, command) is None  # continuous: no first different action
    assert attribution.gap_hint({}, True, command) is None  # wrap evaluated nothing
