"""Agents as users have them (issue 19): epsilon exploration, warnings about the data, tuple kwargs, compact bounds."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml
from conftest import EXAMPLE_AGENT, quick_manifest
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from pwconvert.manifest import EnvSpec, load_manifest
from pwconvert.pipeline.collect import run_episodes
from pwconvert.pipeline.diagnostics import block_split, data_warnings, repeated_episodes
from pwconvert.pipeline.envs import make_env
from pwconvert.pipeline.frames import replay_frame
from pwconvert.pipeline.train import split_rows
from pwconvert.schema_validation import schema_problems
from pwconvert.spaces import ObservationSpace

CARTPOLE = EnvSpec("CartPole-v1")
FIXED = "PWConvertFixedCartPole-v0"


class FixedStartCartPole(CartPoleEnv):
    """CartPole that always starts from the same state, whatever the seed (a deterministic setting), with the
    observation bounds declared uniform (+-5) so that its bundle writes them as scalars."""

    def __init__(self, render_mode: str | None = None) -> None:
        super().__init__(render_mode=render_mode)
        self.observation_space = gym.spaces.Box(-5.0, 5.0, (4,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        return super().reset(seed=0)


if FIXED not in gym.registry:
    gym.register(FIXED, entry_point=FixedStartCartPole, max_episode_steps=500)


def _lean(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    return (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(np.int64), {}


def _right(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    return np.ones(len(obs), np.int64), {}


def test_epsilon_collection_is_reproducible_and_independent_of_num_envs() -> None:
    one = run_episodes(CARTPOLE, _lean, seed=5, episodes=5, num_envs=1, epsilon=0.2)
    four = run_episodes(CARTPOLE, _lean, seed=5, episodes=5, num_envs=4, epsilon=0.2)
    again = run_episodes(CARTPOLE, _lean, seed=5, episodes=5, num_envs=3, epsilon=0.2)
    for other in (four, again):
        np.testing.assert_array_equal(one.obs, other.obs)
        np.testing.assert_array_equal(one.executed, other.executed)
        np.testing.assert_array_equal(one.explored, other.explored)
    assert one.epsilon == 0.2 and 0.1 < one.explored.mean() < 0.3
    greedy = run_episodes(CARTPOLE, _lean, seed=5, episodes=5, num_envs=4)
    assert greedy.executed is None and greedy.explored is None  # epsilon 0: greedy, exactly as before
    assert not np.array_equal(greedy.episode_lengths, one.episode_lengths)


def test_labels_are_the_greedy_actions_and_the_env_got_the_executed_ones() -> None:
    data = run_episodes(CARTPOLE, _lean, seed=0, episodes=4, num_envs=2, epsilon=0.3)
    np.testing.assert_array_equal(data.actions, _lean(np.asarray(data.obs))[0])  # the label: greedy, always
    np.testing.assert_array_equal(data.executed[~data.explored], data.actions[~data.explored])
    assert (data.executed[data.explored] != data.actions[data.explored]).any()  # some random actions differ
    env = make_env(CARTPOLE)  # replaying the executed actions reproduces the states
    obs, _ = env.reset(seed=int(data.episode_seeds[1]))
    rows = np.flatnonzero(data.episode == 1)
    for row in rows[:-1]:
        obs, *_ = env.step(int(data.executed[row]))
        np.testing.assert_allclose(obs, data.obs[row + 1], rtol=1e-6)
    assert replay_frame(CARTPOLE, data, int(rows[-1])) is not None  # prototype pictures replay what was executed


def test_every_policy_meets_the_same_draws() -> None:
    """The bundle and the black box explore with the same seeded draws: at (episode, step) the same explored mask
    and, where both explored, the same random action."""
    lean = run_episodes(CARTPOLE, _lean, seed=9, episodes=3, num_envs=3, epsilon=0.25)
    right = run_episodes(CARTPOLE, _right, seed=9, episodes=3, num_envs=1, epsilon=0.25)
    for e in range(3):
        a, b = np.flatnonzero(lean.episode == e), np.flatnonzero(right.episode == e)
        n = min(len(a), len(b))
        np.testing.assert_array_equal(lean.explored[a[:n]], right.explored[b[:n]])
        both = lean.explored[a[:n]]
        np.testing.assert_array_equal(lean.executed[a[:n]][both], right.executed[b[:n]][both])


def test_continuous_exploration_is_uniform_in_the_box() -> None:
    pendulum = EnvSpec("Pendulum-v1")
    zero = lambda obs: (np.zeros((len(obs), 1), np.float32), {})  # noqa: E731
    data = run_episodes(pendulum, zero, seed=0, episodes=2, num_envs=2, epsilon=0.5)
    random = data.executed[data.explored]
    assert data.executed.dtype == np.float32 and (np.abs(random) <= 2.0).all() and random.std() > 0.8  # U(-2, 2): std 1.15
    assert (data.actions == 0).all()


def test_identical_episodes_are_warned_about_and_epsilon_varies_them() -> None:
    greedy = run_episodes(EnvSpec(FIXED), _lean, seed=0, episodes=6, num_envs=3)
    assert greedy.distinct_episodes() == 1
    warning = repeated_episodes(greedy)
    assert warning is not None and "only 1 of the 6" in warning and "data.epsilon" in warning
    explored = run_episodes(EnvSpec(FIXED), _lean, seed=0, episodes=6, num_envs=3, epsilon=0.05)
    assert explored.distinct_episodes() == 6 and repeated_episodes(explored) is None
    assert repeated_episodes(run_episodes(CARTPOLE, _lean, seed=0, episodes=6, num_envs=3)) is None  # seeded resets differ


def test_a_split_by_blocks_is_warned_about(capfd: pytest.CaptureFixture[str]) -> None:
    few = run_episodes(CARTPOLE, _lean, seed=0, episodes=3, num_envs=3)
    splits = split_rows(few.episode, 0.2, 0.1, 0)
    assert splits.unit == "block" and "only 3 episodes" in block_split(few, splits)
    found = data_warnings(few, splits)
    assert len(found) == 1 and f"pwconvert: warning: {found[0]}\n" == capfd.readouterr().err  # one line on stderr
    enough = run_episodes(CARTPOLE, _lean, seed=0, episodes=6, num_envs=3)
    assert data_warnings(enough, split_rows(enough.episode, 0.2, 0.1, 0), say=False) == []


def test_wrapper_kwargs_from_yaml_lists_reach_gymnasium_as_tuples(tmp_path: Path) -> None:
    manifest = quick_manifest(
        tmp_path / "m.yaml",
        env={"id": "PWConvertDots-v0", "wrappers": [{"name": "ResizeObservation", "kwargs": {"shape": [24, 20]}}]},
        actions=[{"name": n, "prototypes": [{"name": f"p{n}", "weight": 1.0, "state": {"select": "class_mean"}}]} for n in "abcde"],
    )
    spec = load_manifest(manifest).env
    assert spec.wrappers[0][1]["shape"] == [24, 20]  # YAML gives a list
    env = make_env(spec)
    assert env.observation_space.shape == (24, 20, 3) and env.reset(seed=0)[0].shape == (24, 20, 3)
    again = make_env(EnvSpec.from_json(json.loads(json.dumps(spec.to_json()))))  # as an app rebuilds it from bundle.json
    assert again.observation_space.shape == (24, 20, 3)


def test_uniform_bounds_are_scalars_and_array_bounds_still_load() -> None:
    pixels = ObservationSpace((84, 84, 4), np.zeros((84, 84, 4), np.float32), np.full((84, 84, 4), 255, np.float32), "uint8")
    data = json.loads(json.dumps(pixels.to_json()))
    assert data["low"] == 0.0 and data["high"] == 255.0
    back = ObservationSpace.from_json(data)
    assert back.low.shape == (84, 84, 4) and (back.low == 0).all() and (back.high == 255).all() and back.is_image
    unbounded = ObservationSpace((3,), np.full(3, -np.inf, np.float32), np.full(3, np.inf, np.float32))
    assert unbounded.to_json()["low"] is None and np.isneginf(ObservationSpace.from_json(unbounded.to_json()).low).all()
    old = {**data, "low": [0.0] * pixels.low.size, "high": [255.0] * pixels.low.size}  # bundles before: every element
    np.testing.assert_array_equal(ObservationSpace.from_json(old).high, back.high)


@pytest.fixture(scope="module")
def fixed_wrap(tmp_path_factory: pytest.TempPathFactory):
    """A quick wrap in the deterministic setting, 4 greedy episodes (both warnings), explored evaluation."""
    from pwconvert.pipeline.wrap import wrap

    tmp = tmp_path_factory.mktemp("fixed")
    manifest = quick_manifest(
        tmp / "m.yaml", name="fixed", env={"id": FIXED}, data={"episodes": 4, "seed": 0},
        training={"prototype_size": 8, "epochs": 3, "batch_size": 256, "seed": 0, "dagger": 0},
        evaluation={"episodes": 2, "epsilon": 0.05, "familiarity_target": 0.2},
    )
    return wrap(EXAMPLE_AGENT, manifest, tmp / "out")


def test_wrap_says_and_records_the_warnings_and_the_epsilon(fixed_wrap, capfd) -> None:
    result = fixed_wrap
    assert len(result.warnings) == 2 and "1 of the 4" in result.warnings[0] and "contiguous blocks" in result.warnings[1]
    meta = json.loads((result.bundle / "bundle.json").read_text())
    assert meta["data"]["warnings"] == result.warnings and meta["data"]["distinct_episodes"] == 1 and meta["data"]["epsilon"] == 0
    assert meta["metrics"]["evaluation"]["epsilon"] == 0.05
    card = (result.bundle / "README.md").read_text()
    assert "**warning**: only 1 of the 4" in card and "epsilon 0.05 in the evaluation episodes" in card
    assert meta["observation_space"]["low"] == -5.0 and meta["observation_space"]["high"] == 5.0  # uniform: scalars
    assert meta["familiarity"]["target_rate"] == 0.2 and meta["familiarity"]["calibration_quantile"] == 0.1  # the manifest's target


def test_scalar_and_array_bounds_bundles_load_and_validate(fixed_wrap, tmp_path: Path) -> None:
    import shutil

    from pwconvert.pipeline.package import refresh
    from pwconvert.pipeline.validate import validate_bundle
    from pwconvert.runtime import Bundle

    bundle = Bundle.load(fixed_wrap.bundle)
    assert bundle.observation_space.low.shape == (4,) and validate_bundle(fixed_wrap.bundle).passed
    old = tmp_path / "old.pwnet"
    shutil.copytree(fixed_wrap.bundle, old)
    meta = json.loads((old / "bundle.json").read_text())
    meta["observation_space"] = {**meta["observation_space"], "low": [-5.0] * 4, "high": [5.0] * 4}  # as bundles were written
    refresh(old, meta)
    loaded = Bundle.load(old)
    np.testing.assert_array_equal(loaded.observation_space.high, bundle.observation_space.high)
    assert validate_bundle(old).passed
    assert yaml.safe_load((old / "README.md").read_text().split("---")[1])["library_name"] == "pwconvert"


def test_evaluate_explores_both_policies_alike(fixed_wrap) -> None:
    from pwconvert.pipeline.evaluate import evaluate_bundle

    default = evaluate_bundle(fixed_wrap.bundle, EXAMPLE_AGENT, episodes=3, record=False)
    assert default["epsilon"] == 0.05  # wrap's own evaluation epsilon, recorded in the bundle
    greedy = evaluate_bundle(fixed_wrap.bundle, EXAMPLE_AGENT, episodes=3, record=False, epsilon=0.0)
    assert greedy["epsilon"] == 0.0
    assert len(set(greedy["black_box_reward"]["returns"])) == 1  # deterministic: the same greedy episode thrice
    again = evaluate_bundle(fixed_wrap.bundle, EXAMPLE_AGENT, episodes=3, record=False, epsilon=0.05)
    assert again == default  # reproducible
    assert schema_problems(default, "evaluation") == []


def test_manifest_epsilons_default_to_greedy_and_are_checked(tmp_path: Path) -> None:
    from pwconvert.errors import ManifestError

    plain = load_manifest(quick_manifest(tmp_path / "plain.yaml"))
    assert plain.data.epsilon == 0.0 and plain.evaluation.epsilon == 0.0
    explored = load_manifest(quick_manifest(tmp_path / "e.yaml", data={"episodes": 6, "epsilon": 0.05}, evaluation={"episodes": 2, "epsilon": 0.05}))
    assert explored.data.epsilon == 0.05 and explored.evaluation.epsilon == 0.05
    with pytest.raises(ManifestError, match="epsilon"):
        load_manifest(quick_manifest(tmp_path / "bad.yaml", data={"episodes": 6, "epsilon": 1.5}))


def test_cli_evaluate_takes_epsilon(fixed_wrap) -> None:
    from typer.testing import CliRunner

    from pwconvert.cli.app import app

    args = ["evaluate", str(fixed_wrap.bundle), "--agent", str(EXAMPLE_AGENT), "--episodes", "2", "--no-record", "--json"]
    explored = CliRunner().invoke(app, [*args, "--epsilon", "0.2"])
    assert explored.exit_code == 0, explored.output
    assert json.loads(explored.stdout)["epsilon"] == 0.2
    bad = CliRunner().invoke(app, [*args, "--epsilon", "1.5"])
    assert bad.exit_code == 2
