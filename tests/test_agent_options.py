"""Agents as users have them: a forward returning `(q, features)` (agent.output, agent.latent: {output: N}), a
factory with arguments (agent.factory_kwargs), BatchNorm run per state (agent.batchnorm), a missing dependency of the
factory's module, agent.head naming a non-final layer, and the factory found again by evaluate/validate --agent."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
import yaml
from typer.testing import CliRunner

from pwconvert.agents import load_black_box
from pwconvert.cli.app import app
from pwconvert.errors import AgentError
from pwconvert.manifest import AgentSpec, EnvSpec, load_manifest
from pwconvert.pipeline.collect import random_policy, run_episodes
from pwconvert.pipeline.envs import make_env, spaces_of
from pwconvert.pipeline.load import batchnorm_warnings

runner = CliRunner()
CARTPOLE = EnvSpec("CartPole-v1")
DOTS = EnvSpec("PWConvertDots-v0")

AGENT_SOURCE = '''
"""The user's own network module, as a paper's authors publish it: classes with constructor arguments."""
import torch
from torch import nn


class DuelMLP(nn.Module):
    def __init__(self, n_in, n_actions, hidden=32):
        super().__init__()
        torch.manual_seed(3)
        self.features = nn.Sequential(nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh())
        self.value = nn.Linear(hidden, 1)
        self.advantage = nn.Linear(hidden, n_actions)

    def forward(self, x):
        f = self.features(x)
        a = self.advantage(f)
        return self.value(f) + a - a.mean(dim=1, keepdim=True), f


class DuelCNN(nn.Module):
    """A dueling CNN with BatchNorm over HWC uint8 frames; forward returns (q, conv features)."""

    def __init__(self, h, w, output_size):
        super().__init__()
        torch.manual_seed(4)
        self.conv1 = nn.Conv2d(3, 8, 5, stride=2)
        self.bn1 = nn.BatchNorm2d(8)
        self.conv2 = nn.Conv2d(8, 8, 3, stride=2)
        self.bn2 = nn.BatchNorm2d(8)
        size = 8 * (((h - 5) // 2 + 1 - 3) // 2 + 1) * (((w - 5) // 2 + 1 - 3) // 2 + 1)
        self.fc_v = nn.Linear(size, 1)
        self.fc_a = nn.Linear(size, output_size)
        with torch.no_grad():  # running statistics far from any one frame's: the two modes then differ
            for bn in (self.bn1, self.bn2):
                bn.running_mean.uniform_(-0.5, 0.5)
                bn.running_var.uniform_(0.2, 3.0)

    def forward(self, x):
        x = x.permute(0, 3, 1, 2) / 255.0
        x = torch.relu(self.bn1(self.conv1(x)))
        x = torch.relu(self.bn2(self.conv2(x))).flatten(1)
        a = self.fc_a(x)
        return self.fc_v(x) + a - a.mean(dim=1, keepdim=True), x


class FlatBatchNorm(nn.Module):
    def __init__(self):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(4, 16), nn.BatchNorm1d(16), nn.Tanh())
        self.head = nn.Linear(16, 2)

    def forward(self, x):
        return self.head(self.body(x))


def build_duel_mlp(n_in, n_actions, hidden=32):
    return DuelMLP(n_in, n_actions, hidden)


def build_duel_cnn(h, w, output_size):
    return DuelCNN(h, w, output_size)


def build_plain(n_in, n_actions):
    torch.manual_seed(5)
    return nn.Sequential(nn.Linear(n_in, 16), nn.Tanh(), nn.Linear(16, n_actions))


def build_flat_batchnorm():
    return FlatBatchNorm()
'''
MLP_KWARGS = {"n_in": 4, "n_actions": 2, "hidden": 32}
CNN_KWARGS = {"h": 36, "w": 36, "output_size": 5}


def _module(folder: Path, name: str = "user_nets"):
    """Write the user's module into `folder` and import it from there (a fresh import each time)."""
    import importlib.util

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.py"
    path.write_text(AGENT_SOURCE)
    spec = importlib.util.spec_from_file_location(f"_test_{name}_{abs(hash(str(folder)))}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _states(env: EnvSpec, count: int = 200) -> np.ndarray:
    _, space = spaces_of(make_env(env), env)
    return run_episodes(env, random_policy(space, 1), seed=11, steps=count).obs


@pytest.fixture
def mlp_weights(tmp_path: Path) -> Path:
    nets = _module(tmp_path)
    path = tmp_path / "duel_mlp.pt"
    torch.save(nets.build_duel_mlp(**MLP_KWARGS).eval().state_dict(), path)
    return path


def test_a_tuple_output_is_split_with_agent_output_and_latent_output(mlp_weights: Path, tmp_path: Path) -> None:
    """(q, features): the action from element 0, z = element 1, for a state dict, TorchScript and ONNX."""
    nets = _module(tmp_path)
    net = nets.build_duel_mlp(**MLP_KWARGS).eval()
    observation, space = spaces_of(make_env(CARTPOLE), CARTPOLE)
    obs = _states(CARTPOLE).astype(np.float32)
    with torch.no_grad():
        q, features = (t.numpy() for t in net(torch.from_numpy(obs)))
    script = tmp_path / "duel_script.pt"
    torch.jit.script(net).save(str(script))
    exported = tmp_path / "duel.onnx"
    torch.onnx.export(net, (torch.zeros(2, 4),), str(exported), input_names=["state"], output_names=["q", "features"],
                      dynamic_axes={"state": {0: "n"}, "q": {0: "n"}, "features": {0: "n"}}, opset_version=17, dynamo=False)
    swapped = tmp_path / "swapped.onnx"  # the same graph with its outputs in the other order: (features, q)
    graph = onnx.load(str(exported))
    outputs = list(graph.graph.output)[::-1]
    del graph.graph.output[:]
    graph.graph.output.extend(outputs)
    onnx.save(graph, str(swapped))
    factory = {"factory": "user_nets:build_duel_mlp", "factory_kwargs": MLP_KWARGS, "base_dir": tmp_path}
    cases = [
        (swapped, AgentSpec(output=1, latent={"output": 0})),
        (mlp_weights, AgentSpec(output=0, latent={"output": 1}, **factory)),
        (mlp_weights, AgentSpec(output=0, latent="features", **factory)),
        (script, AgentSpec(output=0, latent={"output": 1})),
        (exported, AgentSpec(output=0, latent={"output": 1})),
    ]
    for path, spec in cases:
        black_box = load_black_box(path, spec, observation)
        assert black_box.latent_size == 32, path
        assert black_box.verify_split(obs, "CartPole-v1") < 1e-4
        np.testing.assert_allclose(black_box.latents(obs), features, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(black_box.outputs(obs), q, rtol=1e-4, atol=1e-5)
        np.testing.assert_array_equal(black_box.act(obs, black_box.action_map(space))[0], q.argmax(axis=1))
    with pytest.raises(AgentError, match=r"returns a tuple of 2 elements.*Set agent.output: N"):
        load_black_box(mlp_weights, AgentSpec(**factory), observation)
    with pytest.raises(AgentError, match=r"graph has 2 outputs \(0: q \(2, 2\), 1: features \(2, 32\)\).*Set agent.output: N"):
        load_black_box(exported, AgentSpec(), observation)
    with pytest.raises(AgentError, match=r"agent.output is 2, but the agent's forward returns 2 elements"):
        load_black_box(mlp_weights, AgentSpec(output=2, **factory), observation)
    with pytest.raises(AgentError, match=r"latent \{output: 0\} is the output the action comes from"):
        load_black_box(exported, AgentSpec(output=0, latent={"output": 0}), observation)
    with pytest.raises(AgentError, match=r"failed when called with \{\"n_in\": 4\} \(agent.factory_kwargs\)"):
        load_black_box(mlp_weights, AgentSpec(**{**factory, "factory_kwargs": {"n_in": 4}}), observation)


def test_agent_head_naming_a_non_final_layer_is_taken(mlp_weights: Path, tmp_path: Path) -> None:
    """z = the named layer's input; the rest of the agent (here a dueling combination) is imitated by its action."""
    nets = _module(tmp_path)
    observation, _ = spaces_of(make_env(CARTPOLE), CARTPOLE)
    obs = _states(CARTPOLE).astype(np.float32)
    black_box = load_black_box(mlp_weights, AgentSpec(output=0, head="advantage", factory="user_nets:build_duel_mlp", factory_kwargs=MLP_KWARGS, base_dir=tmp_path), observation)
    assert black_box.head is None and black_box.split.latent == "input of 'advantage'"
    with torch.no_grad():
        features = nets.build_duel_mlp(**MLP_KWARGS).eval().features(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(black_box.latents(obs), features, rtol=1e-5, atol=1e-5)
    assert black_box.verify_split(obs, "CartPole-v1") < 1e-4
    with pytest.raises(AgentError, match=r"agent.head is 'advantages', which is not a linear layer"):
        load_black_box(mlp_weights, AgentSpec(output=0, head="advantages", factory="user_nets:build_duel_mlp", factory_kwargs=MLP_KWARGS, base_dir=tmp_path), observation)


def test_a_missing_dependency_of_the_factory_module_is_named(tmp_path: Path) -> None:
    folder = tmp_path / "theirs"
    folder.mkdir()
    (folder / "paper_nets.py").write_text("import not_installed_dependency_xyz  # noqa\n\ndef build():\n    return None\n")
    weights = tmp_path / "weights.pt"
    torch.save({"w": torch.zeros(2)}, weights)
    observation, _ = spaces_of(make_env(CARTPOLE), CARTPOLE)
    with pytest.raises(AgentError) as caught:
        load_black_box(weights, AgentSpec(factory="paper_nets:build", base_dir=folder), observation)
    text = str(caught.value)
    assert "the module 'paper_nets' was found" in text and str(folder / "paper_nets.py") in text
    assert "imports 'not_installed_dependency_xyz', which is not installed" in text and "not found" not in text
    with pytest.raises(AgentError, match=r"module 'no_such_module' not found beside the manifest"):
        load_black_box(weights, AgentSpec(factory="no_such_module:build", base_dir=folder), observation)


def test_per_state_batchnorm_is_refused_where_it_cannot_be(tmp_path: Path) -> None:
    nets = _module(tmp_path)
    weights = tmp_path / "flat.pt"
    torch.save(nets.build_flat_batchnorm().eval().state_dict(), weights)
    observation, _ = spaces_of(make_env(CARTPOLE), CARTPOLE)
    spec = AgentSpec(factory="user_nets:build_flat_batchnorm", base_dir=tmp_path, batchnorm="per_state")
    with pytest.raises(AgentError, match=r"per_state, but the BatchNorm layer 'body.1' normalises \(batch, features\) inputs"):
        load_black_box(weights, spec, observation)
    running = load_black_box(weights, AgentSpec(factory="user_nets:build_flat_batchnorm", base_dir=tmp_path), observation)
    assert running.details["batchnorm layers"] == "body.1 (BatchNorm1d)" and running.other_batchnorm is None
    script = tmp_path / "flat_script.pt"
    torch.jit.script(nets.build_flat_batchnorm().eval()).save(str(script))
    with pytest.raises(AgentError, match=r"per_state needs the agent as a Python torch module"):
        load_black_box(script, AgentSpec(batchnorm="per_state"), observation)


def _cnn_manifest(folder: Path, **agent: object) -> Path:
    actions = [{"name": f"move {i}", "prototypes": [{"name": f"p{i}", "weight": 1.0, "state": {"select": "random"}}]} for i in range(5)]
    manifest = {
        "pwconvert": 1, "name": "dots",
        "agent": {"factory": "user_nets:build_duel_cnn", "factory_kwargs": CNN_KWARGS, "output": 0, "latent": {"output": 1}, **agent},
        "env": {"id": "PWConvertDots-v0"},
        "data": {"episodes": 8, "seed": 0, "num_envs": 8},
        "actions": actions,
        "training": {"prototype_size": 8, "epochs": 4, "batch_size": 256, "seed": 0, "dagger": 0},
        "evaluation": {"episodes": 2},
    }
    path = folder / "manifest.yaml"
    path.write_text(yaml.safe_dump(manifest, sort_keys=False))
    return path


def test_wrap_a_dueling_cnn_state_dict_per_state_from_a_manifest_alone(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """(q, conv features), factory kwargs, BatchNorm per state; evaluate --agent from another directory; a changed
    factory is refused."""
    agent_dir = tmp_path / "agent"
    nets = _module(agent_dir)
    weights = agent_dir / "duel_cnn.pt"
    torch.save(nets.build_duel_cnn(**CNN_KWARGS).eval().state_dict(), weights)
    manifest = _cnn_manifest(agent_dir, batchnorm="per_state")
    result = runner.invoke(app, ["wrap", str(weights), str(manifest), "-o", str(tmp_path / "out"), "--no-progress"])
    assert result.exit_code == 0, result.output
    bundle = tmp_path / "out" / "dots.pwnet"
    meta = json.loads((bundle / "bundle.json").read_text())
    source = meta["source_agent"]
    assert source["latent"] == "output 1 of the agent's forward" and source["latent_size"] == 8 * 7 * 7
    assert source["spec"]["batchnorm"] == "per_state" and source["spec"]["factory_kwargs"] == CNN_KWARGS
    assert source["factory"]["name"] == "user_nets:build_duel_cnn" and source["factory"]["dir"] == str(agent_dir.resolve())
    assert source["batchnorm"]["mode"] == "per_state" and source["batchnorm"]["layers"] == "bn1 (BatchNorm2d), bn2 (BatchNorm2d)"

    # the per-state graph is the torch module in train mode at batch size 1, on real states
    obs = _states(DOTS, 120)
    observation, space = spaces_of(make_env(DOTS), DOTS)
    black_box = load_black_box(weights, load_manifest(manifest).agent, observation)
    trained_mode = nets.build_duel_cnn(**CNN_KWARGS)
    trained_mode.load_state_dict(torch.load(weights, weights_only=True))
    trained_mode.train()
    with torch.no_grad():
        rows = [trained_mode(torch.from_numpy(o[None].astype(np.float32))) for o in obs]
    q = np.concatenate([r[0].numpy() for r in rows])
    np.testing.assert_allclose(black_box.outputs(obs), q, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(black_box.latents(obs), np.concatenate([r[1].numpy() for r in rows]), rtol=1e-4, atol=1e-4)
    agreement = black_box.batchnorm_agreement(obs, black_box.action_map(space))  # against running statistics
    assert agreement is not None and agreement < 0.97  # the two modes are really different agents here

    # evaluate --agent from another directory finds the factory where wrap found it
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    evaluated = runner.invoke(app, ["evaluate", str(bundle), "--agent", str(weights), "--episodes", "2", "--json", "--no-record"])
    assert evaluated.exit_code == 0, evaluated.output
    assert json.loads(evaluated.stdout)["agent"]["is_source"] is True
    validated = runner.invoke(app, ["validate", str(bundle), "--agent", str(weights), "--episodes", "2", "--no-progress"])
    assert validated.exit_code == 0, validated.output

    # a changed factory source is refused
    (agent_dir / "user_nets.py").write_text(AGENT_SOURCE.replace("torch.manual_seed(4)", "torch.manual_seed(40)"))
    changed = runner.invoke(app, ["evaluate", str(bundle), "--agent", str(weights), "--episodes", "2", "--no-record"])
    assert changed.exit_code == 2, changed.output
    assert "has changed since the bundle was made" in " ".join(changed.output.split())


def test_disagreeing_batchnorm_modes_warn_when_the_manifest_does_not_choose(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    nets = _module(tmp_path)
    weights = tmp_path / "duel_cnn.pt"
    torch.save(nets.build_duel_cnn(**CNN_KWARGS).eval().state_dict(), weights)
    manifest = load_manifest(_cnn_manifest(tmp_path))
    observation, space = spaces_of(make_env(DOTS), DOTS)
    black_box = load_black_box(weights, manifest.agent, observation)
    assert black_box.details["batchnorm"] == "running"
    actions = black_box.action_map(space)
    data = run_episodes(DOTS, random_policy(space, 2), seed=0, episodes=4)
    warnings = batchnorm_warnings(black_box, manifest, data, actions)
    assert len(warnings) == 1 and "set agent.batchnorm: per_state" in warnings[0]
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("pwconvert: warning: the agent has BatchNorm layers (bn1 (BatchNorm2d), bn2 (BatchNorm2d))")
    assert black_box.batchnorm_check["chosen_in_manifest"] is False and black_box.batchnorm_check["agreement"] < 0.97
    chosen = load_manifest(_cnn_manifest(tmp_path, batchnorm="running"))
    assert batchnorm_warnings(black_box, chosen, data, actions) == [] and capsys.readouterr().err == ""


def test_inspect_takes_a_manifest_and_init_takes_a_factory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, wide_console: None) -> None:
    nets = _module(tmp_path)
    weights = tmp_path / "duel_cnn.pt"
    torch.save(nets.build_duel_cnn(**CNN_KWARGS).eval().state_dict(), weights)
    manifest = _cnn_manifest(tmp_path)
    monkeypatch.chdir(tmp_path.parent)  # the factory is found beside the manifest, not from the current directory
    result = runner.invoke(app, ["inspect", str(weights), "--manifest", str(manifest)])
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "bn1 (BatchNorm2d), bn2 (BatchNorm2d)" in text and "z = output 1 of the agent's forward (agent.latent)" in text
    assert "choose the same action on" in text and "random-policy states of PWConvertDots-v0" in text

    plain = tmp_path / "plain.pt"
    torch.save(nets.build_plain(4, 2).state_dict(), plain)
    written = tmp_path / "starter.yaml"
    result = runner.invoke(app, ["init", str(plain), "--env", "CartPole-v1", "--factory", "user_nets:build_plain",
                                 "--factory-kwargs", '{"n_in": 4, "n_actions": 2}', "-o", str(written)])
    assert result.exit_code == 0, result.output
    agent = yaml.safe_load(written.read_text())["agent"]
    assert agent["factory"] == "user_nets:build_plain" and agent["factory_kwargs"] == {"n_in": 4, "n_actions": 2} and agent["head"] == "2"
    assert load_manifest(written).agent.factory_kwargs == {"n_in": 4, "n_actions": 2}
    bad = runner.invoke(app, ["init", str(plain), "--env", "CartPole-v1", "--factory", "user_nets:build_plain", "--factory-kwargs", "[4, 2]"])
    assert bad.exit_code == 2 and "a JSON object" in bad.output
    dueling = runner.invoke(app, ["init", str(weights), "--env", "PWConvertDots-v0", "--factory", "user_nets:build_duel_cnn",
                                  "--factory-kwargs", json.dumps(CNN_KWARGS), "--output-index", "0", "-o", str(written)])
    assert dueling.exit_code == 0, dueling.output
    agent = yaml.safe_load(written.read_text())["agent"]
    assert agent["latent"] == {"output": 1} and agent["output"] == 0 and "agent.batchnorm" in written.read_text()


def test_the_manifest_schema_takes_the_agent_keys(tmp_path: Path) -> None:
    manifest = _cnn_manifest(tmp_path, batchnorm="per_state")
    agent = load_manifest(manifest).agent
    assert agent.output == 0 and agent.latent_output == 1 and agent.latent_layer is None and agent.batchnorm == "per_state"
    for bad in ({"batchnorm": "train"}, {"latent": {"output": -1}}, {"latent": {"index": 1}}, {"output": "q"}, {"factory_kwargs": [1]}):
        folder = tmp_path / f"bad_{list(bad)[0]}_{abs(hash(json.dumps(bad)))}"
        folder.mkdir()
        path = _cnn_manifest(folder, **bad)
        result = runner.invoke(app, ["wrap", str(folder / "x.pt"), str(path)])
        assert result.exit_code == 2, (bad, result.output)
        assert "agent" in result.output
