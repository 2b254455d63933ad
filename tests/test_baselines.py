"""The paper's baselines are real implementations: each checked against what it must do by construction."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import EXAMPLE_AGENT, EXAMPLE_MANIFEST, quick_manifest
from torch import nn
from typer.testing import CliRunner

from pwconvert.agents import load_black_box
from pwconvert.baselines import METHODS, Setting
from pwconvert.baselines.kmeans import fit_kmeans
from pwconvert.baselines.pwnet_star import fit_pwnet_star
from pwconvert.baselines.viper import fit_viper, tree_policy
from pwconvert.cli.app import app
from pwconvert.manifest import load_manifest
from pwconvert.pipeline.collect import run_episodes
from pwconvert.pipeline.envs import make_env, spaces_of
from pwconvert.pipeline.train import split_rows

runner = CliRunner()


class LeanRule(nn.Module):
    """Push the way the pole is turning: logits (-w, +w) of the angular velocity w, a single linear layer
    (axis-aligned, so a decision tree can represent it exactly)."""

    def __init__(self) -> None:
        super().__init__()
        self.head = nn.Linear(4, 2)
        with torch.no_grad():
            self.head.weight.copy_(torch.tensor([[0.0, 0.0, 0.0, -1.0], [0.0, 0.0, 0.0, 1.0]]))
            self.head.bias.zero_()

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(obs)


def _setting(agent: Path, manifest_path: Path, episodes: int = 8) -> Setting:
    from dataclasses import replace

    manifest = load_manifest(manifest_path)
    manifest = replace(manifest, data=replace(manifest.data, episodes=episodes), training=replace(manifest.training, epochs=8))
    observation, space = spaces_of(make_env(manifest.env), manifest.env)
    black_box = load_black_box(agent, manifest.agent, observation)
    actions = black_box.action_map(space)
    data = run_episodes(manifest.env, lambda obs: black_box.act(obs, actions), seed=0, episodes=episodes)
    splits = split_rows(data.episode, 0.2, 0.1, 0)
    weights = np.zeros((space.size, len(manifest.prototypes)), np.float32)
    for j, (action, proto) in enumerate(manifest.prototypes):
        weights[action, j] = proto.weight
    return Setting(manifest, observation, black_box, actions, data, splits, weights, np.array([a for a, _ in manifest.prototypes]))


def test_viper_recovers_a_simple_policy_exactly(tmp_path: Path) -> None:
    agent = tmp_path / "rule.pt"
    torch.jit.script(LeanRule().eval()).save(str(agent))
    manifest = quick_manifest(tmp_path / "m.yaml", agent={"format": "torchscript", "head": None})
    setting = _setting(agent, manifest)
    assert setting.black_box.latent_size == 4  # the latent of a one-layer agent is the observation itself
    result = fit_viper(setting, seed=0, iterations=3, episodes=4)
    fresh = run_episodes(setting.manifest.env, tree_policy(result.tree, setting), seed=777, episodes=5)
    expected, _ = setting.black_box.act(fresh.obs, setting.actions)
    decided = np.abs(fresh.obs[:, 3]) > 1e-4  # away from the rule's own boundary
    assert np.array_equal(fresh.actions[decided], expected[decided])
    assert result.states > len(setting.splits.train) and len(result.scores) == 3  # DAgger added the tree's own states


def test_pwnet_star_prototypes_are_training_latents_after_projection() -> None:
    setting = _setting(EXAMPLE_AGENT, EXAMPLE_MANIFEST)
    model, rows = fit_pwnet_star(setting, seed=0)
    assert set(rows) <= set(setting.splits.train)
    with torch.no_grad():
        projected = model.head(torch.as_tensor(setting.latents[rows]))
    torch.testing.assert_close(model.prototypes.detach(), projected)
    with torch.no_grad():
        sims = model(torch.as_tensor(setting.latents[rows]))[1].numpy()
    assert np.allclose(np.diagonal(sims), np.log(1 / setting.manifest.training.eps), atol=1e-3)  # each at its own latent


def test_kmeans_discrete_prototypes_are_the_training_latents_nearest_each_class_mean() -> None:
    setting = _setting(EXAMPLE_AGENT, EXAMPLE_MANIFEST)
    prototypes, weights, bias = fit_kmeans(setting, seed=0)
    z, train = setting.latents, setting.splits.train
    for action in range(2):
        own = z[train][setting.targets[train] == action]
        nearest = z[train][np.argmin(((z[train] - own.mean(axis=0)) ** 2).sum(axis=1))]
        np.testing.assert_allclose(prototypes[action], nearest, rtol=1e-6)
    np.testing.assert_array_equal(weights, np.eye(2))
    np.testing.assert_array_equal(bias, 0)


def test_kmeans_continuous_learns_its_last_layer(sb3_zoo, tmp_path: Path) -> None:
    zoo = sb3_zoo("sac")
    manifest = quick_manifest(tmp_path / "m.yaml", env={"id": "Pendulum-v1"}, agent={"format": "sb3", "head": None}, actions=[{
        "name": "torque", "activation": "tanh", "prototypes": [
            {"name": "plus", "weight": 1.0, "state": {"ideal": [2.0]}}, {"name": "minus", "weight": -1.0, "state": {"ideal": [-2.0]}}]}])
    setting = _setting(zoo.path, manifest, episodes=5)
    prototypes, weights, bias = fit_kmeans(setting, seed=0)
    assert prototypes.shape == (2, setting.black_box.latent_size) and weights.shape == (1, 2) and bias.shape == (1,)
    rows = np.flatnonzero(np.isin(setting.latents, prototypes).all(axis=1))
    assert len(rows) >= 2  # both prototypes are real latents


@pytest.mark.parametrize("name", sorted(METHODS))
def test_every_method_gives_a_working_policy(name: str) -> None:
    setting = _setting(EXAMPLE_AGENT, EXAMPLE_MANIFEST)
    policy = METHODS[name][1](setting, 0)
    actions, _ = policy(setting.data.obs[:10])
    assert actions.shape == (10,) and set(np.unique(actions)) <= {0, 1}


def test_compare_writes_the_papers_table(tmp_path: Path) -> None:
    manifest = quick_manifest(tmp_path / "m.yaml", data={"episodes": 6, "seed": 0})
    result = runner.invoke(app, ["compare", str(EXAMPLE_AGENT), str(manifest), "--methods", "pwnet,kmeans,viper", "--runs", "2", "--episodes", "2",
                                 "--json", str(tmp_path / "r.json"), "--markdown", str(tmp_path / "r.md")])
    assert result.exit_code == 0, result.output
    data = json.loads((tmp_path / "r.json").read_text())
    assert [row["method"] for row in data["rows"]] == ["black-box", "pwnet", "kmeans", "viper"]
    assert all(len(row["reward"]["runs"]) == 2 for row in data["rows"])
    table = (tmp_path / "r.md").read_text()
    assert table.startswith("| Method | Reward | Accuracy (%) |") and "| Black box |" in table and "N/A" in table
    bad = runner.invoke(app, ["compare", str(EXAMPLE_AGENT), str(manifest), "--methods", "pwnet,trees"])
    assert bad.exit_code == 2 and "unknown trees" in bad.output
