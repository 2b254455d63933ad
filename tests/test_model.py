from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from torch import nn

from pwconvert.pipeline.actions import ActionMap
from pwconvert.pipeline.model import ExportedPolicy, PWNet, needed_action_steps
from pwconvert.spaces import ActionSpace


def _net(p: int = 3, latent: int = 8, size: int = 5, activations: tuple[str, ...] = (), m: int = 2, seed: int = 0) -> PWNet:
    torch.manual_seed(seed)
    weights = torch.zeros(m, p)
    for j in range(p):
        weights[j % m, j] = 1.0 if j % 2 == 0 else -1.0
    return PWNet(torch.randn(p, latent), weights, activations, size, 1e-5)


def test_batched_heads_equal_the_papers_per_prototype_modules() -> None:
    """Linear -> InstanceNorm1d -> ReLU -> Linear per prototype, as in the paper's Table 3."""
    net = _net(p=4, latent=8, size=6)
    z = torch.randn(10, 8)
    for j in range(4):
        head = nn.Sequential(nn.Linear(8, 6), nn.InstanceNorm1d(6), nn.ReLU(), nn.Linear(6, 6))
        with torch.no_grad():
            head[0].weight.copy_(net.heads.w1[j].T)
            head[0].bias.copy_(net.heads.b1[j])
            head[3].weight.copy_(net.heads.w2[j].T)
            head[3].bias.copy_(net.heads.b2[j])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # InstanceNorm1d on 2-D input warns about num_features
            expected = head(z)
            expected_own = head(net.prototype_latents[j : j + 1])[0]
        torch.testing.assert_close(net.heads(z)[:, j], expected, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(net.heads.own(net.prototype_latents)[j], expected_own, rtol=1e-5, atol=1e-5)


def test_similarity_is_maximal_at_each_prototype_and_matches_the_formula() -> None:
    net = _net()
    sims = net.similarities(net.prototype_latents)
    torch.testing.assert_close(torch.diagonal(sims), torch.full((3,), math.log(1 / 1e-5)), rtol=0, atol=1e-4)
    z = torch.randn(7, 8)
    d2 = ((net.heads(z) - net.heads.own(net.prototype_latents)) ** 2).sum(-1)
    torch.testing.assert_close(net.similarities(z), torch.log((d2 + 1) / (d2 + 1e-5)))
    assert (net.similarities(z) > 0).all() and (net.similarities(z) <= math.log(1e5) + 1e-4).all()


def test_action_values_are_w_prime_times_similarities() -> None:
    net = _net()
    z = torch.randn(5, 8)
    values, sims = net(z)
    torch.testing.assert_close(values, sims @ net.weights.T)


def test_features_zero_on_the_batch_and_prototypes_can_be_left_out_of_a_training_pass() -> None:
    """Training passes only the nonzero latent features: same values, same gradients, none for the left-out weights."""
    net = _net(latent=8)
    zero = torch.tensor([1, 4, 5])
    kept = torch.tensor([0, 2, 3, 6, 7])
    with torch.no_grad():
        net.prototype_latents[:, zero] = 0.0
    z = torch.randn(9, 8)
    z[:, zero] = 0.0
    gradients = []
    for values in (net(z)[0], net(z[:, kept], kept)[0]):
        net.heads.zero_grad()
        (values * torch.arange(1.0, 3.0)).sum().backward()
        gradients.append({name: p.grad.clone() for name, p in net.heads.named_parameters()})
    torch.testing.assert_close(net(z[:, kept], kept)[0], net(z)[0])
    for name in ("w1", "b1", "w2"):
        torch.testing.assert_close(gradients[1][name], gradients[0][name])
    assert gradients[1]["w1"][:, kept].abs().sum() > 0
    assert torch.equal(gradients[1]["w1"][:, zero], torch.zeros(3, 3, 5))


def test_only_the_heads_are_trainable() -> None:
    net = _net()
    trainable = {name for name, p in net.named_parameters() if p.requires_grad}
    assert trainable == {"heads.w1", "heads.b1", "heads.w2", "heads.b2"}
    assert {name for name, _ in net.named_buffers()} == {"prototype_latents", "weights"}


def test_cached_prototypes_give_the_same_outputs() -> None:
    net = _net()
    z = torch.randn(6, 8)
    before = net(z)[0].detach()
    net.cache_prototypes()
    assert net.cached_prototypes is not None and not net.cached_prototypes.requires_grad
    torch.testing.assert_close(net(z)[0], before)


def test_continuous_activations_and_clipping() -> None:
    net = _net(activations=("tanh", "relu"))
    space = ActionSpace("box", 2, low=np.array([-0.5, 0.0], np.float32), high=np.array([0.5, 0.3], np.float32))
    policy = ExportedPolicy(net, ActionMap(space))
    z = torch.randn(50, 8)
    action, values, sims, _, _ = policy(z)
    expected = torch.stack([torch.tanh(values[:, 0]), torch.relu(values[:, 1])], dim=1)
    torch.testing.assert_close(action, torch.minimum(torch.maximum(expected, torch.tensor([-0.5, 0.0])), torch.tensor([0.5, 0.3])))
    assert sims.shape == (50, 3)


def test_discrete_action_is_argmax_plus_start() -> None:
    policy = ExportedPolicy(_net(), ActionMap(ActionSpace("discrete", 2, start=3)))
    action, values, *_ = policy(torch.randn(20, 8))
    assert action.dtype == torch.int64
    torch.testing.assert_close(action, values.argmax(dim=1) + 3)


@pytest.mark.parametrize("limit", [10_000, 0])
def test_export_layout_computes_the_same_function(limit: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Both layouts of ExportedPolicy (block-diagonal and batched second layers) equal PWNet's computation."""
    import pwconvert.pipeline.model as model_module

    monkeypatch.setattr(model_module, "BLOCK_DIAGONAL_LIMIT", limit)
    net = _net(p=5, latent=8, size=6, activations=("tanh", "sigmoid"))
    space = ActionSpace("box", 2, low=np.array([-3, 0], np.float32), high=np.array([3, 2], np.float32))
    policy = ExportedPolicy(net, ActionMap(space, squash="tanh", rescale=True))
    assert policy.block_diagonal == (limit > 0)
    z = torch.randn(40, 8)
    for fast, plain in zip(policy(z), policy.reference(z)):
        torch.testing.assert_close(fast, plain, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    ("activations", "low", "high", "rescale", "needed"),
    [
        (("tanh", "relu", "relu"), [-1, 0, 0], [1, 1, 1], False, {"scale": False, "offset": False, "floor": True, "ceiling": True}),  # CarRacing
        (("relu", "relu"), [0, 0], [1, 1], False, {"scale": False, "offset": False, "floor": False, "ceiling": True}),
        (("tanh", "sigmoid"), [-2, -1], [2, 1.5], False, {"scale": False, "offset": False, "floor": False, "ceiling": False}),
        (("sigmoid",), [0], [1], False, {"scale": False, "offset": False, "floor": True, "ceiling": True}),  # a runtime's sigmoid may pass 1
        (("identity", "tanh"), [-2, -0.5], [2, 0.5], False, {"scale": False, "offset": False, "floor": True, "ceiling": True}),
        (("tanh",), [-3], [5], True, {"scale": True, "offset": True, "floor": True, "ceiling": True}),  # SAC-style rescale onto [-3, 5]
        (("relu",), [-2], [2], True, {"scale": True, "offset": False, "floor": False, "ceiling": True}),
    ],
)
def test_the_graph_leaves_out_only_action_steps_that_cannot_change_the_action(activations, low, high, rescale, needed) -> None:
    space = ActionSpace("box", len(low), low=np.array(low, np.float32), high=np.array(high, np.float32))
    actions = ActionMap(space, rescale=rescale)
    assert needed_action_steps(activations, actions) == needed
    policy = ExportedPolicy(_net(p=4, activations=activations, m=len(low)), actions)
    z = torch.randn(200, 8) * 50  # large latents: saturated activations, values far outside the bounds
    for fast, plain in zip(policy(z), policy.reference(z)):
        torch.testing.assert_close(fast, plain, rtol=1e-5, atol=1e-5)
