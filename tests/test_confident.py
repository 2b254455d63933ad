"""`select: confident`: typical, confident and distinct prototypes, scored from the black box's own outputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml
from conftest import EXAMPLE_MANIFEST

from pwconvert.manifest import load_manifest
from pwconvert.pipeline import scores
from pwconvert.pipeline.collect import Trajectories
from pwconvert.pipeline.select import select_prototypes
from pwconvert.pipeline.selectors import CONFIDENT_SHARE
from pwconvert.spaces import ActionSpace, ObservationSpace

OBS = ObservationSpace((4,), np.full(4, -np.inf, np.float32), np.full(4, np.inf, np.float32))
DISCRETE = ActionSpace("discrete", 2)


def _trajectories(obs: np.ndarray, latents: np.ndarray, outputs: np.ndarray, length: int = 20) -> Trajectories:
    n = len(obs)
    episodes = n // length
    return Trajectories(
        obs=obs.astype(np.float32), actions=np.argmax(outputs, axis=1), episode=np.repeat(np.arange(episodes), length).astype(np.int32),
        step=np.tile(np.arange(length), episodes).astype(np.int32), extras={"latents": latents.astype(np.float32), "outputs": outputs.astype(np.float32)},
        episode_seeds=np.arange(episodes), episode_returns=np.full(episodes, float(length)), episode_lengths=np.full(episodes, length),
        episode_complete=np.ones(episodes, bool),
    )


def _manifest(tmp_path: Path, selector: str = "confident") -> object:
    data = yaml.safe_load(EXAMPLE_MANIFEST.read_text())
    for action in data["actions"]:
        action["prototypes"] = [{"name": f"{action['name']} example", "weight": 1.0, "state": {"select": selector}}]
    path = tmp_path / "manifest.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_manifest(path)


def _random(n: int = 400, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 4))
    return obs, np.concatenate([obs, obs**2], axis=1), rng.normal(size=(n, 2))


def test_margins_are_log_odds_for_policies_and_value_gaps_for_q_values() -> None:
    outputs = np.array([[2.0, 1.0, -1.0], [0.0, 3.0, 2.5]])
    np.testing.assert_allclose(scores.margins(outputs, 1, q_values=True), [-1.0, 0.5])
    p = scores.probabilities(outputs, 1)
    np.testing.assert_allclose(scores.margins(outputs, 1, q_values=False), np.log(p / (1 - p)))


def test_the_prototype_is_a_state_where_the_black_box_is_sure(tmp_path: Path) -> None:
    """The mean latent of an action sits among its unsure states here; confident must not take one of them."""
    obs, _, outputs = _random()
    latents = obs.copy()  # centred: each action's mean latent is near 0
    unsure = np.abs(outputs[:, 0] - outputs[:, 1]) < 0.3
    latents[unsure] = 0.01 * latents[unsure]  # the unsure states crowd the middle of latent space
    data, train = _trajectories(obs, latents, outputs), np.arange(320)
    for selector, sure_expected in (("confident", True), ("class_mean", False)):
        for proto in select_prototypes(_manifest(tmp_path, selector), data, train, DISCRETE, OBS):
            own = train[data.actions[train] == proto.action]
            rank = scores.percentile(scores.margins(outputs[own], proto.action, False), scores.margins(outputs[[proto.row]], proto.action, False))[0]
            assert (rank >= 1 - CONFIDENT_SHARE) == sure_expected, (selector, rank)


def test_among_sure_states_the_typical_one_wins(tmp_path: Path) -> None:
    """The surest state of all is a lone outlier in latent space; a state from the dense sure crowd is chosen."""
    obs, latents, outputs = _random()
    outputs[:, 0] = np.where(outputs[:, 0] > outputs[:, 1], outputs[:, 1] + 5.0, outputs[:, 0])  # action 0: all sure
    outlier = int(np.flatnonzero(np.argmax(outputs, axis=1) == 0)[0])
    outputs[outlier, 0] += 50.0
    latents[outlier] = 100.0
    data = _trajectories(obs, latents, outputs)
    chosen = select_prototypes(_manifest(tmp_path), data, np.arange(400), DISCRETE, OBS)
    assert data.actions[chosen[0].row] == 0 and chosen[0].row != outlier


def test_prototypes_of_one_episode_are_never_within_five_steps(tmp_path: Path) -> None:
    """The surest, densest states of both actions are neighbouring steps of episode 0; the second must go elsewhere."""
    obs, latents, outputs = _random()
    crowd = np.arange(8, 14)  # episode 0, steps 8..13, the two actions alternating
    outputs[crowd] = np.where((crowd % 2 == 0)[:, None], [9.0, -9.0], [-9.0, 9.0])
    latents[crowd] = 0.0
    obs[crowd] = np.where((crowd % 2 == 0)[:, None], 3.0, -3.0)  # far apart in observation space: only the step rule applies
    data = _trajectories(obs, latents, outputs)
    first, second = select_prototypes(_manifest(tmp_path), data, np.arange(400), DISCRETE, OBS)
    assert first.row in crowd
    assert data.episode[second.row] != data.episode[first.row] or abs(int(data.step[second.row]) - int(data.step[first.row])) >= scores.MIN_STEP_GAP


def test_prototypes_of_different_actions_are_far_apart_in_observation_space(tmp_path: Path) -> None:
    """Action 1's densest sure states look exactly like action 0's prototype; a distinct one is chosen instead."""
    obs, latents, outputs = _random()
    twins = np.arange(0, 400, 20)[:10] + 10  # step 10 of ten episodes
    outputs[twins] = [[9.0, -9.0] if k % 2 == 0 else [-9.0, 9.0] for k in range(len(twins))]
    latents[twins], obs[twins] = 0.0, 0.0
    data = _trajectories(obs, latents, outputs)
    first, second = select_prototypes(_manifest(tmp_path), data, np.arange(400), DISCRETE, OBS)
    assert first.row in twins
    far = scores.DISTINCT_SHARE * scores.typical_distance(data.obs, np.arange(400))
    assert np.linalg.norm(second.state - first.state) >= far
    assert scores.percentile(scores.margins(outputs[data.actions == 1], 1, False), scores.margins(outputs[[second.row]], 1, False))[0] >= 1 - CONFIDENT_SHARE


def test_prototypes_of_different_actions_are_far_apart_in_latent_space_too(tmp_path: Path) -> None:
    """Action 1's densest sure states are far from action 0's prototype in observation space but share its latent
    (the agent's encoder sees them alike): wrap would call the pair near-identical, so another state is chosen."""
    obs, latents, outputs = _random()
    twins = np.arange(0, 400, 20)[:10] + 10
    outputs[twins] = [[9.0, -9.0] if k % 2 == 0 else [-9.0, 9.0] for k in range(len(twins))]
    latents[twins] = 0.0
    obs[twins] = [[3.0] * 4 if k % 2 == 0 else [-3.0] * 4 for k in range(len(twins))]  # 12 apart: the observation rule passes
    data = _trajectories(obs, latents, outputs)
    chosen = select_prototypes(_manifest(tmp_path), data, np.arange(400), DISCRETE, OBS)
    first, second = chosen
    assert first.row in twins and second.row not in twins
    far = scores.DISTINCT_SHARE * scores.typical_distance(data.extras["latents"], np.arange(400))
    assert np.linalg.norm(latents[second.row] - latents[first.row]) >= far
    assert [e["warnings"] for e in _clarity(data, chosen)] == [[], []]


def test_value_based_agents_are_ranked_by_their_value_margin(tmp_path: Path) -> None:
    """With three actions, log-odds and value margin order states differently; q_values picks by the margin."""
    obs, latents, _ = _random(200)
    outputs = np.tile([0.0, -100.0, -100.0], (200, 1))
    outputs[:100] = [10.0, 9.5, 9.5]  # value margin 0.5, log-odds -0.19
    outputs[100:] = [10.0, 9.6, -100.0]  # value margin 0.4, log-odds 0.4
    outputs[::2, 0] -= 20.0  # every other state: action 1 or 2 instead (action 0 then lacks none of the two kinds)
    data = _trajectories(obs, latents, outputs)
    manifest = _manifest(tmp_path)
    space = ActionSpace("discrete", 3)
    data_yaml = yaml.safe_load(manifest.path.read_text())
    data_yaml["actions"] = [{"name": f"a{i}", "prototypes": [{"name": f"p{i}", "weight": 1.0, "state": {"select": "random" if i else "confident"}}]} for i in range(3)]
    manifest.path.write_text(yaml.safe_dump(data_yaml))
    manifest = load_manifest(manifest.path)
    as_values = select_prototypes(manifest, data, np.arange(200), space, OBS, q_values=True)[0]
    as_policy = select_prototypes(manifest, data, np.arange(200), space, OBS, q_values=False)[0]
    assert as_values.row < 100 <= as_policy.row


def _index_manifest(tmp_path: Path, rows: tuple[int, int]) -> object:
    data = yaml.safe_load(EXAMPLE_MANIFEST.read_text())
    for action, row in zip(data["actions"], rows):
        action["prototypes"] = [{"name": f"{action['name']} at {row}", "weight": 1.0, "state": {"index": row}}]
    path = tmp_path / "manifest.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_manifest(path)


def _clarity(data: Trajectories, chosen: list) -> list[dict]:
    from pwconvert.pipeline.diagnostics import prototype_clarity

    rows = [p.row for p in chosen]
    return prototype_clarity(chosen, data, data.extras["outputs"][rows], data.extras["latents"][rows], True, 0, False)


def test_neighbouring_and_look_alike_prototypes_are_warned_about(tmp_path: Path) -> None:
    obs, latents, outputs = _random()
    outputs[10], outputs[11] = [5.0, -5.0], [-5.0, 5.0]  # sure of their own actions: only the pair is at fault
    obs[11], latents[11] = obs[10] + 1e-3, latents[10] + 1e-3
    data = _trajectories(obs, latents, outputs)
    near = _clarity(data, select_prototypes(_index_manifest(tmp_path, (10, 11)), data, np.arange(400), DISCRETE, OBS))
    for entry in near:
        text = " ".join(entry["warnings"])
        assert "1 step apart in one episode" in text
        assert "near-identical in observation space" in text and "near-identical in latent space" in text
        assert entry["confidence_percentile"] == 1.0 and "unsure" not in text
    apart = _clarity(data, select_prototypes(_manifest(tmp_path), data, np.arange(400), DISCRETE, OBS))
    assert [e["warnings"] for e in apart] == [[], []]


def test_a_prototype_where_the_black_box_is_unsure_or_disagrees_is_warned_about(tmp_path: Path) -> None:
    obs, latents, outputs = _random()
    outputs[10], outputs[200] = [0.01, 0.0], [5.0, -5.0]  # row 10: barely action 0; row 200: action 0, given to action 1
    data = _trajectories(obs, latents, outputs)
    unsure, wrong = _clarity(data, select_prototypes(_index_manifest(tmp_path, (10, 200)), data, np.arange(400), DISCRETE, OBS))
    assert unsure["confidence_percentile"] < scores.UNSURE_SHARE and "the black box is unsure there" in unsure["warnings"][0]
    assert "chooses action 0 there, not the action it stands for" in wrong["warnings"][0]


def test_an_unsure_prototype_that_confident_chose_is_told_to_have_fewer_prototypes(tmp_path: Path) -> None:
    """`confident` ends up on an unsure state only when the action's sure states are used up; advising
    `{select: confident}` again would send the user in a circle."""
    from pwconvert.pipeline.select import PrototypeChoice

    obs, latents, outputs = _random()
    outputs[10], outputs[11] = [0.01, 0.0], [-5.0, 5.0]
    data = _trajectories(obs, latents, outputs)
    specs = [spec for _, spec in _manifest(tmp_path).prototypes]
    chosen = [PrototypeChoice(specs[0], 0, data.obs[10], 10), PrototypeChoice(specs[1], 1, data.obs[11], 11)]
    text = _clarity(data, chosen)[0]["warnings"][0]
    own = int(np.sum(data.actions == 0))
    assert "the black box is unsure there" in text and f"only {own} of 400 collected states" in text and "fewer prototypes" in text
    by_index = _clarity(data, select_prototypes(_index_manifest(tmp_path, (10, 11)), data, np.arange(400), DISCRETE, OBS))[0]["warnings"][0]
    assert "choose a surer state ({select: confident})" in by_index and "fewer prototypes" not in by_index


def test_a_prototype_of_an_action_the_black_box_never_chose_says_so(tmp_path: Path) -> None:
    """An agent that never takes an action: the fix is not a surer state (there is none), so the warning says what is."""
    obs, latents, outputs = _random()
    outputs[:, 0] = np.abs(outputs[:, 0]) + 1.0 + outputs[:, 1]  # action 0 everywhere
    data = _trajectories(obs, latents, outputs)
    _, never = _clarity(data, select_prototypes(_index_manifest(tmp_path, (10, 200)), data, np.arange(400), DISCRETE, OBS))
    assert "never chose action 1 in the collected data" in never["warnings"][0] and "confident" not in never["warnings"][0]


def _counted_manifest(tmp_path: Path, counts: tuple[int, int]) -> object:
    data = yaml.safe_load(EXAMPLE_MANIFEST.read_text())
    for action, count in zip(data["actions"], counts):
        action["prototypes"] = [{"name": f"{action['name']} {k}", "weight": 1.0, "state": {"select": "confident"}} for k in range(count)]
    path = tmp_path / "manifest.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_manifest(path)


def test_confident_takes_the_closest_state_for_an_action_the_black_box_never_chose(tmp_path: Path) -> None:
    """A starter manifest must wrap an agent that never takes an action (a PPO on Acrobot that never idles): the
    prototype is the state where the black box comes closest to choosing it, and wrap says it does not show it."""
    obs, latents, outputs = _random()
    outputs[:, 0] = np.abs(outputs[:, 0]) + outputs[:, 1] + 0.5  # action 0 everywhere, by margins that differ
    data = _trajectories(obs, latents, outputs)
    train = np.arange(300)
    chosen = select_prototypes(_counted_manifest(tmp_path, (1, 2)), data, train, DISCRETE, OBS)
    closest = train[np.argsort(-scores.margins(data.extras["outputs"][train], 1, False), kind="stable")]
    assert chosen[1].row == closest[0] and chosen[1].action == 1
    second = chosen[2].row  # the next closest at least MIN_STEP_GAP steps away from the earlier prototypes' moments
    apart = [r for r in closest if all(data.episode[r] != data.episode[p.row] or abs(int(data.step[r]) - int(data.step[p.row])) >= scores.MIN_STEP_GAP for p in chosen[:2])]
    assert second == apart[0] and second in train
    warnings = _clarity(data, chosen)
    assert all("never chose action 1 in the collected data" in w["warnings"][0] for w in warnings[1:])


def test_confident_for_a_rare_action_says_to_give_it_fewer_prototypes(tmp_path: Path) -> None:
    """An action chosen in one training state only: its first prototype is that state; its second cannot show the
    action chosen, and the warning names the fix (not `confident` again)."""
    obs, latents, outputs = _random()
    outputs[:, 0] = np.abs(outputs[:, 0]) + outputs[:, 1] + 0.5
    outputs[42] = [-3.0, 3.0]  # the only state where the black box chooses action 1
    data = _trajectories(obs, latents, outputs)
    chosen = select_prototypes(_counted_manifest(tmp_path, (1, 2)), data, np.arange(400), DISCRETE, OBS)
    assert chosen[1].row == 42 and int(data.actions[chosen[2].row]) == 0
    assert abs(int(data.step[chosen[2].row]) - int(data.step[42])) >= scores.MIN_STEP_GAP or data.episode[chosen[2].row] != data.episode[42]
    text = _clarity(data, chosen)[2]["warnings"][0]
    assert "chose that action in only 1 of 400 collected states" in text and "fewer prototypes" in text
