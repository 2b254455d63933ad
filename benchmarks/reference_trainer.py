"""A trainer written the way the paper describes it, as the baseline for pwconvert's batched one.

One head module per prototype (Linear -> InstanceNorm1d -> ReLU -> Linear), visited in a Python loop; every
batch pushes each prototype's latent through its head again (Algorithm 1, lines 9-10); batch size 32; Adam with
exponential learning-rate decay; cross-entropy against the black box's action; with `eval_rows`, an evaluation
pass over those rows after every epoch, keeping the best epoch, as the authors' scripts do.
"""

from __future__ import annotations

import copy
import time
import warnings

import numpy as np
import torch
from torch import nn


class LoopPWNet(nn.Module):
    def __init__(self, prototype_latents: np.ndarray, weights: np.ndarray, size: int, eps: float) -> None:
        super().__init__()
        count, latent = prototype_latents.shape
        self.heads = nn.ModuleList(nn.Sequential(nn.Linear(latent, size), nn.InstanceNorm1d(size), nn.ReLU(), nn.Linear(size, size)) for _ in range(count))
        self.register_buffer("prototypes", torch.as_tensor(prototype_latents, dtype=torch.float32))
        self.weights = weights  # (M, P) numpy: read per (action, prototype) in the loop
        self.eps = eps

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        values = []
        for i in range(self.weights.shape[0]):
            value = torch.zeros(len(z))
            for j in np.flatnonzero(self.weights[i]):
                head = self.heads[j]
                p = head(self.prototypes[j : j + 1])  # the prototype through its head, every batch
                d2 = (head(z) - p).pow(2).sum(dim=1)
                value = value + float(self.weights[i, j]) * torch.log((d2 + 1) / (d2 + self.eps))
            values.append(value)
        return torch.stack(values, dim=1)


def train_reference(prototype_latents, weights, latents, targets, train_rows, epochs, seed, size=50, lr=0.01, decay=0.95, batch_size=32, max_steps=None, eval_rows=None):
    """(model, seconds per epoch); with `max_steps`, times that many steps and extrapolates one epoch."""
    warnings.filterwarnings("ignore", message=".*num_features.*")  # InstanceNorm1d on 2-D input, as in the paper's code
    torch.manual_seed(seed)
    model = LoopPWNet(prototype_latents, weights, size, 1e-5)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=decay)
    z = torch.as_tensor(latents[train_rows], dtype=torch.float32)
    y = torch.as_tensor(targets[train_rows])
    generator = torch.Generator().manual_seed(seed)
    steps_per_epoch = -(-len(z) // batch_size)
    started, steps, best, state = time.perf_counter(), 0, None, None
    for _ in range(epochs):
        for batch in torch.randperm(len(z), generator=generator).split(batch_size):
            loss = nn.functional.cross_entropy(model(z[batch]), y[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            steps += 1
            if max_steps is not None and steps >= max_steps:
                return model, (time.perf_counter() - started) / steps * steps_per_epoch
        schedule.step()
        if eval_rows is not None:
            score = accuracy(model, latents[eval_rows], targets[eval_rows])
            if best is None or score > best:
                best, state = score, copy.deepcopy(model.state_dict())
    if eval_rows is not None:
        model.load_state_dict(state)
    return model, (time.perf_counter() - started) / epochs


def accuracy(model: LoopPWNet, latents: np.ndarray, targets: np.ndarray) -> float:
    with torch.no_grad():
        return float((model(torch.as_tensor(latents)).argmax(dim=1).numpy() == targets).mean())
