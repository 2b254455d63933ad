from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from pwconvert.manifest import TrainingConfig
from pwconvert.pipeline.actions import ActionMap
from pwconvert.pipeline.model import PrototypeHeads, PWNet
from pwconvert.pipeline.train import split_rows, train_pwnet
from pwconvert.spaces import ActionSpace

DISCRETE = ActionSpace("discrete", 3)
BOX = ActionSpace("box", 1, low=np.array([-1.0], np.float32), high=np.array([1.0], np.float32))


def test_split_by_episode_is_disjoint_and_complete() -> None:
    episode = np.repeat(np.arange(30), 10)
    s = split_rows(episode, holdout=0.2, validation=0.1, seed=0)
    assert s.unit == "episode"
    rows = np.concatenate([s.train, s.val, s.test])
    assert sorted(rows.tolist()) == list(range(300))
    assert len(np.unique(episode[s.test])) == 6 and len(np.unique(episode[s.val])) == 3
    assert not set(episode[s.test]) & set(episode[s.train])
    assert split_rows(episode, 0.2, 0.1, seed=0).test.tolist() == s.test.tolist()
    assert split_rows(episode, 0.2, 0.1, seed=1).test.tolist() != s.test.tolist()


def test_few_episodes_split_into_blocks() -> None:
    s = split_rows(np.zeros(1000, int), holdout=0.2, validation=0.1, seed=0)
    assert s.unit == "block" and len(s.test) == 200 and len(s.val) == 100 and len(s.train) == 700


def test_no_validation_keeps_the_last_epoch() -> None:
    s = split_rows(np.repeat(np.arange(10), 5), holdout=0.2, validation=0.0, seed=0)
    assert len(s.val) == 0


def _clusters(n: int = 3000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 3, n)
    centres = rng.normal(size=(3, 16)) * 3
    return (centres[labels] + rng.normal(size=(n, 16))).astype(np.float32), labels


def _fit(latents: np.ndarray, targets: np.ndarray, space: ActionSpace, activations=(), seed: int = 0, epochs: int = 8, polish: int = 30):
    episode = np.repeat(np.arange(len(latents) // 100), 100)
    splits = split_rows(episode, 0.2, 0.1, seed)
    if space.discrete:  # one prototype per action: its first training state
        protos = np.stack([latents[splits.train][targets[splits.train] == a][0] for a in range(space.size)])
    else:  # a +1 and a -1 prototype for the single dimension
        protos = latents[:2]
    weights = np.eye(space.size, dtype=np.float32) if space.discrete else np.array([[1.0, -1.0]], np.float32)
    config = TrainingConfig(prototype_size=8, epochs=epochs, batch_size=128, seed=seed, polish=polish)
    return train_pwnet(protos, weights, activations, latents, targets, splits, config, ActionMap(space))


def test_training_imitates_a_discrete_black_box() -> None:
    z, labels = _clusters()
    result = _fit(z, ActionMap(DISCRETE).normalized(labels), DISCRETE)
    assert result.metric == "accuracy"
    assert result.fidelity["test"] > 0.97 and result.fidelity["train"] > 0.97
    assert 1 <= result.best_epoch <= 8 and len(result.history) == 8
    assert result.model.cached_prototypes is not None


def test_training_is_deterministic_under_its_seed() -> None:
    z, labels = _clusters()
    a = _fit(z, labels, DISCRETE, seed=4, epochs=2)
    b = _fit(z, labels, DISCRETE, seed=4, epochs=2)
    assert [{k: v for k, v in e.items() if k != "seconds"} for e in a.history] == [{k: v for k, v in e.items() if k != "seconds"} for e in b.history]
    np.testing.assert_array_equal(a.model.heads.w1.detach().numpy(), b.model.heads.w1.detach().numpy())


def test_training_leaves_out_latent_features_that_are_zero_on_every_training_state(monkeypatch: pytest.MonkeyPatch) -> None:
    """ReLU latents often carry units that never fire on the training states: their weights get no gradient, so
    training passes leave them out and they keep their initial values; validation and scores use the whole latent."""
    z, labels = _clusters()
    z = np.concatenate([z, np.zeros((len(z), 4), np.float32)], axis=1)
    widths = []
    project = PrototypeHeads.project
    monkeypatch.setattr(PrototypeHeads, "project", lambda self, x, features=None: widths.append((torch.is_grad_enabled(), x.shape[1])) or project(self, x, features))
    result = _fit(z, labels, DISCRETE, epochs=3, polish=0)
    assert result.fidelity["test"] > 0.97
    assert {width for grad, width in widths if grad} == {16}
    assert {width for grad, width in widths if not grad} == {20}  # validation and scores: the whole latent
    widths.clear()
    _fit(z, labels, DISCRETE, epochs=3)
    assert {width for grad, width in widths if grad} == {16}  # the polish too
    torch.manual_seed(0)
    initial = PWNet(torch.zeros(3, 20), torch.eye(3), (), 8, 1e-5).heads.w1.detach()
    trained = result.model.heads.w1.detach()
    assert torch.equal(trained[:, 16:], initial[:, 16:]) and not torch.equal(trained[:, :16], initial[:, :16])


def test_training_imitates_a_continuous_black_box() -> None:
    rng = np.random.default_rng(0)
    z = rng.normal(size=(3000, 8)).astype(np.float32)
    target = np.tanh(z[:, :1] - 0.5 * z[:, 1:2]).astype(np.float32)
    result = _fit(z, ActionMap(BOX).normalized(target), BOX, activations=("tanh",), epochs=10)
    assert result.metric == "mse"
    assert result.fidelity["test"] < 0.1 * float(np.var(target))


def test_rescaled_actions_are_learned_before_the_affine_map_and_scored_in_env_units() -> None:
    """An SB3 SAC-like black box: actions tanh(y) unscaled onto [-2, 2]; the wrapper learns tanh(y) itself."""
    rng = np.random.default_rng(1)
    z = rng.normal(size=(3000, 8)).astype(np.float32)
    wide = ActionMap(ActionSpace("box", 1, low=np.array([-2.0], np.float32), high=np.array([2.0], np.float32)), squash="tanh", rescale=True)
    env_actions = wide.black_box_actions(z[:, :1] - 0.5 * z[:, 1:2])
    targets = wide.normalized(env_actions)
    np.testing.assert_allclose(targets, np.tanh(z[:, :1] - 0.5 * z[:, 1:2]), rtol=1e-5, atol=1e-6)
    episode = np.repeat(np.arange(30), 100)
    splits = split_rows(episode, 0.2, 0.1, 0)
    config = TrainingConfig(prototype_size=8, epochs=10, batch_size=128, seed=0)
    result = train_pwnet(z[:2], np.array([[1.0, -1.0]], np.float32), ("tanh",), z, targets, splits, config, wide)
    narrow = train_pwnet(z[:2], np.array([[1.0, -1.0]], np.float32), ("tanh",), z, targets, splits, config, ActionMap(BOX))
    assert result.fidelity["test"] == pytest.approx(4 * narrow.fidelity["test"], rel=1e-3)  # scale 2: MSE x 4


def _fit_with(config: TrainingConfig, latents: np.ndarray, targets: np.ndarray):
    episode = np.repeat(np.arange(len(latents) // 100), 100)
    splits = split_rows(episode, 0.2, 0.1, 0)
    protos = np.stack([latents[splits.train][targets[splits.train] == a][0] for a in range(DISCRETE.size)])
    return train_pwnet(protos, np.eye(3, dtype=np.float32), (), latents, targets, splits, config, ActionMap(DISCRETE))


def test_without_epochs_training_stops_when_validation_stops_improving() -> None:
    """Separable clusters converge fast: the patience rule ends training long before the step budget."""
    z, labels = _clusters()
    result = _fit_with(TrainingConfig(prototype_size=8, patience=3, max_steps=100_000, seed=0), z, labels)
    assert result.stopped == "patience"
    epochs = len(result.history)
    assert epochs < 100_000 / 5  # the budget would allow thousands of epochs of 5 steps
    losses = np.array([e["val_loss"] for e in result.history])
    best_before = np.minimum.accumulate(losses)[:-1]  # the best validation loss before each epoch
    improved = losses[1:] < best_before * (1 - 1e-3)
    assert not improved[-3:].any()  # the last `patience` epochs brought no 0.1% improvement ...
    assert improved[:-3].any()  # ... after earlier epochs that did
    assert result.fidelity["test"] > 0.97


def test_the_step_budget_and_a_fixed_epoch_count_are_honoured() -> None:
    z, labels = _clusters()
    capped = _fit_with(TrainingConfig(prototype_size=8, max_steps=7, batch_size=128, seed=0), z, labels)
    assert capped.stopped == "max_steps" and capped.steps == 7
    fixed = _fit_with(TrainingConfig(prototype_size=8, epochs=4, patience=1, batch_size=128, seed=0), z, labels)
    assert fixed.stopped == "epochs" and len(fixed.history) == 4


def test_training_threads_are_restored() -> None:
    import torch

    before = torch.get_num_threads()
    z, labels = _clusters(600)
    _fit_with(TrainingConfig(prototype_size=8, epochs=1, threads=1, seed=0), z, labels)
    assert torch.get_num_threads() == before


def test_value_targets_are_the_values_softmax_at_a_share_of_their_typical_margin() -> None:
    from pwconvert.pipeline.train import value_targets

    rng = np.random.default_rng(0)
    values = rng.normal(size=(200, 3)) * 5.0
    rows = np.arange(150)
    targets, tau = value_targets(values, rows, 0.5)
    top = np.sort(values[rows], axis=1)
    assert tau == pytest.approx(0.5 * np.median(top[:, -1] - top[:, -2]))  # the training rows' margin, not all rows'
    expected = np.exp(values / tau) / np.exp(values / tau).sum(axis=1, keepdims=True)
    assert np.allclose(targets.numpy(), expected, atol=1e-6)
    scaled, scaled_tau = value_targets(1000.0 * values + 7.0, rows, 0.5)  # another unit and offset: the same targets
    assert scaled_tau == pytest.approx(1000.0 * tau) and np.allclose(scaled.numpy(), targets.numpy(), atol=1e-5)
    assert value_targets(values, rows, 0.0) is None  # value_temperature 0: hard labels
    assert value_targets(np.ones((200, 3)), rows, 0.5) is None  # every state tied: no margin to scale by
    assert value_targets(values[:, :1], rows, 0.5) is None  # one output, not one value per action


def test_a_value_based_agent_is_distilled_a_near_tie_stays_near_even() -> None:
    """Two clusters where action 0 is best: by far in one, by a hair over action 1 in the other. Learned from the
    values, the wrapper's confidence follows theirs (surer in the first, near-even in the second); from the action
    alone, it is sure in both."""
    import torch

    rng = np.random.default_rng(0)
    n = 4000
    cluster = rng.integers(0, 4, n)  # 0, 1, 2: action 0, 1, 2 best by 10; 3: action 0 over action 1 by 0.2
    centres = rng.normal(size=(4, 16)) * 3
    latents = (centres[cluster] + rng.normal(size=(n, 16))).astype(np.float32)
    values = np.zeros((n, 3), np.float32)
    values[np.arange(n), np.minimum(cluster, 2) * (cluster < 3)] = 10.0
    values[cluster == 3] = [10.0, 9.8, 0.0]
    labels = values.argmax(axis=1)
    episode = np.repeat(np.arange(n // 100), 100)
    splits = split_rows(episode, 0.2, 0.1, 0)
    protos = np.stack([latents[splits.train][cluster[splits.train] == a][0] for a in range(3)])

    def confidence(temperature: float) -> tuple[float, float, float]:
        config = TrainingConfig(prototype_size=8, epochs=15, batch_size=128, seed=0, value_temperature=temperature)
        result = train_pwnet(protos, np.eye(3, dtype=np.float32), (), latents, labels, splits, config, ActionMap(DISCRETE), agent_values=values)
        test = splits.test
        with torch.no_grad():
            p = torch.softmax(result.model(torch.as_tensor(latents[test]))[0], dim=1).max(dim=1).values.numpy()
        return float(p[cluster[test] == 0].mean()), float(p[cluster[test] == 3].mean()), result.temperature

    sure, tied, tau = confidence(0.5)
    assert tau == pytest.approx(5.0)  # half the median margin, 10
    assert sure == pytest.approx(0.787, abs=0.05)  # softmax([2, 0, 0]) tops at 0.787
    assert tied == pytest.approx(0.48, abs=0.05)  # softmax([2, 1.96, 0]) tops at 0.48
    hard_sure, hard_tied, hard_tau = confidence(0.0)
    assert hard_tau is None and hard_sure > 0.9 and hard_tied > 0.9  # the action alone: a certainty the agent lacks


def _linear(n: int = 3000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A black box acting on argmax(A z): no gap between actions, so minibatch epochs leave errors at the boundaries."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, 8)).astype(np.float32)
    return z, (z @ rng.normal(size=(8, 3))).argmax(axis=1)


def test_the_polish_fits_what_the_epochs_left_and_reports_it() -> None:
    from dataclasses import replace

    from pwconvert.pipeline.train import POLISH_SHARE, fidelity

    z, labels = _linear()
    config = TrainingConfig(prototype_size=8, epochs=8, batch_size=128, seed=0, polish=0)
    plain = _fit_with(config, z, labels)
    polished = _fit_with(replace(config, polish=30), z, labels)
    assert plain.polish is None
    train = split_rows(np.repeat(np.arange(len(z) // 100), 100), 0.2, 0.1, 0).train
    report = polished.polish
    assert report["kept"] and report["rows"] == int(np.ceil(POLISH_SHARE * len(train))) and 1 <= report["iterations"] <= 30
    assert report["train_loss_after"] < report["train_loss_before"]
    plain_loss = fidelity(plain.model, torch.as_tensor(z[train]), torch.as_tensor(labels[train]), ActionMap(DISCRETE))[1]
    assert report["train_loss_before"] == pytest.approx(plain_loss, rel=1e-5)  # measured on the epochs' heads
    assert polished.fidelity["train"] > plain.fidelity["train"] + 0.01
    assert polished.fidelity["test"] > plain.fidelity["test"] + 0.01  # held out: fitted better, not memorised


def test_a_polish_that_raises_the_training_loss_is_undone(monkeypatch: pytest.MonkeyPatch) -> None:
    """Polished on one state alone, the heads fit it at the others' expense: the loss on all rows rises at the first
    check, the polish stops there, and the epochs' heads are kept as they were."""
    from dataclasses import replace

    import pwconvert.pipeline.train as train_module

    monkeypatch.setattr(train_module, "POLISH_SHARE", 1e-9)
    z, labels = _linear()
    config = TrainingConfig(prototype_size=8, epochs=2, batch_size=128, seed=0, polish=0)
    plain = _fit_with(config, z, labels)
    undone = _fit_with(replace(config, polish=30), z, labels)
    report = undone.polish
    assert report["rows"] == 1 and not report["kept"] and report["iterations"] == 0
    assert 1 <= report["tried"] <= train_module.POLISH_CHUNK  # stopped at the first check, not after all 30
    assert report["train_loss_after"] == report["train_loss_before"]
    for name, value in plain.model.heads.state_dict().items():
        assert torch.equal(undone.model.heads.state_dict()[name], value), name
    assert undone.fidelity == plain.fidelity


def test_a_polish_keeps_the_chunks_that_lowered_the_loss_and_undoes_the_first_that_did_not(monkeypatch: pytest.MonkeyPatch) -> None:
    """On a tenth of the states, L-BFGS first fits them better and then at the others' expense: the heads returned
    are those after the last chunk that lowered the loss on all training states, not the ones after the chunk that
    raised it."""
    from dataclasses import replace

    import pwconvert.pipeline.train as train_module
    from pwconvert.pipeline.train import fidelity

    monkeypatch.setattr(train_module, "POLISH_SHARE", 0.1)
    partial = 0
    for seed in (0, 1):
        z, labels = _linear(seed=seed)
        config = TrainingConfig(prototype_size=8, epochs=8, batch_size=128, seed=0, polish=60)
        result = _fit_with(config, z, labels)
        report = result.polish
        train = split_rows(np.repeat(np.arange(len(z) // 100), 100), 0.2, 0.1, 0).train
        final_loss = fidelity(result.model, torch.as_tensor(z[train]), torch.as_tensor(labels[train]), ActionMap(DISCRETE))[1]
        assert report["train_loss_after"] == pytest.approx(final_loss, rel=1e-5)  # the heads kept, not the last tried
        assert report["train_loss_after"] < report["train_loss_before"]
        partial += 0 < report["iterations"] < report["tried"]
        plain = _fit_with(replace(config, polish=report["iterations"]), z, labels)
        assert plain.polish["iterations"] == report["iterations"]  # the same L-BFGS path, cut where it was kept
        assert plain.polish["train_loss_after"] == pytest.approx(report["train_loss_after"], rel=1e-6)
    assert partial  # at least one polish was cut short by a chunk that raised the loss


def test_the_card_says_what_of_the_polish_was_kept() -> None:
    from pwconvert.explain.card import training_text

    base = {"epochs_run": 26, "stopped": "patience", "best_epoch": 25}
    polished = lambda kept, tried: {**base, "polished": {"rows": 3150, "iterations": kept, "tried": tried, "kept": kept > 0}}  # noqa: E731
    assert training_text(polished(30, 30)) == "26 epochs (stopped: patience; best 25), L-BFGS polish on the 3150 states fitted worst (30 iterations)"
    assert training_text(polished(20, 28)).endswith("(20 iterations kept; the 8 after them undone: they did not lower the training loss)")
    assert training_text(polished(0, 10)).endswith("(undone: the training loss did not fall)")
    assert training_text(base) == "26 epochs (stopped: patience; best 25)"


def test_no_polish_chunk_starts_after_the_time_budget() -> None:
    """A deadline already reached when the first chunk ends stops the polish there, kept, whatever its budget."""
    import time

    from pwconvert.pipeline.train import POLISH_CHUNK, _polish

    z, labels = _linear()
    fit = _fit_with(TrainingConfig(prototype_size=8, epochs=8, batch_size=128, seed=0, polish=0), z, labels)
    fit.model.cached_prototypes = None  # training again: p_ij follow the heads
    train = split_rows(np.repeat(np.arange(len(z) // 100), 100), 0.2, 0.1, 0).train
    args = (torch.as_tensor(z[train]), torch.as_tensor(labels[train]), None, True, 60)
    timed = _polish(copy.deepcopy(fit.model), *args, deadline=time.perf_counter())
    untimed = _polish(fit.model, *args)
    assert timed["kept"] and 1 <= timed["tried"] <= POLISH_CHUNK and timed["iterations"] == timed["tried"]
    assert untimed["tried"] > POLISH_CHUNK  # without the deadline the same polish goes on


def test_passes_over_many_states_run_in_row_chunks_sized_by_the_heads() -> None:
    from pwconvert.pipeline.train import CHUNK_ELEMENTS, row_chunks

    def model(count: int, size: int) -> PWNet:
        return PWNet(torch.zeros(count, 8), torch.ones(1, count), (), size, 1e-5)

    chunks = row_chunks(model(16, 50), 10_000)
    assert [len(c) for c in chunks[:-1]] == [CHUNK_ELEMENTS // 800] * (len(chunks) - 1) and len(chunks) > 1
    assert torch.equal(torch.cat(chunks), torch.arange(10_000))
    assert len(row_chunks(model(64, 50), 10_000)[0]) == CHUNK_ELEMENTS // 3200  # more prototypes: fewer rows a chunk


def test_the_loss_and_gradient_in_row_chunks_are_the_one_pass_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    """The polish's L-BFGS sees the same function in chunks: mean loss and gradient as one pass (to the bit in one
    chunk, to float rounding in several), and so do the evaluation passes' accuracy and loss."""
    import pwconvert.pipeline.train as train_module
    from pwconvert.pipeline.train import _backward_mean_loss, _loss, fidelity, row_chunks

    z, labels = _linear(n=1000)
    z, y = torch.as_tensor(z), torch.as_tensor(labels)
    torch.manual_seed(0)
    model = PWNet(z[:6].clone(), torch.as_tensor(np.repeat(np.eye(3, dtype=np.float32), 2, axis=1)), (), 8, 1e-5)
    whole = _loss(model, model(z)[0], y, True)
    whole.backward()
    expected = [p.grad.clone() for p in model.heads.parameters()]
    evaluated = fidelity(model, z, y, ActionMap(DISCRETE))
    model.zero_grad(set_to_none=True)
    assert len(row_chunks(model, len(z))) == 1  # one chunk: exactly the one pass, to the bit
    assert torch.equal(_backward_mean_loss(model, z, y, None, True), whole.detach())
    for got, want in zip((p.grad for p in model.heads.parameters()), expected, strict=True):
        assert torch.equal(got, want)
    model.zero_grad(set_to_none=True)
    monkeypatch.setattr(train_module, "CHUNK_ELEMENTS", 6 * 8 * 300)  # chunks of 300 rows: 300, 300, 300, 100
    assert [len(b) for b in row_chunks(model, len(z))] == [300, 300, 300, 100]
    chunked = _backward_mean_loss(model, z, y, None, True)
    assert float(chunked) == pytest.approx(float(whole), rel=1e-6)
    for got, want in zip((p.grad for p in model.heads.parameters()), expected, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    accuracy, loss = fidelity(model, z, y, ActionMap(DISCRETE))
    assert accuracy == evaluated[0] and 0.05 < accuracy < 0.95 and loss == pytest.approx(evaluated[1], rel=1e-6)
