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
