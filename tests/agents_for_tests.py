"""Small purpose-built agents for the tests (importable, so pickled copies of them can be loaded)."""

from __future__ import annotations

import torch
from torch import nn


class MLPAgent(nn.Module):
    """obs (B, n_in) -> head output (B, n_out); `head` is the final linear layer."""

    def __init__(self, n_in: int = 4, n_out: int = 2, hidden: int = 32, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.body = nn.Sequential(nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.ReLU())
        self.head = nn.Linear(hidden, n_out)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(obs))


class SoftmaxAgent(MLPAgent):
    """Returns probabilities: the output is not a linear layer's, so it cannot be split."""

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.head(self.body(obs)), dim=-1)


class TupleAgent(MLPAgent):
    """An actor-critic returning (logits, value)."""

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self.head(self.body(obs))
        return logits, logits.sum(dim=-1)


class BranchingAgent(MLPAgent):
    """Data-dependent control flow: tracing records one branch, so the exported graph is wrong elsewhere."""

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if bool(obs[:, 0].sum() > 0):
            return self.head(self.body(obs)) * 3.0
        return self.head(self.body(obs))


class MatMulHeadAgent(nn.Module):
    """The final layer written as `z @ W.T + b` with raw parameters instead of an nn.Linear."""

    def __init__(self, n_in: int = 4, n_out: int = 2, hidden: int = 16) -> None:
        super().__init__()
        torch.manual_seed(1)
        self.body = nn.Sequential(nn.Linear(n_in, hidden), nn.Tanh())
        self.pi_weight = nn.Parameter(torch.randn(n_out, hidden))
        self.pi_bias = nn.Parameter(torch.randn(n_out))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.body(obs) @ self.pi_weight.T + self.pi_bias


def build_mlp_agent() -> MLPAgent:
    """A factory for state dicts of MLPAgent (named in manifests as agents_for_tests:build_mlp_agent)."""
    return MLPAgent()


def broken_factory() -> MLPAgent:
    raise RuntimeError("no GPU found")


def _example_weights() -> dict[str, torch.Tensor]:
    """The bundled CartPole actor's weights (body.0, body.2, head): a competent policy to rebuild in other shapes."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "cartpole" / "agent.pt"
    return {k: v.clone() for k, v in torch.jit.load(str(path)).state_dict().items()}


class DuelingAgent(nn.Module):
    """A dueling Q-network, q = V(f) + A(f) - mean A(f): its output is no single linear layer's.

    `features` and `advantage` carry the CartPole example's weights, so its greedy action is the example's.
    """

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(5)
        self.features = nn.Sequential(nn.Linear(4, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh())
        self.value = nn.Linear(64, 1)
        self.advantage = nn.Linear(64, 2)
        weights = _example_weights()
        with torch.no_grad():
            for index in (0, 2):
                self.features[index].weight.copy_(weights[f"body.{index}.weight"])
                self.features[index].bias.copy_(weights[f"body.{index}.bias"])
            self.advantage.weight.copy_(weights["head.weight"])
            self.advantage.bias.copy_(weights["head.bias"])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        f = self.features(obs)
        a = self.advantage(f)
        return self.value(f) + a - a.mean(dim=1, keepdim=True)


class BatchNormAgent(nn.Module):
    """A BatchNorm'd feature stack and a log-softmax output (not a linear layer's), acting like the CartPole example.

    The BatchNorm's running statistics are not trivial, and its affine parameters undo them in eval mode.
    """

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(6)
        self.features = nn.Sequential(nn.Linear(4, 64), nn.BatchNorm1d(64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh())
        self.policy = nn.Linear(64, 2)
        weights = _example_weights()
        norm = self.features[1]
        with torch.no_grad():
            for mine, theirs in ((0, 0), (3, 2)):
                self.features[mine].weight.copy_(weights[f"body.{theirs}.weight"])
                self.features[mine].bias.copy_(weights[f"body.{theirs}.bias"])
            norm.running_mean.copy_(torch.randn(64) * 0.5)
            norm.running_var.copy_(torch.rand(64) + 0.5)
            norm.weight.copy_(torch.sqrt(norm.running_var + norm.eps))
            norm.bias.copy_(norm.running_mean)
            self.policy.weight.copy_(weights["head.weight"])
            self.policy.bias.copy_(weights["head.bias"])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.log_softmax(self.policy(self.features(obs)), dim=-1)


def build_batchnorm_agent() -> BatchNormAgent:
    """A factory for state dicts of BatchNormAgent (agents_for_tests:build_batchnorm_agent)."""
    return BatchNormAgent()
