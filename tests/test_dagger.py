"""DAgger: the wrapper drives, the black box labels the states it visits, the heads retrain; on-policy agreement
of a value-based agent (the bundled SB3 DQN LunarLander, near-tied Q-values) improves over the first fit."""

from __future__ import annotations

import json
from pathlib import Path

import yaml
from conftest import ROOT

from pwconvert.pipeline.wrap import wrap

DQN = ROOT / "examples" / "lunarlander_dqn"


def _manifest(path: Path, **training: object) -> Path:
    data = yaml.safe_load((DQN / "manifest.yaml").read_text())
    data["data"] = {"episodes": 6, "seed": 0}
    data["training"] = {"prototype_size": 16, "seed": 0, **training}
    data["evaluation"] = {"episodes": 0}
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_dagger_improves_on_policy_agreement_of_a_dqn(tmp_path: Path) -> None:
    result = wrap(DQN / "agent.zip", _manifest(tmp_path / "m.yaml", dagger=2, dagger_episodes=6), tmp_path / "out")
    meta = json.loads((result.bundle / "bundle.json").read_text())
    rounds = meta["metrics"]["dagger"]["rounds"]
    kept = meta["metrics"]["dagger"]["kept_round"]
    assert [r["round"] for r in rounds][:2] == [0, 1] and all(r["states"] > 0 for r in rounds)
    assert all(0.0 <= r["near_tie"] <= 1.0 for r in rounds)  # a DQN zip's outputs are known to be action values
    assert kept >= 1, rounds  # a DAgger-trained wrapper was kept over the first fit ...
    assert rounds[kept]["value"] >= rounds[0]["value"] + 0.05, rounds  # ... because it agrees more where it drives
    assert meta["training"]["dagger"] == 2
    assert [{k: v for k, v in r.items() if k != "train_seconds"} for r in result.dagger] == rounds


def test_dagger_zero_turns_it_off(tmp_path: Path) -> None:
    result = wrap(DQN / "agent.zip", _manifest(tmp_path / "m.yaml", dagger=0), tmp_path / "out")
    meta = json.loads((result.bundle / "bundle.json").read_text())
    assert meta["metrics"]["dagger"] == {"kept_round": 0, "rounds": []} and "dagger" in result.timings
