"""Pinned prototypes (a manifest's `sha256`) and wrap's warnings about prototypes a person may misread."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import yaml
from conftest import EXAMPLE_AGENT, quick_manifest
from typer.testing import CliRunner

from pwconvert.cli.app import app
from pwconvert.pipeline.select import state_sha256

runner = CliRunner()
QUICK = {"prototype_size": 8, "epochs": 3, "batch_size": 256, "seed": 0, "dagger": 0}


def _actions(states: list[dict], pins: list[str | None] | None = None) -> list[dict]:
    pins = pins or [None] * len(states)
    return [
        {"name": name, "prototypes": [{"name": f"{name} example", "weight": 1.0, "state": state, **({"sha256": pin} if pin else {})}]}
        for name, state, pin in zip(("push left", "push right"), states, pins)
    ]


def _wrap(manifest: Path, out: Path, *extra: str):
    return runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(out), "--no-progress", *extra])


def test_pinned_prototypes_refuse_a_changed_state_unless_repinned(tmp_path: Path) -> None:
    out = tmp_path / "out"
    confident = [{"select": "confident"}] * 2
    first = _wrap(quick_manifest(tmp_path / "m.yaml", actions=_actions(confident), training=QUICK), out)
    assert first.exit_code == 0, first.output
    bundle = out / "cartpole.pwnet"
    meta = json.loads((bundle / "bundle.json").read_text())
    pins = [p["sha256"] for p in meta["prototypes"]]
    assert pins == [state_sha256(np.load(bundle / p["state"])) for p in meta["prototypes"]]

    same = _wrap(quick_manifest(tmp_path / "m.yaml", actions=_actions(confident, pins), training=QUICK), out, "--force")
    assert same.exit_code == 0, same.output  # the same data: the pins hold

    before = (bundle / "bundle.json").read_bytes()
    moved = quick_manifest(tmp_path / "m.yaml", actions=_actions(confident, pins), training=QUICK, data={"episodes": 6, "seed": 7})
    refused = _wrap(moved, out, "--force")
    assert refused.exit_code == 2, refused.output
    text = " ".join(refused.output.split())
    assert "actions[0] ('push left').prototypes[0].sha256: prototype 'push left example' is pinned" in text
    assert "--repin" in text and "{file: ...}" in text and "Traceback" not in text
    assert (bundle / "bundle.json").read_bytes() == before  # the old bundle is untouched

    repinned = _wrap(moved, out, "--force", "--repin")
    assert repinned.exit_code == 0, repinned.output
    assert "re-pinned" in repinned.output
    assert json.loads((bundle / "bundle.json").read_text())["prototypes"][0]["sha256"] != pins[0]


def test_a_bad_pin_is_a_schema_error(tmp_path: Path) -> None:
    manifest = quick_manifest(tmp_path / "m.yaml", actions=_actions([{"select": "confident"}] * 2, ["abc", None]), training=QUICK)
    result = _wrap(manifest, tmp_path / "out")
    assert result.exit_code == 2 and "prototypes[0].sha256" in result.output and "Traceback" not in result.output


def test_neighbouring_index_prototypes_are_warned_about_in_wrap_and_the_card(tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = _wrap(quick_manifest(tmp_path / "m.yaml", actions=_actions([{"index": 40}, {"index": 41}]), training=QUICK), out)
    assert result.exit_code == 0, result.output
    said = " ".join(result.output.split())
    assert "warning: prototypes 'push left example' and 'push right example' are 1 step apart in one episode" in said
    meta = json.loads((out / "cartpole.pwnet" / "bundle.json").read_text())
    assert all(any("1 step apart" in w for w in p["warnings"]) for p in meta["prototypes"])
    card = (out / "cartpole.pwnet" / "README.md").read_text()
    assert "- **warning**: prototypes 'push left example' and 'push right example' are 1 step apart" in card
    assert all(p["confidence_percentile"] is not None for p in meta["prototypes"])
    yaml.safe_load(card.split("---")[1])  # the card's header still parses
