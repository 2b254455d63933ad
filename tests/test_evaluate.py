"""pwconvert evaluate: JSON by schema, re-computable from its seeds, recorded in the bundle without breaking it."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from conftest import EXAMPLE_AGENT
from typer.testing import CliRunner

from pwconvert.cli.app import app
from pwconvert.pipeline.validate import validate_bundle
from pwconvert.schema_validation import schema_errors

runner = CliRunner()


def _evaluate(bundle: Path, *extra: str) -> dict:
    result = runner.invoke(app, ["evaluate", str(bundle), "--json", *extra])
    assert result.exit_code == 0, result.output
    return json.loads(result.output)


def test_json_matches_the_schema_and_the_same_seeds_give_the_same_numbers(bundle_copy: Path) -> None:
    first = _evaluate(bundle_copy, "--agent", str(EXAMPLE_AGENT), "--episodes", "4", "--seed", "123", "--no-record")
    assert schema_errors(first, "evaluation") == []
    assert first["agent"]["is_source"] and first["fidelity"]["metric"] == "accuracy" and len(first["bundle_reward"]["returns"]) == 4
    paired = [ours - theirs for ours, theirs in zip(first["bundle_reward"]["returns"], first["black_box_reward"]["returns"])]  # the same seeds, in order
    assert first["reward_difference"]["episodes"] == 4 and first["reward_difference"]["mean"] == pytest.approx(sum(paired) / 4)
    assert _evaluate(bundle_copy, "--agent", str(EXAMPLE_AGENT), "--episodes", "4", "--seed", "123", "--no-record") == first
    other = _evaluate(bundle_copy, "--episodes", "4", "--seed", "9123", "--no-record")  # no episode in common with seeds 123-126
    assert other["states"] != first["states"] or other["bundle_reward"]["returns"] != first["bundle_reward"]["returns"] or other["unfamiliar_rate"] != first["unfamiliar_rate"]
    assert "agent" not in other and "reward_difference" not in other and schema_errors(other, "evaluation") == []


def test_default_evaluation_reproduces_wraps_figures(example_wrap, bundle_copy: Path) -> None:
    result = _evaluate(bundle_copy, "--agent", str(EXAMPLE_AGENT), "--no-record")
    wrapped = example_wrap.evaluation
    assert result["bundle_reward"]["mean"] == wrapped["pwnet"]["mean"] and result["black_box_reward"]["mean"] == wrapped["black_box"]["mean"]
    assert result["fidelity"]["value"] == wrapped["fidelity_on_visited"] and result["unfamiliar_rate"] == wrapped["unfamiliar_rate"]
    assert {k: v for k, v in result["fidelity"].items() if k != "on"} == wrapped["on_policy"]  # its error and worst episodes as wrap gave them


def test_recording_rehashes_the_bundle(bundle_copy: Path, wide_console: None) -> None:
    before = json.loads((bundle_copy / "bundle.json").read_text())
    table = runner.invoke(app, ["evaluate", str(bundle_copy), "--agent", str(EXAMPLE_AGENT), "--episodes", "3"])
    assert table.exit_code == 0 and "reward, black box (same seeds)" in table.output and "reward minus black box (paired by seed)" in table.output
    after = json.loads((bundle_copy / "bundle.json").read_text())
    assert after["metrics"]["evaluate"]["episodes"] == 3 and "evaluate" not in before["metrics"]
    assert after["files"]["README.md"] != before["files"]["README.md"]
    card = (bundle_copy / "README.md").read_text()
    assert "Latest `pwconvert evaluate` (3 episodes" in card and "this bundle minus the black box: " in card
    assert re.search(r"; accuracy \d+\.\d\d% ± \d+\.\d\d% on the visited states", card)  # with its standard error
    report = validate_bundle(bundle_copy)
    assert report.passed, report.text()
    assert not list(bundle_copy.glob(".*.new"))


def test_not_a_bundle_exits_2(tmp_path: Path) -> None:
    result = runner.invoke(app, ["evaluate", str(tmp_path / "missing.pwnet")])
    assert result.exit_code == 2 and "no such bundle directory" in result.output
