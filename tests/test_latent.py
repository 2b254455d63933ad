"""`agent.latent`: agents whose output is not one final linear layer (dueling, BatchNorm'd with a log-softmax),
split at a named layer, wrapped from a manifest alone, and imitated by their action."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from agents_for_tests import BatchNormAgent, DuelingAgent
from conftest import write_manifest
from typer.testing import CliRunner

from pwconvert.agents import load_black_box, load_or_suggest
from pwconvert.cli.app import app
from pwconvert.errors import AgentError, NoLinearHead
from pwconvert.manifest import AgentSpec, EnvSpec, load_manifest
from pwconvert.pipeline.collect import random_policy, run_episodes
from pwconvert.pipeline.envs import make_env, spaces_of
from pwconvert.runtime import Bundle

runner = CliRunner()
CARTPOLE = EnvSpec("CartPole-v1")


def _spaces():
    return spaces_of(make_env(CARTPOLE), CARTPOLE)


def _states(count: int = 400) -> np.ndarray:
    """Real CartPole states (a random policy), spread over many episodes."""
    _, space = _spaces()
    return run_episodes(CARTPOLE, random_policy(space, 3), seed=77, steps=count).obs.astype(np.float32)


def _greedy(module: torch.nn.Module, obs: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return module(torch.from_numpy(obs)).argmax(dim=1).numpy()


@pytest.fixture
def dueling_script(tmp_path: Path) -> Path:
    path = tmp_path / "dueling.pt"
    torch.jit.script(DuelingAgent().eval()).save(str(path))
    return path


@pytest.fixture
def batchnorm_weights(tmp_path: Path) -> Path:
    path = tmp_path / "batchnorm_weights.pt"
    torch.save(BatchNormAgent().eval().state_dict(), path)
    return path


def test_a_dueling_net_has_no_linear_split_and_the_error_suggests_its_features(dueling_script: Path) -> None:
    observation, _ = _spaces()
    with pytest.raises(NoLinearHead, match=r"not by a linear layer.*'features' \(64\).*try agent.latent: features") as caught:
        load_black_box(dueling_script, AgentSpec(), observation)
    assert caught.value.suggestion == "features"


@pytest.mark.parametrize("kind", ["dueling-torchscript", "batchnorm-state-dict", "dueling-onnx-tensor", "dueling-onnx-dynamo-module"])
def test_split_at_the_latent_reproduces_the_agent_on_real_states(kind: str, dueling_script: Path, batchnorm_weights: Path, tmp_path: Path) -> None:
    observation, space = _spaces()
    obs = _states()
    if kind == "dueling-torchscript":
        agent, path, spec = DuelingAgent().eval(), dueling_script, AgentSpec(latent="features")
    elif kind == "batchnorm-state-dict":
        agent, path, spec = BatchNormAgent().eval(), batchnorm_weights, AgentSpec(latent="features", factory="agents_for_tests:build_batchnorm_agent")
    elif kind == "dueling-onnx-dynamo-module":  # torch's default exporter: module paths only in the nodes' metadata
        agent, path = DuelingAgent().eval(), tmp_path / "dueling.onnx"
        torch.onnx.export(agent, (torch.zeros(2, 4),), str(path), input_names=["state"], output_names=["q"], dynamic_shapes=({0: torch.export.Dim("n")},))
        assert not any(n.name.startswith("/") for n in onnx.load(str(path)).graph.node)
        spec = AgentSpec(latent="features")
    else:  # an ONNX agent names the tensor itself
        agent, path = DuelingAgent().eval(), tmp_path / "dueling.onnx"
        torch.onnx.export(agent, (torch.zeros(2, 4),), str(path), input_names=["state"], output_names=["q"],
                          dynamic_axes={"state": {0: "n"}, "q": {0: "n"}}, opset_version=17, dynamo=False)
        graph = onnx.load(str(path))
        tensor = next(n.output[0] for n in reversed(graph.graph.node) if n.op_type == "Tanh")  # features' output
        spec = AgentSpec(latent=tensor)
    black_box = load_black_box(path, spec, observation)
    assert black_box.head is None and black_box.latent_size == 64
    assert black_box.verify_split(obs, "CartPole-v1") < 1e-4
    with torch.no_grad():
        expected_z = agent.features(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(black_box.latents(obs), expected_z, rtol=1e-5, atol=1e-5)
    actions, _ = black_box.act(obs, black_box.action_map(space))
    np.testing.assert_array_equal(actions, _greedy(agent, obs))


def test_wrap_a_dueling_torchscript_net_from_a_manifest_alone(dueling_script: Path, tmp_path: Path) -> None:
    """The bundle's graph is the agent's encoder up to `features` plus the PW-Net, and it acts like the dueling net."""
    manifest = write_manifest(
        tmp_path / "manifest.yaml", agent={"latent": "features"}, data={"episodes": 8, "seed": 0},
        training={"prototype_size": 16, "seed": 0, "dagger": 1}, evaluation={"episodes": 4},
    )
    result = runner.invoke(app, ["wrap", str(dueling_script), str(manifest), "-o", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    bundle_dir = tmp_path / "out" / "cartpole.pwnet"
    meta = json.loads((bundle_dir / "bundle.json").read_text())
    assert meta["source_agent"]["latent"] == "features" and meta["source_agent"]["head"] is None
    graph = onnx.load(str(bundle_dir / "model.onnx"))
    constants = [t.name for t in graph.graph.initializer]
    assert any("features.0.weight" in name for name in constants)  # the encoder up to `features` ...
    assert not any("advantage.weight" in name or "value.weight" in name for name in constants)  # ... and not the agent's own head
    obs = _states()
    agreement = float(np.mean(Bundle.load(bundle_dir).act(obs) == _greedy(DuelingAgent().eval(), obs)))
    assert agreement >= 0.95, agreement
    assert meta["metrics"]["fidelity"]["on_policy"] >= 0.95
    assert runner.invoke(app, ["validate", str(bundle_dir), "--agent", str(dueling_script), "--episodes", "2"]).exit_code == 0


def test_a_wrong_latent_name_exits_2_with_the_layers(dueling_script: Path, tmp_path: Path) -> None:
    manifest = write_manifest(tmp_path / "manifest.yaml", agent={"latent": "featurs"}, data={"episodes": 2, "seed": 0})
    result = runner.invoke(app, ["wrap", str(dueling_script), str(manifest), "-o", str(tmp_path / "out")])
    text = " ".join(result.output.split())
    assert result.exit_code == 2, result.output
    assert "agent.latent is 'featurs', which is not a layer of this agent" in text and "'features' (64)" in text and "'advantage' (2)" in text
    assert "Traceback" not in result.output and not (tmp_path / "out").exists()


def test_head_and_latent_together_are_refused(dueling_script: Path) -> None:
    observation, _ = _spaces()
    with pytest.raises(AgentError, match="give one"):
        load_black_box(dueling_script, AgentSpec(head="advantage", latent="features"), observation)


def test_inspect_and_init_use_the_suggested_latent(dueling_script: Path, tmp_path: Path) -> None:
    result = runner.invoke(app, ["inspect", str(dueling_script), "--env", "CartPole-v1"])
    text = " ".join(result.output.split())
    assert result.exit_code == 0, result.output
    assert "features" in text and "suggested agent.latent" in text
    observation, _ = _spaces()
    black_box, suggested = load_or_suggest(dueling_script, AgentSpec(), observation)
    assert suggested == "features" and black_box.split.latent == "features"
    written = tmp_path / "starter.yaml"
    assert runner.invoke(app, ["init", str(dueling_script), "--env", "CartPole-v1", "-o", str(written)]).exit_code == 0
    assert "latent: features" in written.read_text()
    assert all(len(action.prototypes) == 1 for action in load_manifest(written).actions)  # not known to be a Q-network


def test_init_q_values_marks_a_custom_q_network_and_gives_it_several_prototypes_per_action(dueling_script: Path, tmp_path: Path) -> None:
    from pwconvert.manifest.starter import VALUE_BASED_PROTOTYPES

    written = tmp_path / "starter.yaml"
    made = runner.invoke(app, ["init", str(dueling_script), "--env", "CartPole-v1", "--q-values", "-o", str(written)])
    assert made.exit_code == 0, made.output
    manifest = load_manifest(written)
    assert manifest.agent.q_values is True and manifest.agent.latent == "features"
    for action in manifest.actions:
        names = [p.name for p in action.prototypes]
        assert len(names) == VALUE_BASED_PROTOTYPES == len(set(names))
        assert all(p.state.kind == "select" and p.state.selector == "confident" for p in action.prototypes)

    proposed = tmp_path / "proposed.yaml"
    made = runner.invoke(app, ["init", str(dueling_script), "--env", "CartPole-v1", "--q-values", "--propose", "2", "-o", str(proposed)])
    assert made.exit_code == 0, made.output
    listed = [int(row) for row in re.findall(r"#\d state: \{index: (\d+)\}", proposed.read_text())]
    assert len(listed) == 2 * len(manifest.actions)
    for k, action in enumerate(load_manifest(proposed).actions):
        assert [p.state.index for p in action.prototypes[:2]] == listed[2 * k:2 * k + 2]  # candidates #1 and #2, in order
        assert [p.state.selector for p in action.prototypes[2:]] == ["confident"] * (VALUE_BASED_PROTOTYPES - 2)
