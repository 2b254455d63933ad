from __future__ import annotations

import json

import numpy as np

from pwconvert.spaces import ActionSpace, ObservationSpace


def test_json_round_trip_keeps_unbounded_sides() -> None:
    obs = ObservationSpace((2,), np.array([-1.0, -np.inf], np.float32), np.array([1.0, np.inf], np.float32))
    data = json.loads(json.dumps(obs.to_json()))  # plain JSON: no Infinity
    assert data["low"] == [-1.0, None]
    back = ObservationSpace.from_json(data)
    assert back.shape == (2,) and np.isneginf(back.low[1]) and np.isposinf(back.high[1])
    box = ActionSpace("box", 2, low=np.array([-2, 0], np.float32), high=np.array([2, np.inf], np.float32))
    again = ActionSpace.from_json(json.loads(json.dumps(box.to_json())))
    np.testing.assert_array_equal(again.low, box.low)
    assert np.isposinf(again.high[1])
    assert ActionSpace.from_json({"type": "discrete", "n": 3, "start": 1}) == ActionSpace("discrete", 3, start=1)


def test_to_env_and_contains() -> None:
    discrete = ActionSpace("discrete", 3, start=1)
    actions = discrete.to_env(np.array([[0.1, 0.9, 0.0], [2.0, 0.0, 1.0]]))
    assert actions.tolist() == [2, 1] and discrete.contains(actions).all()
    assert not discrete.contains(np.array([0, 4])).any()
    box = ActionSpace("box", 1, low=np.array([-2.0], np.float32), high=np.array([2.0], np.float32))
    clipped = box.to_env(np.array([[5.0], [-0.5]]))
    assert clipped.tolist() == [[2.0], [-0.5]] and clipped.dtype == np.float32 and box.contains(clipped).all()


def test_fidelity_is_accuracy_or_mse() -> None:
    assert ActionSpace("discrete", 2).fidelity(np.array([0, 1, 1, 0]), np.array([0, 1, 0, 0])) == 0.75
    box = ActionSpace("box", 2, low=np.full(2, -1, np.float32), high=np.full(2, 1, np.float32))
    assert box.fidelity(np.array([[0.0, 1.0]]), np.array([[0.5, 1.0]])) == 0.125
