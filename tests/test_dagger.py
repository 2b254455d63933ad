"""DAgger: the wrapper drives, the black box labels the states it visits, the heads retrain; on-policy agreement
of a value-based agent (the bundled SB3 DQN LunarLander, near-tied Q-values) improves over the first fit."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from conftest import ROOT

from pwconvert.manifest import load_manifest
from pwconvert.pipeline.fidelity import clustered_se, per_episode
from pwconvert.pipeline.train import Splits
from pwconvert.pipeline.wrap import wrap
from pwconvert.runtime.integrity import MODEL_CARD
from pwconvert.spaces import ActionSpace

DQN = ROOT / "examples" / "lunarlander_dqn"


def _manifest(path: Path, **training: object) -> Path:
    """The DQN's paper-setup manifest (one prototype per action: a first fit that DAgger has room to improve on), small."""
    data = yaml.safe_load((DQN / "manifest_paper.yaml").read_text())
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
    compared = [r["per_episode"]["value"] for r in rounds]
    assert kept >= 1 and kept == int(np.argmax(compared)), rounds  # a DAgger-trained wrapper was kept over the first fit ...
    assert compared[kept] >= compared[0] + 0.05, rounds  # ... because it agrees more where it drives
    assert meta["training"]["dagger"] == 2
    assert meta["training"]["value_targets_temperature"] > 0  # the heads learned the DQN's values, not its actions alone
    assert "learning the agent's action values" in (result.bundle / MODEL_CARD).read_text()
    assert [{k: v for k, v in r.items() if k != "train_seconds"} for r in result.dagger] == rounds


def test_dagger_zero_turns_it_off(tmp_path: Path) -> None:
    result = wrap(DQN / "agent.zip", _manifest(tmp_path / "m.yaml", dagger=0), tmp_path / "out")
    meta = json.loads((result.bundle / "bundle.json").read_text())
    assert meta["metrics"]["dagger"] == {"kept_round": 0, "rounds": []} and "dagger" in result.timings


class _Visited:
    """What run_episodes returns, reduced to what dagger() reads: two episodes of two states each."""

    def __init__(self) -> None:
        self.actions = np.zeros(4, np.int64)
        self.episode = np.array([0, 0, 1, 1])
        self.extras = {"latents": np.zeros((4, 3), np.float32), "reference": np.zeros(4, np.int64),
                       "reference_outputs": np.arange(8, dtype=np.float32).reshape(4, 2) + 100}

    def __len__(self) -> int:
        return 4

    def return_stats(self) -> None:
        return None


def _scripted_dagger(monkeypatch: pytest.MonkeyPatch, agreement: list[float], patience: int, se: float = 0.0, fits: list | None = None,
                     on_measured=None, pooled: list[float] | None = None):
    """dagger() with the driving, the scoring and the retraining replaced: round r measures agreement[r] +- se as the
    mean over its episodes, and pooled[r] (agreement[r] unless given) over its states.
    `fits` collects each retraining's (latents, agent_values)."""
    import pwconvert.pipeline.dagger as dagger_module

    scores, pooled_scores = iter(agreement), iter(agreement if pooled is None else pooled)
    monkeypatch.setattr(dagger_module, "run_episodes", lambda *a, **k: _Visited())
    monkeypatch.setattr(dagger_module, "on_policy", lambda *a, **k: {"metric": "accuracy", "value": next(pooled_scores), "states": 4, "se": se})
    monkeypatch.setattr(dagger_module, "per_episode", lambda *a, **k: {"value": next(scores), "se": se})
    monkeypatch.setattr(dagger_module, "wrapper_policy", lambda *a, **k: None)
    trained = iter(range(1, 100))
    def retrain(*args, **kwargs):
        if fits is not None:
            fits.append((args[3], kwargs["agent_values"]))
        return SimpleNamespace(model=None, seconds=0.0, name=next(trained))

    monkeypatch.setattr(dagger_module, "train_pwnet", retrain)
    manifest = load_manifest(DQN / "manifest.yaml")
    manifest = replace(manifest, training=replace(manifest.training, dagger=len(agreement) - 1, dagger_patience=patience, dagger_episodes=2))
    first = SimpleNamespace(model=None, seconds=0.0, name=0)
    splits = Splits(np.arange(4), np.arange(4, 6), np.arange(6, 8), "episode")
    actions = SimpleNamespace(normalized=lambda x: x, space=None)
    return dagger_module.dagger(first, np.zeros((2, 3)), np.eye(2), (), np.zeros((8, 3), np.float32), np.zeros(8, np.int64), splits,
                                manifest, SimpleNamespace(q_values=True), actions, agent_values=np.zeros((8, 2), np.float32),
                                on_measured=on_measured)


def test_one_dip_does_not_end_dagger(monkeypatch: pytest.MonkeyPatch) -> None:
    result = _scripted_dagger(monkeypatch, [0.5, 0.7, 0.6, 0.8, 0.75, 0.7, 0.9], patience=2)
    assert [r["round"] for r in result.rounds] == [0, 1, 2, 3, 4, 5]  # round 2 dips, round 3 improves; 4 and 5 end it
    assert result.kept == 3 and result.trained.name == 3  # the wrapper measured best, trained after round 2


def test_every_measured_wrapper_is_handed_out_with_its_round(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list = []
    result = _scripted_dagger(monkeypatch, [0.5, 0.7, 0.6, 0.8, 0.75, 0.7, 0.9], patience=2, on_measured=lambda r, trained: seen.append((r, trained.name)))
    assert seen == [(r["round"], r["round"]) for r in result.rounds]  # round r drove with the wrapper trained after round r - 1


def test_patience_one_stops_at_the_first_dip(monkeypatch: pytest.MonkeyPatch) -> None:
    result = _scripted_dagger(monkeypatch, [0.5, 0.7, 0.6, 0.8], patience=1)
    assert [r["round"] for r in result.rounds] == [0, 1, 2]
    assert result.kept == 1 and result.trained.name == 1


def test_a_gain_within_the_noise_does_not_keep_dagger_going(monkeypatch: pytest.MonkeyPatch) -> None:
    # 99.93% -> 99.94% -> 99.91% -> 99.99%, each +- 0.02 points: round 1 is measured best but is no real gain
    result = _scripted_dagger(monkeypatch, [0.9993, 0.9994, 0.9991, 0.9999], patience=2, se=0.0002)
    assert [r["round"] for r in result.rounds] == [0, 1, 2]
    assert result.kept == 1 and result.trained.name == 1  # the wrapper measured best is still the one kept
    result = _scripted_dagger(monkeypatch, [0.9993, 0.9994, 0.9991, 0.9999], patience=2, se=0.0)
    assert [r["round"] for r in result.rounds] == [0, 1, 2, 3]  # measured exactly, 99.94% was a gain


def test_rounds_are_compared_by_the_mean_over_their_episodes(monkeypatch: pytest.MonkeyPatch) -> None:
    # pooled over states, round 2 looks best (a long episode it plays well); per episode, round 3 is, and it is kept
    result = _scripted_dagger(monkeypatch, [0.5, 0.7, 0.8, 0.9, 0.85, 0.85], patience=2, pooled=[0.5, 0.7, 0.95, 0.9, 0.85, 0.85])
    assert [r["round"] for r in result.rounds] == [0, 1, 2, 3, 4, 5]
    assert result.kept == 3 and result.rounds[3]["per_episode"] == {"value": 0.9, "se": 0.0}
    assert [r["value"] for r in result.rounds] == [0.5, 0.7, 0.95, 0.9, 0.85, 0.85]  # the pooled figure is still recorded


@pytest.mark.parametrize("agreement, patience, se", [([0.5, 0.7, 0.6, 0.8, 0.75, 0.7, 0.9], 2, 0.0), ([0.5, 0.7, 0.6, 0.8], 1, 0.0),
                                                     ([0.9993, 0.9994, 0.9991, 0.9999], 2, 0.0002), ([0.5, 0.6, 0.7], 3, 0.0)])
def test_bench_dagger_replays_daggers_own_rule(monkeypatch: pytest.MonkeyPatch, agreement: list[float], patience: int, se: float) -> None:
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import bench_dagger

    result = _scripted_dagger(monkeypatch, agreement, patience, se=se)
    measured = [{"round": r["round"], "measured": {"value": r["value"], "se": r["se"], "per_episode": r["per_episode"]}} for r in result.rounds]
    assert bench_dagger.replay(measured, "per_episode", patience, len(agreement) - 1) == (result.kept, result.rounds[-1]["round"])
    assert bench_dagger.replay(measured[:-1], "per_episode", patience, len(agreement) - 1) is None  # it needs the round it stopped at


def test_the_card_shows_the_rounds_as_dagger_compared_them() -> None:
    from pwconvert.explain.card import fidelity_rows

    rounds = [{"round": 0, "metric": "accuracy", "value": 0.5, "states": 9, "per_episode": {"value": 0.6, "se": 0.1}},
              {"round": 1, "metric": "accuracy", "value": 0.9, "states": 9, "per_episode": {"value": 0.8, "se": 0.1}}]
    meta = {"metrics": {"fidelity": {"metric": "accuracy", "test": 0.95, "train": 0.97}, "dagger": {"kept_round": 1, "rounds": rounds}}}
    rows = dict(fidelity_rows(meta))
    assert rows["DAgger: on-policy accuracy per round, the mean over its episodes (round 1 kept)"] == "60.00% → 80.00%"
    for r in rounds:  # a bundle made before DAgger compared rounds this way
        del r["per_episode"]
    assert dict(fidelity_rows(meta))["DAgger: on-policy accuracy per round (round 1 kept)"] == "50.00% → 90.00%"


def test_wraps_table_shows_the_rounds_as_dagger_compared_them() -> None:
    from rich.console import Console

    from pwconvert.cli.app import _wrap_table

    rounds = [{"round": 0, "value": 0.5, "per_episode": {"value": 0.6, "se": 0.1}}, {"round": 1, "value": 0.9, "per_episode": {"value": 0.8, "se": 0.1}}]
    result = SimpleNamespace(metric="accuracy", evaluation=None, fidelity={"test": 0.95}, dagger=rounds, timings={}, peak_rss_mb={},
                             export=SimpleNamespace(max_abs_diff={"actions": 1e-6}, tolerance_used=0.01))
    console = Console(width=200, record=True)
    console.print(_wrap_table(result))
    text = console.export_text()
    assert "per DAgger round, its episodes' mean" in text and "60.00% -> 80.00%" in text and "50.00%" not in text


def test_the_mean_over_episodes_weighs_each_episode_the_same() -> None:
    space = ActionSpace("discrete", 2)
    episode = np.array([0] * 90 + [1] * 10)
    chosen, reference = np.zeros(100, np.int64), np.zeros(100, np.int64)
    reference[:45] = 1  # the long episode agrees on half its states, the short one on all
    measured = per_episode(space, chosen, reference, episode)
    assert measured["value"] == pytest.approx(0.75)  # pooled it would be 0.55
    assert measured["se"] == pytest.approx(0.25)  # the two episodes' means, 0.5 and 1.0, have a standard deviation of 0.354
    assert per_episode(space, chosen, reference, np.zeros(100)) == {"value": pytest.approx(0.55), "se": 0.0}


def test_dagger_retrains_on_the_action_values_of_the_states_it_visited(monkeypatch: pytest.MonkeyPatch) -> None:
    fits: list = []
    _scripted_dagger(monkeypatch, [0.5, 0.7, 0.9], patience=2, fits=fits)
    visited = _Visited().extras["reference_outputs"]
    assert [len(latents) for latents, _ in fits] == [12, 16]  # the data's 8 states, then 4 more each round
    for round_, (latents, values) in enumerate(fits, start=1):
        assert len(values) == len(latents)  # one row of values per latent, in the same order
        assert np.array_equal(values[:8], np.zeros((8, 2))) and np.array_equal(values[8:], np.concatenate([visited] * round_))


def test_the_standard_error_treats_an_episode_as_one_unit() -> None:
    episode = np.repeat(np.arange(4), 100)
    spread, clustered = np.ones(400), np.ones(400)
    spread[[0, 100, 200, 300]] = 0  # one disagreement per episode: every episode agrees alike
    clustered[:4] = 0  # all four in episode 0
    assert clustered_se(spread, episode) == pytest.approx(0.0, abs=1e-12)
    binomial = np.sqrt(0.99 * 0.01 / 400)
    assert clustered_se(clustered, episode) > 1.5 * binomial  # the episode's states are not 100 independent draws
    assert clustered_se(clustered, np.zeros(400)) == 0.0  # one episode: no estimate
