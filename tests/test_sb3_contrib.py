"""sb3-contrib zips (QR-DQN, TQC, TRPO, ARS): rebuilt like stable-baselines3's, against the models' own predict()."""

from __future__ import annotations

import base64
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from sb3_zoo import evil_pickle, rewrite_zip
from typer.testing import CliRunner

from pwconvert.agents import load_black_box
from pwconvert.cli.app import app
from pwconvert.errors import AgentError
from pwconvert.manifest import AgentSpec, EnvSpec
from pwconvert.pipeline.collect import random_policy, run_episodes
from pwconvert.pipeline.envs import make_env, spaces_of

pytest.importorskip("sb3_contrib")
runner = CliRunner()

# name: (algorithm, policy, env id, constructor options, training steps)
CONTRIB = {
    "qrdqn": ("QRDQN", "MlpPolicy", "CartPole-v1", {"learning_starts": 50, "buffer_size": 1000, "policy_kwargs": {"net_arch": [32, 32], "n_quantiles": 10}}, 300),
    # n_quantiles left at its default (200): not in the zip's policy_kwargs, so read from the last layer's shape
    "qrdqn-default": ("QRDQN", "MlpPolicy", "CartPole-v1", {"learning_starts": 50, "buffer_size": 1000, "policy_kwargs": {"net_arch": [32]}}, 120),
    "tqc": ("TQC", "MlpPolicy", "Pendulum-v1", {"learning_starts": 100, "buffer_size": 1000,
                                   "policy_kwargs": {"net_arch": [32, 32], "n_quantiles": 5, "n_critics": 2}}, 160),
    "trpo": ("TRPO", "MlpPolicy", "CartPole-v1", {"n_steps": 128, "batch_size": 64, "policy_kwargs": {"net_arch": [32, 32]}}, 256),
    # the linear policy: no bias, no hidden layer; the MLP policy squashes Box actions with a final Tanh by default
    "ars-linear": ("ARS", "LinearPolicy", "CartPole-v1", {"n_delta": 2}, 200),
    "ars-mlp": ("ARS", "MlpPolicy", "Pendulum-v1", {"n_delta": 2, "policy_kwargs": {"net_arch": [16, 16]}}, 400),
    "ars-mlp-discrete": ("ARS", "MlpPolicy", "CartPole-v1", {"n_delta": 2, "policy_kwargs": {"net_arch": [16]}}, 200),
}
HEADS = {"qrdqn": "quantile_net.quantile_net.4", "qrdqn-default": "quantile_net.quantile_net.2", "tqc": "actor.mu"}
QUANTILES = {"qrdqn": 10, "qrdqn-default": 200}


@pytest.fixture(scope="module")
def contrib_zoo(tmp_path_factory: pytest.TempPathFactory):
    """`contrib_zoo(name)`: (model, zip path, env id), trained once per module."""
    import sb3_contrib

    folder = tmp_path_factory.mktemp("sb3_contrib")
    trained: dict[str, tuple] = {}

    def get(name: str):
        if name not in trained:
            algorithm, policy, env_id, options, steps = CONTRIB[name]
            model = getattr(sb3_contrib, algorithm)(policy, make_env(EnvSpec(env_id)), seed=0, verbose=0, device="cpu", **options)
            model.learn(total_timesteps=steps)
            path = folder / f"{name}.zip"
            model.save(path)
            trained[name] = (model, path, env_id)
        return trained[name]

    return get


def _spaces(env_id: str):
    spec = EnvSpec(env_id)
    return spaces_of(make_env(spec), spec)


def _states(env_id: str, n: int = 200) -> np.ndarray:
    spec = EnvSpec(env_id)
    _, space = spaces_of(make_env(spec), spec)
    return np.asarray(run_episodes(spec, random_policy(space, 3), seed=7, steps=n).obs)


def _check_reproduces(black_box, model, env_id: str) -> None:
    """The black box's env actions are the model's deterministic predict() on real states, and its split holds."""
    _, space = _spaces(env_id)
    obs = _states(env_id)
    assert len(obs) >= 200
    ours, extras = black_box.act(obs, black_box.action_map(space))
    theirs, _ = model.predict(obs, deterministic=True)
    if space.discrete:
        np.testing.assert_array_equal(ours, theirs)
    else:
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-4)
    assert black_box.verify_split(obs, env_id) < 1e-3


@pytest.mark.parametrize("name", ["qrdqn", "qrdqn-default"])
def test_qrdqn_reproduces_predict(name: str, contrib_zoo) -> None:
    import torch

    model, path, env_id = contrib_zoo(name)
    observation, space = _spaces(env_id)
    black_box = load_black_box(path, AgentSpec(), observation)
    assert black_box.format == "sb3" and black_box.details["algorithm"] == "QR-DQN"
    assert black_box.head.name == HEADS[name]
    assert black_box.output_size == space.size  # the quantiles are folded into one output per action
    assert f"mean over {QUANTILES[name]} quantiles" in black_box.details["postprocessing"]
    _check_reproduces(black_box, model, env_id)
    # the head's outputs are QR-DQN's mean Q-values themselves, not just something with the same argmax
    obs = _states(env_id)
    _, extras = black_box.act(obs, black_box.action_map(space))
    with torch.no_grad():
        q_values = model.policy.quantile_net(torch.as_tensor(obs, dtype=torch.float32)).mean(dim=1).numpy()
    np.testing.assert_allclose(extras["outputs"], q_values, rtol=1e-5, atol=1e-5)


def test_tqc_reproduces_predict(contrib_zoo) -> None:
    model, path, env_id = contrib_zoo("tqc")
    observation, _ = _spaces(env_id)
    black_box = load_black_box(path, AgentSpec(), observation)
    assert black_box.format == "sb3" and black_box.details["algorithm"] == "TQC"
    assert black_box.head.name == "actor.mu"
    assert black_box.squash == "tanh" and black_box.rescale
    assert black_box.details["postprocessing"] == "tanh, unscale to bounds"
    _check_reproduces(black_box, model, env_id)


def test_trpo_reproduces_predict(contrib_zoo) -> None:
    model, path, env_id = contrib_zoo("trpo")
    observation, _ = _spaces(env_id)
    black_box = load_black_box(path, AgentSpec(), observation)
    assert black_box.format == "sb3" and black_box.details["algorithm"] == "actor-critic (PPO/A2C)"
    assert black_box.head.name == "action_net"
    _check_reproduces(black_box, model, env_id)


# name: (policy, head, latent size, squash, post-processing)
ARS = {
    "ars-linear": ("LinearPolicy", "action_net.0", 4, "identity", "argmax"),
    "ars-mlp": ("MlpPolicy", "action_net.4", 16, "tanh", "tanh, unscale to bounds"),
    "ars-mlp-discrete": ("MlpPolicy", "action_net.2", 16, "identity", "argmax"),
}


@pytest.mark.parametrize("name", sorted(ARS))
def test_ars_reproduces_predict(name: str, contrib_zoo) -> None:
    model, path, env_id = contrib_zoo(name)
    observation, _ = _spaces(env_id)
    black_box = load_black_box(path, AgentSpec(), observation)
    assert black_box.format == "sb3" and black_box.details["algorithm"] == "ARS"
    described = (black_box.details["policy"], black_box.head.name, black_box.latent_size, black_box.squash, black_box.details["postprocessing"])
    assert described == ARS[name]
    _check_reproduces(black_box, model, env_id)


def _refuse(*args, **kwargs):
    raise AssertionError("pwconvert unpickled something of an SB3 zip")


@pytest.mark.parametrize("name", ["qrdqn", "tqc"])
def test_zips_load_without_unpickling(name: str, contrib_zoo, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import cloudpickle
    import stable_baselines3.common.save_util as save_util

    model, path, env_id = contrib_zoo(name)
    marker = tmp_path / "pwned"
    payload = base64.b64encode(evil_pickle(marker)).decode()

    def poison_all_pickles(item: str, content: bytes) -> bytes:
        if item == "data":
            data = json.loads(content)
            poisoned = 0
            for value in data.values():
                if isinstance(value, dict) and ":serialized:" in value:
                    value[":serialized:"] = payload
                    poisoned += 1
            assert poisoned >= 3  # policy_class, spaces, policy_kwargs, ...
            return json.dumps(data).encode()
        return evil_pickle(marker) if item.endswith(".pth") and item != "policy.pth" else content

    evil_zip = rewrite_zip(path, tmp_path / "evil.zip", poison_all_pickles)
    for module, attr in ((pickle, "loads"), (pickle, "load"), (cloudpickle, "loads"), (cloudpickle, "load"),
                         (save_util, "load_from_zip_file"), (save_util, "json_to_data")):
        monkeypatch.setattr(module, attr, _refuse)
    observation, _ = _spaces(env_id)
    black_box = load_black_box(evil_zip, AgentSpec(), observation)
    monkeypatch.undo()
    assert not marker.exists()
    assert black_box.head.name == HEADS[name]
    _check_reproduces(black_box, model, env_id)


def test_unsupported_policies_list_qrdqn_and_tqc(contrib_zoo, tmp_path: Path) -> None:
    _, path, _ = contrib_zoo("qrdqn")

    def recurrent(item: str, content: bytes) -> bytes:
        if item != "data":
            return content
        data = json.loads(content)
        data["policy_class"]["__module__"] = "sb3_contrib.ppo_recurrent.policies"
        return json.dumps(data).encode()

    other = rewrite_zip(path, tmp_path / "recurrent.zip", recurrent)
    with pytest.raises(AgentError, match=r"sb3_contrib.ppo_recurrent.policies' is not supported.*PPO, A2C, DQN, SAC and TD3.*QR-DQN, TQC, TRPO and ARS"):
        load_black_box(other, AgentSpec(), None)


def test_qrdqn_quantile_count_must_match_the_weights(contrib_zoo, tmp_path: Path) -> None:
    _, path, _ = contrib_zoo("qrdqn")

    def seven_quantiles(item: str, content: bytes) -> bytes:
        if item != "data":
            return content
        data = json.loads(content)
        data["policy_kwargs"]["n_quantiles"] = 7
        return json.dumps(data).encode()

    wrong = rewrite_zip(path, tmp_path / "seven.zip", seven_quantiles)
    with pytest.raises(AgentError, match="declare 7 quantiles, but quantile_net.quantile_net.4 has 20 outputs for 2 actions"):
        load_black_box(wrong, AgentSpec(), None)


@pytest.mark.parametrize("name", ["qrdqn", "tqc"])
def test_inspect_names_sb3s_layers(name: str, contrib_zoo) -> None:
    _, path, _ = contrib_zoo(name)
    result = runner.invoke(app, ["inspect", str(path)])
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert HEADS[name] in text
    assert ("QR-DQN" if name == "qrdqn" else "TQC") in text
    if name == "qrdqn":
        assert "mean over 10 quantiles" in text
