from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import EXAMPLE_MANIFEST
from PIL import Image

from pwconvert.errors import ManifestError
from pwconvert.explain.views import observation_view, prototype_image, state_chart
from pwconvert.manifest import load_manifest
from pwconvert.pipeline.collect import Trajectories
from pwconvert.pipeline.select import check_manifest, select_prototypes
from pwconvert.spaces import ActionSpace, ObservationSpace

OBS = ObservationSpace((4,), np.full(4, -np.inf, np.float32), np.full(4, np.inf, np.float32))
DISCRETE = ActionSpace("discrete", 2)
BOX = ActionSpace("box", 2, low=np.full(2, -1, np.float32), high=np.full(2, 1, np.float32))


def _data(n: int = 200, discrete: bool = True, seed: int = 0) -> Trajectories:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 4)).astype(np.float32)
    latents = np.concatenate([obs, obs**2], axis=1)
    outputs = rng.normal(size=(n, 2)).astype(np.float32)
    actions = np.argmax(outputs, axis=1) if discrete else np.tanh(outputs)
    episode = np.repeat(np.arange(n // 20), 20).astype(np.int32)
    return Trajectories(
        obs=obs, actions=actions, episode=episode, step=np.tile(np.arange(20), n // 20).astype(np.int32),
        extras={"latents": latents, "outputs": outputs}, episode_seeds=np.arange(n // 20),
        episode_returns=np.full(n // 20, 20.0), episode_lengths=np.full(n // 20, 20), episode_complete=np.ones(n // 20, bool),
    )


def _manifest(tmp_path: Path, states: list[list[dict]], **extra) -> object:
    data = yaml.safe_load(EXAMPLE_MANIFEST.read_text())
    data["actions"] = [
        {"name": f"a{i}", "prototypes": [{"name": f"p{i}{j}", "weight": 1.0, "state": s} for j, s in enumerate(per)], **extra}
        for i, per in enumerate(states)
    ]
    path = tmp_path / "manifest.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_manifest(path)


def test_class_mean_is_the_state_nearest_the_mean_latent(tmp_path: Path) -> None:
    data = _data()
    train = np.arange(0, 160)
    m = _manifest(tmp_path, [[{"select": "class_mean"}], [{"select": "class_mean"}]])
    chosen = select_prototypes(m, data, train, DISCRETE, OBS)
    for action, proto in enumerate(chosen):
        own = train[data.actions[train] == action]
        mean = data.extras["latents"][own].mean(axis=0)
        brute = own[np.argmin(np.linalg.norm(data.extras["latents"][own] - mean, axis=1))]
        assert proto.row == brute and proto.action == action
        np.testing.assert_array_equal(proto.state, data.obs[brute])


def test_two_class_means_for_one_action_pick_distinct_states(tmp_path: Path) -> None:
    m = _manifest(tmp_path, [[{"select": "class_mean"}, {"select": "class_mean"}], [{"select": "class_mean"}]])
    rows = [p.row for p in select_prototypes(m, _data(), np.arange(160), DISCRETE, OBS)]
    assert len(set(rows)) == 3


def test_ideal_matches_the_action_vector(tmp_path: Path) -> None:
    data = _data(discrete=False)
    train = np.arange(200)
    m = _manifest(tmp_path, [[{"ideal": [1.0, 0.0]}, {"ideal": [-1.0, 0.0]}], [{"ideal": [0.0, 1.0]}]], activation="tanh")
    chosen = select_prototypes(m, data, train, BOX, OBS)
    for proto, target in zip(chosen, ([1, 0], [-1, 0], [0, 1])):
        assert proto.row == int(np.argmin(np.sum((data.actions - np.array(target)) ** 2, axis=1)))


def test_ideal_on_discrete_actions_uses_probabilities(tmp_path: Path) -> None:
    data = _data()
    m = _manifest(tmp_path, [[{"ideal": [1.0, 0.0]}], [{"ideal": [0.0, 1.0]}]])
    chosen = select_prototypes(m, data, np.arange(200), DISCRETE, OBS)
    probs = np.exp(data.extras["outputs"]) / np.exp(data.extras["outputs"]).sum(axis=1, keepdims=True)
    assert chosen[0].row == int(np.argmax(probs[:, 0]))
    assert chosen[1].row == int(np.argmax(probs[:, 1]))


def test_random_is_seeded_distinct_and_from_training_rows(tmp_path: Path) -> None:
    m = _manifest(tmp_path, [[{"select": "random"}] * 3, [{"select": "random"}] * 3])
    train = np.arange(40, 120)
    first = [p.row for p in select_prototypes(m, _data(), train, DISCRETE, OBS)]
    again = [p.row for p in select_prototypes(m, _data(), train, DISCRETE, OBS)]
    assert first == again and len(set(first)) == 6 and all(40 <= r < 120 for r in first)
    other = replace(m, training=replace(m.training, seed=5))
    assert [p.row for p in select_prototypes(other, _data(), train, DISCRETE, OBS)] != first


def test_index_and_file(tmp_path: Path) -> None:
    state = np.array([0.1, 0.2, 0.3, 0.4], np.float32)
    np.save(tmp_path / "mine.npy", state)
    m = _manifest(tmp_path, [[{"index": 17}], [{"file": "mine.npy"}]])
    check_manifest(m, OBS, DISCRETE)
    chosen = select_prototypes(m, _data(), np.arange(100), DISCRETE, OBS)
    assert chosen[0].row == 17
    assert chosen[1].row is None
    np.testing.assert_array_equal(chosen[1].state, state)


def test_index_out_of_range(tmp_path: Path) -> None:
    m = _manifest(tmp_path, [[{"index": 5000}], [{"select": "class_mean"}]])
    with pytest.raises(ManifestError, match=r"actions\[0\] \('a0'\)\.prototypes\[0\]\.state\.index is 5000, but only 200 states"):
        select_prototypes(m, _data(), np.arange(100), DISCRETE, OBS)


def test_class_mean_for_an_action_never_taken(tmp_path: Path) -> None:
    data = _data()
    data.actions[:] = 0
    m = _manifest(tmp_path, [[{"select": "class_mean"}], [{"select": "class_mean"}]])
    with pytest.raises(ManifestError, match=r"class_mean found no state to choose: the black box never chose this action in 100 training states \('a1'\)"):
        select_prototypes(m, data, np.arange(100), DISCRETE, OBS)


def test_checks_against_the_environment(tmp_path: Path) -> None:
    one_action = _manifest(tmp_path, [[{"select": "class_mean"}]])
    with pytest.raises(ManifestError, match="actions lists 1 entries but CartPole-v1 has 2 discrete actions"):
        check_manifest(one_action, OBS, DISCRETE)
    with pytest.raises(ManifestError, match="class_mean needs discrete actions"):
        check_manifest(_manifest(tmp_path, [[{"select": "class_mean"}], [{"ideal": [0, 1]}]]), OBS, BOX)
    with pytest.raises(ManifestError, match=r"state\.ideal has 3 values; CartPole-v1 needs 2"):
        check_manifest(_manifest(tmp_path, [[{"ideal": [1, 0, 0]}], [{"ideal": [0, 1]}]]), OBS, BOX)
    with pytest.raises(ManifestError, match="activation 'tanh' applies to continuous actions only"):
        check_manifest(_manifest(tmp_path, [[{"select": "class_mean"}], [{"select": "class_mean"}]], activation="tanh"), OBS, DISCRETE)
    np.save(tmp_path / "wrong.npy", np.zeros(7, np.float32))
    with pytest.raises(ManifestError, match=r"wrong.npy has shape \(7,\); the environment's observations have shape \(4,\)"):
        check_manifest(_manifest(tmp_path, [[{"file": "wrong.npy"}], [{"select": "class_mean"}]]), OBS, DISCRETE)
    with pytest.raises(ManifestError, match="missing.npy not found"):
        check_manifest(_manifest(tmp_path, [[{"file": "missing.npy"}], [{"select": "class_mean"}]]), OBS, DISCRETE)


def test_observation_labels_must_match_the_features(tmp_path: Path) -> None:
    m = load_manifest(EXAMPLE_MANIFEST)
    short = replace(m, env=replace(m.env, observation_labels=("x",)))
    with pytest.raises(ManifestError, match="observation_labels has 1 names but CartPole-v1's observations have 4 features"):
        check_manifest(short, OBS, DISCRETE)


def test_pictures(tmp_path: Path) -> None:
    chart = state_chart(np.array([0.5, -1.0, 0.0, 2.0]), "title", ["a", "b", "c", "a long feature name"])
    assert chart.mode == "RGB" and chart.width == 640
    pixels = np.asarray(chart)
    assert (pixels[..., 0] > 200).all(axis=-1).any() and (pixels[..., 2] > 150).any()  # white page, blue bars
    image = observation_view(np.random.default_rng(0).random((3, 32, 40)), "frame")
    assert image.size == (240, 192)


def test_user_image_is_shown_above_the_state_chart(tmp_path: Path) -> None:
    Image.new("RGB", (300, 100), "red").save(tmp_path / "pic.png")
    np.save(tmp_path / "mine.npy", np.zeros(4, np.float32))
    m = _manifest(tmp_path, [[{"file": "mine.npy", "image": "pic.png"}], [{"select": "class_mean"}]])
    proto = select_prototypes(m, _data(), np.arange(100), DISCRETE, OBS)[0]
    sheet = prototype_image(proto, m, _data(), renders=True, action_name="a0")
    assert sheet.height > 100 and np.asarray(sheet)[50, sheet.width // 2].tolist() == [255, 0, 0]


def test_the_schema_lists_exactly_the_registered_selectors() -> None:
    import json

    from pwconvert.pipeline.selectors import SELECTORS

    schema = json.loads((Path(__file__).parent.parent / "schemas" / "manifest.schema.json").read_text())
    (select,) = [option for option in schema["$defs"]["state"]["oneOf"] if "select" in option["properties"]]
    assert sorted(select["properties"]["select"]["enum"]) == sorted(SELECTORS)


@pytest.mark.parametrize(
    ("shape", "frames", "height", "width"),
    [((84, 84), 1, 84, 84), ((96, 96, 3), 1, 96, 96), ((3, 64, 64), 1, 64, 64), ((4, 84, 84), 4, 84, 84), ((4, 210, 160, 3), 4, 210, 160), ((4, 3, 64, 48), 4, 64, 48)],
)
def test_image_observations_are_shown_frame_by_frame(shape: tuple[int, ...], frames: int, height: int, width: int) -> None:
    """A frame stack (colour ones included, as FrameStackObservation gives them) is its frames side by side."""
    view = observation_view(np.random.default_rng(0).random(shape), "state")
    scale = view.height // height
    assert view.height == scale * height and view.width == scale * (frames * width + 4 * (frames - 1))


def test_the_typical_distance_of_large_frames_is_measured_a_few_pairs_at_a_time(monkeypatch: pytest.MonkeyPatch) -> None:
    import tracemalloc

    from pwconvert.pipeline import scores

    frames = np.random.default_rng(0).integers(0, 256, (20, 50_000), dtype=np.uint8)  # 1000 pairs as float64: 800 MB
    monkeypatch.setattr(scores, "CHUNK_ELEMENTS", 4 * 50_000)
    tracemalloc.start()
    try:
        measured = scores.typical_distance(frames, np.arange(20), seed=3)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20e6, peak
    rng = np.random.default_rng(3)
    a, b = rng.choice(20, scores.PAIRS), rng.choice(20, scores.PAIRS)
    one_by_one = [np.linalg.norm(frames[i].astype(np.float64) - frames[j].astype(np.float64)) for i, j in zip(a, b) if i != j]
    assert measured == pytest.approx(float(np.median(one_by_one)), rel=1e-12)
