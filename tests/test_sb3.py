"""stable-baselines3 zips: every algorithm and policy pwconvert rebuilds, against SB3's own predict()."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import quick_manifest
from sb3_zoo import SPECS, WRAPPERS, evil_pickle, rewrite_zip
from typer.testing import CliRunner

from pwconvert.agents import load_black_box
from pwconvert.cli.app import app
from pwconvert.errors import AgentError
from pwconvert.manifest import AgentSpec, EnvSpec
from pwconvert.pipeline.collect import random_policy, run_episodes
from pwconvert.pipeline.envs import make_env, spaces_of
from pwconvert.pipeline.validate import BUNDLE_CHECKS

runner = CliRunner()
NAMES = sorted(SPECS)


def _states(env_id: str, n: int = 120, wrappers=()) -> np.ndarray:
    spec = EnvSpec(env_id, wrappers=wrappers)
    _, space = spaces_of(make_env(spec), spec)
    return np.asarray(run_episodes(spec, random_policy(space, 3), seed=7, steps=n).obs)


def _sb3_predict(zoo, obs: np.ndarray) -> np.ndarray:
    import stable_baselines3 as sb3

    model = getattr(sb3, zoo.algorithm).load(zoo.path, device="cpu")
    actions, _ = model.predict(obs, deterministic=True)
    return actions


@pytest.mark.parametrize("name", NAMES)
def test_rebuilt_policy_reproduces_sb3_predict(name: str, sb3_zoo) -> None:
    zoo = sb3_zoo(name)
    spec = EnvSpec(zoo.env_id, wrappers=WRAPPERS.get(name, ()))
    observation, space = spaces_of(make_env(spec), spec)
    black_box = load_black_box(zoo.path, AgentSpec(), observation)
    assert black_box.format == "sb3" and black_box.details["algorithm"].split()[0] in (zoo.algorithm, "actor-critic")
    obs = _states(zoo.env_id, wrappers=spec.wrappers)  # in the env's own dtype (uint8 pixels), as SB3 sees them
    ours, extras = black_box.act(obs, black_box.action_map(space))
    theirs = _sb3_predict(zoo, obs)
    if space.discrete:
        np.testing.assert_array_equal(ours, theirs)
    else:
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-4)
    assert extras["latents"].shape == (len(obs), black_box.latent_size)
    assert black_box.verify_split(obs, zoo.env_id) < 1e-3


HEADS = {"ppo": "action_net", "a2c": "action_net", "dqn": "q_net.q_net.4", "ppo-box": "action_net", "a2c-box": "action_net",
         "sac": "actor.mu", "td3": "actor.mu.4", "ppo-cnn": "action_net", "dqn-cnn": "q_net.q_net.0", "sac-cnn": "actor.mu",
         "td3-cnn": "actor.mu.4", "ppo-stacked": "action_net"}


@pytest.mark.parametrize("name", NAMES)
def test_inspect_reads_the_zip_without_an_env(name: str, sb3_zoo) -> None:
    zoo = sb3_zoo(name)
    result = runner.invoke(app, ["inspect", str(zoo.path)])
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert f"head (final linear layer) │ {HEADS[name]} (" in text
    for field in ("latent size", "observation space", "action space", zoo.policy, "algorithm", "split check"):
        assert field in text


def _manifest_for(zoo, tmp_path: Path) -> Path:
    spec = EnvSpec(zoo.env_id, wrappers=WRAPPERS.get(zoo.path.stem, ()))
    _, space = spaces_of(make_env(spec), spec)
    if space.discrete:
        actions = [{"name": f"action {i}", "prototypes": [{"name": f"p{i}", "weight": 1.0, "state": {"select": "random"}}]} for i in range(space.size)]
    else:
        actions = [
            {"name": f"dim {i}", "activation": "tanh", "prototypes": [
                {"name": f"plus {i}", "weight": 1.0, "state": {"ideal": [1.0 if j == i else 0.0 for j in range(space.size)]}},
                {"name": f"minus {i}", "weight": -1.0, "state": {"ideal": [-1.0 if j == i else 0.0 for j in range(space.size)]}},
            ]}
            for i in range(space.size)
        ]
    wrappers = [{"name": n, "kwargs": k} for n, k in WRAPPERS.get(zoo.path.stem, ())]
    # validate --agent bounds the fresh MSE by the recorded on-policy MSE: two evaluation episodes (quick_manifest's)
    # make that recorded figure too noisy to bound anything, so continuous agents record it on ten
    evaluation = {"episodes": 2 if space.discrete else 10}
    return quick_manifest(
        tmp_path / "m.yaml", name=zoo.path.stem, env={"id": zoo.env_id, "wrappers": wrappers}, agent={"format": "sb3", "head": None},
        data={"episodes": 6, "seed": 0}, actions=actions, evaluation=evaluation,
    )


@pytest.mark.parametrize("name", NAMES)
def test_wrap_then_validate(name: str, sb3_zoo, tmp_path: Path) -> None:
    zoo = sb3_zoo(name)
    result = runner.invoke(app, ["wrap", str(zoo.path), str(_manifest_for(zoo, tmp_path)), "-o", str(tmp_path / "out"), "--no-progress"])
    assert result.exit_code == 0, result.output
    bundle = tmp_path / "out" / f"{zoo.path.stem}.pwnet"
    check = runner.invoke(app, ["validate", str(bundle), "--agent", str(zoo.path), "--episodes", "2"])
    verdicts = {line.split()[1]: line.split()[0] for line in check.output.splitlines() if line.startswith(("PASS ", "FAIL "))}
    assert set(verdicts) == {name for name, _ in BUNDLE_CHECKS} | {"agent-source", "agent-fidelity"}, check.output
    assert check.exit_code == 0 and set(verdicts.values()) == {"PASS"}, check.output
    meta = json.loads((bundle / "bundle.json").read_text())
    assert meta["source_agent"]["format"] == "sb3" and meta["source_agent"]["head"] == HEADS[name]
    if SPECS[name][2] in ("Pendulum-v1",) and SPECS[name][0] in ("SAC", "TD3"):
        assert meta["action_map"] == {"type": "affine+clip", "squash_of_black_box": "tanh", "offset": [0.0], "scale": [2.0]}


def test_a_zip_with_malicious_pickles_is_read_without_running_them(sb3_zoo, tmp_path: Path) -> None:
    zoo = sb3_zoo("ppo")
    marker = tmp_path / "pwned"
    payload = base64.b64encode(evil_pickle(marker)).decode()
    # the payload is live: unpickling it in another process creates the marker
    probe = tmp_path / "probe"
    subprocess.run([sys.executable, "-c", f"import pickle, base64; pickle.loads(base64.b64decode('{base64.b64encode(evil_pickle(probe)).decode()}'))"], check=True)
    assert probe.exists()

    def poison_all_pickles(item: str, content: bytes) -> bytes:
        if item == "data":
            data = json.loads(content)
            for value in data.values():
                if isinstance(value, dict) and ":serialized:" in value:
                    value[":serialized:"] = payload
            return json.dumps(data).encode()
        return evil_pickle(marker) if item in ("pytorch_variables.pth", "policy.optimizer.pth") else content

    evil_zip = rewrite_zip(zoo.path, tmp_path / "evil.zip", poison_all_pickles)
    spec = EnvSpec("CartPole-v1")
    black_box = load_black_box(evil_zip, AgentSpec(), spaces_of(make_env(spec), spec)[0])
    assert black_box.head.name == "action_net"
    assert not marker.exists()

    poisoned = rewrite_zip(zoo.path, tmp_path / "poisoned.zip", lambda item, content: evil_pickle(marker) if item == "policy.pth" else content)
    with pytest.raises(AgentError, match="policy.pth is not a plain state dict"):
        load_black_box(poisoned, AgentSpec(), None)
    assert not marker.exists()


def test_vecnormalize_statistics_join_the_graph(tmp_path: Path) -> None:
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), norm_obs=True, norm_reward=True, clip_obs=5.0)
    model = PPO("MlpPolicy", venv, n_steps=128, batch_size=64, n_epochs=1, seed=0, verbose=0)
    model.learn(256)
    model.save(tmp_path / "ppo.zip")
    venv.save(tmp_path / "vecnormalize.pkl")
    spec = EnvSpec("Pendulum-v1")
    observation, space = spaces_of(make_env(spec), spec)
    black_box = load_black_box(tmp_path / "ppo.zip", AgentSpec(), observation, vecnormalize=tmp_path / "vecnormalize.pkl")
    assert "VecNormalize" in black_box.details["preprocessing"]
    obs = _states("Pendulum-v1")
    venv.training = False
    theirs, _ = model.predict(venv.normalize_obs(obs), deterministic=True)
    ours, _ = black_box.act(obs, black_box.action_map(space))
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-4)
    with pytest.raises(AgentError, match="trained inside VecNormalize.*--vecnormalize FILE"):  # without them it acts otherwise
        load_black_box(tmp_path / "ppo.zip", AgentSpec(), observation)
    with pytest.raises(AgentError, match="VecNormalize statistics.*not an agent.*--vecnormalize FILE"):  # the two files swapped
        load_black_box(tmp_path / "vecnormalize.pkl", AgentSpec(), observation)

    marker = tmp_path / "pwned"
    (tmp_path / "evil.pkl").write_bytes(evil_pickle(marker))
    with pytest.raises(AgentError, match="no observation statistics"):
        load_black_box(tmp_path / "ppo.zip", AgentSpec(), observation, vecnormalize=tmp_path / "evil.pkl")
    assert not marker.exists()

    manifest = quick_manifest(tmp_path / "m.yaml", name="pendulum", env={"id": "Pendulum-v1"}, agent={"format": "sb3", "head": None}, data={"episodes": 4, "seed": 0},
                              actions=[{"name": "torque", "activation": "identity", "prototypes": [
                                  {"name": "left", "weight": 1.0, "state": {"ideal": [2.0]}}, {"name": "right", "weight": -1.0, "state": {"ideal": [-2.0]}}]}])
    result = runner.invoke(app, ["wrap", str(tmp_path / "ppo.zip"), str(manifest), "-o", str(tmp_path / "out"), "--vecnormalize", str(tmp_path / "vecnormalize.pkl"), "--no-progress"])
    assert result.exit_code == 0, result.output
    meta = json.loads((tmp_path / "out" / "pendulum.pwnet" / "bundle.json").read_text())
    assert meta["source_agent"]["details"]["vecnormalize_sha256"]

    bundle = str(tmp_path / "out" / "pendulum.pwnet")
    check = ["evaluate", bundle, "--agent", str(tmp_path / "ppo.zip"), "--episodes", "1", "--no-progress"]
    result = runner.invoke(app, check)  # the agent checked without the statistics it was wrapped with
    assert result.exit_code == 2 and "wrapped with VecNormalize statistics" in result.output, result.output
    other = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), norm_obs=True)
    other.save(tmp_path / "other.pkl")
    result = runner.invoke(app, [*check, "--vecnormalize", str(tmp_path / "other.pkl")])
    assert result.exit_code == 2 and "not the statistics" in result.output, result.output
    result = runner.invoke(app, [*check, "--vecnormalize", str(tmp_path / "vecnormalize.pkl")])
    assert result.exit_code == 0, result.output

    for command in (["init", str(tmp_path / "ppo.zip"), "--env", "Pendulum-v1", "-o", str(tmp_path / "init.yaml")], ["inspect", str(tmp_path / "ppo.zip"), "--env", "Pendulum-v1"]):
        result = runner.invoke(app, command)
        assert result.exit_code == 2 and "trained inside VecNormalize" in result.output, result.output
        result = runner.invoke(app, [*command, "--vecnormalize", str(tmp_path / "vecnormalize.pkl")])
        assert result.exit_code == 0, result.output
        assert command[0] != "inspect" or "VecNormalize" in result.output


def test_vecnormalize_of_rewards_only_is_confirmed_by_its_file(tmp_path: Path) -> None:
    """norm_obs=False: the zip alone cannot tell, the file says the policy saw the environment's own observations."""
    import gymnasium as gym
    from stable_baselines3 import A2C
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: gym.make("CartPole-v1")]), norm_obs=False, norm_reward=True)
    model = A2C("MlpPolicy", venv, n_steps=8, seed=0, verbose=0).learn(64)
    model.save(tmp_path / "a2c.zip")
    venv.save(tmp_path / "vecnormalize.pkl")
    spec = EnvSpec("CartPole-v1")
    observation, space = spaces_of(make_env(spec), spec)
    with pytest.raises(AgentError, match="trained inside VecNormalize"):
        load_black_box(tmp_path / "a2c.zip", AgentSpec(), observation)
    black_box = load_black_box(tmp_path / "a2c.zip", AgentSpec(), observation, vecnormalize=tmp_path / "vecnormalize.pkl")
    assert black_box.details["preprocessing"] == "flatten" and black_box.details["vecnormalize_sha256"]
    obs = _states("CartPole-v1")
    theirs, _ = model.predict(obs, deterministic=True)
    ours, _ = black_box.act(obs, black_box.action_map(space))
    np.testing.assert_array_equal(ours, theirs)


def test_unsupported_policies_are_explained(sb3_zoo, tmp_path: Path) -> None:
    zoo = sb3_zoo("ppo")

    def other_library(item: str, content: bytes) -> bytes:
        if item != "data":
            return content
        data = json.loads(content)
        data["policy_class"]["__module__"] = "sb3_contrib.ppo_recurrent.policies"
        return json.dumps(data).encode()

    custom = rewrite_zip(zoo.path, tmp_path / "custom.zip", other_library)
    with pytest.raises(AgentError, match="sb3_contrib.ppo_recurrent.policies' is not supported.*PPO, A2C, DQN, SAC and TD3"):
        load_black_box(custom, AgentSpec(), None)


def test_a_wrong_environment_is_reported(sb3_zoo, tmp_path: Path) -> None:
    zoo = sb3_zoo("sac")
    manifest = quick_manifest(tmp_path / "m.yaml", env={"id": "MountainCarContinuous-v0"}, agent={"format": "sb3", "head": None},
                              actions=[{"name": "force", "prototypes": [{"name": "push", "weight": 1.0, "state": {"ideal": [1.0]}}]}])
    result = runner.invoke(app, ["wrap", str(zoo.path), str(manifest), "-o", str(tmp_path / "out"), "--no-progress"])
    assert result.exit_code == 2
    assert "trained on observations of shape (3,), but the environment gives (2,)" in result.output
