"""Minari in and out: a wrap from an offline dataset that another policy recorded, bad datasets, and a wrap's data
written back as a dataset."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml
from conftest import EXAMPLE_AGENT, quick_manifest
from typer.testing import CliRunner

from pwconvert.cli.app import app
from pwconvert.manifest import load_manifest
from pwconvert.pipeline.envs import make_env, spaces_of

minari = pytest.importorskip("minari")
pytest.importorskip("jax")  # DataCollector needs minari[create]

runner = CliRunner()
DATASET = "cartpole/noisy-v0"
NOISE = 0.3
"""Share of the recording policy's steps that take a random action: the dataset's actions are not the agent's."""


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Minari root holding DATASET: 12 seeded CartPole episodes of the example agent with NOISE random actions."""
    folder = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(folder))
        black_box, actions = _example_black_box(folder)
        rng = np.random.default_rng(7)
        env = minari.DataCollector(gym.make("CartPole-v1"))
        for k in range(12):
            obs, _ = env.reset(seed=100 + k)
            done = False
            while not done:
                action = int(black_box.act(obs[None], actions)[0][0]) if rng.random() >= NOISE else int(rng.integers(2))
                obs, _, terminated, truncated, _ = env.step(action)
                done = terminated or truncated
        env.create_dataset(DATASET, algorithm_name="example agent with random actions")
        env.close()
    return folder


def _example_black_box(folder: Path):
    from pwconvert.agents import load_black_box

    manifest = load_manifest(quick_manifest(folder / "probe.yaml"))
    env = make_env(manifest.env)
    observation, action_space = spaces_of(env, manifest.env)
    env.close()
    black_box = load_black_box(EXAMPLE_AGENT, manifest.agent, observation, False)
    return black_box, black_box.action_map(action_space)


@pytest.fixture
def in_root(root: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def test_source_relabels_every_state_with_the_black_box(in_root: Path, tmp_path: Path) -> None:
    from pwconvert.pipeline.sources import data_source

    manifest = load_manifest(quick_manifest(tmp_path / "m.yaml", data={"minari": DATASET}))
    black_box, actions = _example_black_box(tmp_path)
    data = data_source(manifest).collect(lambda obs: black_box.act(obs, actions), seed=0)
    dataset = minari.load_dataset(DATASET)
    stored = np.concatenate([e.observations[:-1] for e in dataset.iterate_episodes()])
    recorded = np.concatenate([e.actions for e in dataset.iterate_episodes()])
    assert len(data) == dataset.total_steps and len(data.episode_seeds) == 12
    np.testing.assert_array_equal(np.asarray(data.obs), stored)
    np.testing.assert_array_equal(data.actions, black_box.act(stored, actions)[0])  # the labels are the agent's
    np.testing.assert_array_equal(data.taken, recorded)  # what was executed is the dataset's
    assert np.mean(data.actions != recorded) > NOISE / 4  # so the two differ where the recording policy explored
    assert list(data.episode_seeds) == list(range(100, 112))
    first = data_source(manifest).collect(lambda obs: black_box.act(obs, actions), seed=0, episodes=3)
    assert len(first.episode_seeds) == 3 and len(first) == int(data.episode_lengths[:3].sum())
    budget = data_source(manifest).collect(lambda obs: black_box.act(obs, actions), seed=0, steps=50)
    assert len(budget) == 50 and not budget.episode_complete[-1] or budget.episode_lengths[-1] == data.episode_lengths[len(budget.episode_seeds) - 1]


def test_wrap_from_a_dataset_agrees_with_the_agent_live(in_root: Path, tmp_path: Path) -> None:
    from pwconvert.pipeline.frames import replay_frame
    from pwconvert.pipeline.wrap import wrap
    from pwconvert.runtime import Bundle

    manifest = quick_manifest(tmp_path / "m.yaml", data={"minari": DATASET}, training={"prototype_size": 16, "seed": 0}, evaluation={"episodes": 4})
    result = wrap(EXAMPLE_AGENT, manifest, tmp_path / "out")
    assert result.validation.passed
    meta = Bundle.load(result.bundle).meta
    assert meta["data"]["source"] == {"minari": DATASET}
    assert meta["data"]["states"] == minari.load_dataset(DATASET).total_steps
    assert result.evaluation["on_policy"]["value"] >= 0.9  # live episodes: the bundle drives, the agent labels
    assert result.evaluation["pwnet"]["mean"] >= 150
    # the dataset recorded its reset seeds, so a stored state replays to its frame
    data = _source_data(tmp_path)
    assert replay_frame(load_manifest(manifest).env, data, 40) is not None
    data.episode_seeds[:] = -1  # a dataset reset without seeds: no replay, the picture is the observation view alone
    assert replay_frame(load_manifest(manifest).env, data, 40) is None


def _source_data(tmp_path: Path):
    from pwconvert.pipeline.sources import data_source

    black_box, actions = _example_black_box(tmp_path)
    return data_source(load_manifest(quick_manifest(tmp_path / "s.yaml", data={"minari": DATASET}))).collect(lambda obs: black_box.act(obs, actions), seed=0)


def _wrap_cli(tmp_path: Path, data: dict, *extra: str):
    manifest = quick_manifest(tmp_path / "bad.yaml", data=data)
    result = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(tmp_path / "out"), "--no-progress", *extra])
    assert result.exit_code == 2, (result.output, result.exception)
    assert "Traceback" not in result.output and not (tmp_path / "out").exists()
    return " ".join(result.output.split())


def test_a_missing_dataset_names_the_field_and_the_fix(in_root: Path, tmp_path: Path) -> None:
    text = _wrap_cli(tmp_path, {"minari": "cartpole/absent-v0"})
    assert "bad.yaml" in text and "data.minari 'cartpole/absent-v0'" in text and "minari list local" in text


def test_a_dataset_of_another_env_does_not_fit(in_root: Path, tmp_path: Path) -> None:
    env = minari.DataCollector(gym.make("MountainCar-v0"))
    env.reset(seed=0)
    for _ in range(5):
        env.step(0)
    env.step(0)
    folder = tmp_path / "mountaincar"
    env.create_dataset("mountaincar/few-v0")
    env.close()
    (in_root / "mountaincar" / "few-v0").rename(folder)  # a dataset directory given by path, relative to the manifest
    text = _wrap_cli(tmp_path, {"minari": "mountaincar"})
    assert "does not fit the agent" in text and "(2,)" in text and "CartPole-v1" in text


def test_without_minari_installed_the_message_says_how(in_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "minari", None)  # import minari raises ImportError
    text = _wrap_cli(tmp_path, {"minari": DATASET})
    assert "data.minari needs the minari package" in text and "pip install" in text


def test_wrap_writes_its_data_as_a_minari_dataset(in_root: Path, tmp_path: Path) -> None:
    manifest = quick_manifest(tmp_path / "m.yaml", data={"episodes": 4, "seed": 3}, evaluation={"episodes": 0}, training={"prototype_size": 8, "epochs": 2, "dagger": 0})
    result = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(tmp_path / "out"), "--no-progress", "--minari-out", "pwconvert/out-v0"])
    assert result.exit_code == 0, result.output
    written = minari.load_dataset("pwconvert/out-v0")
    black_box, actions = _example_black_box(tmp_path)
    assert written.total_episodes == 4
    for k, episode in enumerate(written.iterate_episodes()):
        states = episode.observations[:-1]
        chosen, extras = black_box.act(states, actions)
        np.testing.assert_array_equal(episode.actions, chosen)
        np.testing.assert_allclose(episode.infos["latents"][:-1], extras["latents"], rtol=1e-6, atol=1e-6)
        assert episode.terminations[-1] or episode.truncations[-1]
        env = make_env(load_manifest(manifest).env)
        first, _ = env.reset(seed=3 + k)  # episode k of the wrap is seeded data.seed + k
        env.close()
        np.testing.assert_array_equal(episode.observations[0], first)
    again = runner.invoke(app, ["wrap", str(EXAMPLE_AGENT), str(manifest), "-o", str(tmp_path / "out2"), "--no-progress", "--minari-out", "pwconvert/out-v0"])
    assert again.exit_code == 2 and "already exists" in again.output and not (tmp_path / "out2").exists()


def test_a_bad_output_id_is_refused_before_any_work(in_root: Path, tmp_path: Path) -> None:
    text = _wrap_cli(tmp_path, {"episodes": 2}, "--minari-out", "not an id")
    assert "--minari-out 'not an id' is not a Minari dataset id" in text


def test_the_schema_takes_data_minari(tmp_path: Path) -> None:
    manifest = load_manifest(quick_manifest(tmp_path / "m.yaml", data={"minari": "cartpole/noisy-v0", "steps": 100}))
    assert manifest.data.minari == "cartpole/noisy-v0" and manifest.data.steps == 100 and manifest.data.episodes is None
    assert load_manifest(quick_manifest(tmp_path / "a.yaml", data={"minari": "x-v0"})).data.episodes is None  # all episodes
    with pytest.raises(Exception, match="minari"):
        load_manifest(quick_manifest(tmp_path / "b.yaml", data={"minari": 3}))
    assert yaml.safe_load((tmp_path / "m.yaml").read_text())["data"]["minari"] == "cartpole/noisy-v0"


def test_without_the_environment_the_wrap_learns_from_the_dataset_alone(in_root: Path, tmp_path: Path) -> None:
    """An env id that cannot be made here (it was registered while recording only): no DAgger, no evaluation, a warning."""
    from pwconvert.pipeline.wrap import wrap
    from pwconvert.runtime import Bundle

    gone = "PWConvertGoneCartPole-v1"
    gym.register(gone, entry_point="gymnasium.envs.classic_control.cartpole:CartPoleEnv", max_episode_steps=500)
    try:
        black_box, actions = _example_black_box(tmp_path)
        env = minari.DataCollector(gym.make(gone))
        for k in range(8):
            obs, _ = env.reset(seed=k)
            done = False
            while not done:
                obs, _, terminated, truncated, _ = env.step(int(black_box.act(obs[None], actions)[0][0]))
                done = terminated or truncated
        env.create_dataset("gone/cartpole-v0")
        env.close()
    finally:
        del gym.registry[gone]
    manifest = quick_manifest(tmp_path / "m.yaml", env={"id": gone}, data={"minari": "gone/cartpole-v0"}, training={"prototype_size": 16, "seed": 0})
    result = wrap(EXAMPLE_AGENT, manifest, tmp_path / "out")
    assert result.validation.passed and result.evaluation is None and len(result.dagger) <= 1
    assert any("cannot be made here" in w for w in result.warnings)
    bundle = Bundle.load(result.bundle)
    assert any("learns from data.minari alone" in w for w in bundle.meta["data"]["warnings"])
    states = np.concatenate([e.observations[:-1] for e in minari.load_dataset("gone/cartpole-v0").iterate_episodes()])
    assert np.mean(bundle.run(states)["action"] == black_box.act(states, actions)[0]) >= 0.95
