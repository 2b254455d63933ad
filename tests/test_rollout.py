from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pwconvert.errors import EnvironmentSpecError
from pwconvert.manifest import EnvSpec
from pwconvert.pipeline.collect import random_policy, run_episodes
from pwconvert.pipeline.envs import make_env, spaces_of
from pwconvert.pipeline.frames import replay_frame

CARTPOLE = EnvSpec("CartPole-v1")


def _lean_policy(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Push toward the side the pole leans to (a deterministic function of the observation)."""
    action = (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(np.int64)
    return action, {"score": obs[:, 2:3] * 2.0}


def test_rows_pair_each_state_with_the_action_taken_in_it() -> None:
    data = run_episodes(CARTPOLE, _lean_policy, seed=0, episodes=5, num_envs=3)
    expected, extras = _lean_policy(data.obs)
    np.testing.assert_array_equal(data.actions, expected)
    np.testing.assert_array_equal(data.extras["score"], extras["score"])
    assert len(data.episode_seeds) == 5 and list(data.episode_seeds) == [0, 1, 2, 3, 4]
    for k in range(5):
        rows = np.flatnonzero(data.episode == k)
        np.testing.assert_array_equal(data.step[rows], np.arange(len(rows)))
        assert data.episode_lengths[k] == len(rows)
    np.testing.assert_array_equal(data.episode_returns, data.episode_lengths)  # CartPole: +1 per step
    assert data.episode_complete.all()


def test_first_state_of_each_episode_is_its_seeded_reset() -> None:
    data = run_episodes(CARTPOLE, _lean_policy, seed=10, episodes=3, num_envs=2)
    env = make_env(CARTPOLE)
    for k in range(3):
        reset, _ = env.reset(seed=10 + k)
        np.testing.assert_array_equal(data.obs[(data.episode == k) & (data.step == 0)][0], reset)


def test_dataset_does_not_depend_on_the_number_of_envs() -> None:
    one = run_episodes(CARTPOLE, _lean_policy, seed=3, episodes=4, num_envs=1)
    four = run_episodes(CARTPOLE, _lean_policy, seed=3, episodes=4, num_envs=4)
    np.testing.assert_array_equal(one.obs, four.obs)
    np.testing.assert_array_equal(one.actions, four.actions)


def test_step_budget_cuts_the_last_episodes() -> None:
    data = run_episodes(CARTPOLE, random_policy(spaces_of(make_env(CARTPOLE), CARTPOLE)[1], 0), seed=0, steps=100, num_envs=4)
    assert 100 <= len(data) < 104
    assert not data.episode_complete.all()
    complete = data.episode_returns[data.episode_complete]
    stats = data.return_stats()
    assert stats is not None and stats["mean"] == pytest.approx(complete.mean())


def test_return_difference_pairs_episodes_by_seed_and_skips_unfinished_ones() -> None:
    run = run_episodes(CARTPOLE, _lean_policy, seed=0, episodes=4, num_envs=2)
    ours = replace(run, episode_seeds=np.array([0, 1, 2, 3]), episode_returns=np.array([5.0, 6.0, 7.0, 8.0]), episode_complete=np.array([True, True, True, False]))
    theirs = replace(run, episode_seeds=np.array([3, 2, 1, 0]), episode_returns=np.array([10.0, 20.0, 30.0, 40.0]), episode_complete=np.array([True, True, False, True]))
    pairs = [5.0 - 40.0, 7.0 - 20.0]  # seeds 0 and 2: seed 1 did not finish for them, seed 3 not for us
    difference = ours.return_difference(theirs)
    assert difference == {"mean": pytest.approx(np.mean(pairs)), "se": pytest.approx(np.std(pairs, ddof=1) / np.sqrt(2)), "episodes": 2}
    assert ours.return_difference(replace(theirs, episode_seeds=np.array([7, 8, 9, 10]))) is None


def test_replay_renders_the_recorded_state() -> None:
    data = run_episodes(CARTPOLE, _lean_policy, seed=0, episodes=2, num_envs=2)
    row = int(np.flatnonzero((data.episode == 1) & (data.step == 7))[0])
    frame = replay_frame(CARTPOLE, data, row)
    assert frame is not None and frame.dtype == np.uint8 and frame.shape == (400, 600, 3)
    first = replay_frame(CARTPOLE, data, int(np.flatnonzero(data.episode == 1)[0]))
    assert not np.array_equal(frame, first)


def test_replay_notices_a_state_that_cannot_be_reproduced() -> None:
    data = run_episodes(CARTPOLE, _lean_policy, seed=0, episodes=1)
    data.obs[5] += 1.0
    assert replay_frame(CARTPOLE, data, 5) is None


def test_random_policy_stays_inside_a_box() -> None:
    spec = EnvSpec("Pendulum-v1")
    _, space = spaces_of(make_env(spec), spec)
    actions, _ = random_policy(space, 1)(np.zeros((50, 3), np.float32))
    assert space.contains(actions).all()


def test_unknown_env_is_explained() -> None:
    with pytest.raises(EnvironmentSpecError, match="gymnasium cannot make this environment"):
        make_env(EnvSpec("NoSuchEnv-v9"))
    with pytest.raises(EnvironmentSpecError, match="env.kwargs"):
        make_env(EnvSpec("CartPole-v1", {"no_such_option": 1}))
