"""PW-Net* (the paper's ablation, after ProtoPNet): one shared projection head for all prototypes, the prototypes
learned as parameters in its space with the clustering and separation losses of the paper's appendix B, then each
projected onto the nearest training latent (in the head's space). W' stays the manifest's.

Discrete actions (lambda 0.8 and 0.08): Clst = mean over the batch of the squared distance to the nearest prototype
of the black box's action, Sep = minus the same for the other actions' prototypes. Continuous (lambda 0.08 and
0.008): Clst = sum over prototypes of the squared distance to the nearest latent of the batch, Sep = minus the sum
of squared distances between prototypes.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pwconvert.baselines.common import Setting
from pwconvert.pipeline.collect import Policy
from pwconvert.pipeline.model import ACTIVATIONS, NORM_EPS

LAMBDAS = {True: (0.8, 0.08), False: (0.08, 0.008)}  # discrete, continuous: (clustering, separation)
_CHUNK = 65536


class SharedHeadPWNet(nn.Module):
    def __init__(self, latent_size: int, size: int, count: int, weights: np.ndarray, activations: tuple[str, ...], eps: float) -> None:
        super().__init__()
        self.head = nn.Sequential(nn.Linear(latent_size, size), nn.LayerNorm(size, elementwise_affine=False, eps=NORM_EPS), nn.ReLU(), nn.Linear(size, size))
        self.prototypes = nn.Parameter(torch.rand(count, size))  # ProtoPNet's uniform initialisation
        self.register_buffer("weights", torch.as_tensor(weights, dtype=torch.float32))
        self.activations, self.eps = activations, eps

    def distances(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(head outputs (B, D), squared distances to every prototype (B, P))."""
        h = self.head(z)
        return h, torch.cdist(h, self.prototypes).pow(2)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        _, d2 = self.distances(z)
        sims = torch.log((d2 + 1.0) / (d2 + self.eps))
        return sims @ self.weights.T, sims

    def activate(self, values: torch.Tensor) -> torch.Tensor:
        if not self.activations:
            return values
        return torch.stack([ACTIVATIONS[a](values[:, i]) for i, a in enumerate(self.activations)], dim=1)

    def project(self, latents: torch.Tensor) -> np.ndarray:
        """Replace each prototype by the head output of its nearest training latent; return those rows."""
        with torch.no_grad():
            best = torch.full((len(self.prototypes),), math.inf)
            rows = torch.zeros(len(self.prototypes), dtype=torch.long)
            for start in range(0, len(latents), _CHUNK):
                h, d2 = self.distances(latents[start : start + _CHUNK])
                value, index = d2.min(dim=0)
                better = value < best
                best[better], rows[better] = value[better], index[better] + start
            self.prototypes.copy_(self.head(latents[rows]))
        return rows.numpy()


def train_pwnet_star(setting: Setting, seed: int) -> Policy:
    model, _ = fit_pwnet_star(setting, seed)
    return setting.latent_policy(_values(model))


def fit_pwnet_star(setting: Setting, seed: int) -> tuple[SharedHeadPWNet, np.ndarray]:
    """The trained model, its prototypes already projected, and the training rows they were projected onto."""
    config = setting.manifest.training
    discrete = setting.actions.space.discrete
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    activations = () if discrete else tuple(a.activation or "identity" for a in setting.manifest.actions)
    model = SharedHeadPWNet(setting.latents.shape[1], config.prototype_size, setting.weights.shape[1], setting.weights, activations, config.eps)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    schedule = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=config.lr_decay)
    z = torch.as_tensor(setting.latents[setting.splits.train], dtype=torch.float32)
    y = torch.as_tensor(setting.targets[setting.splits.train])
    own = torch.as_tensor(setting.prototype_actions)  # (P,) the action each prototype drives
    lam_clst, lam_sep = LAMBDAS[discrete]
    for _ in range(config.epochs):
        for batch in torch.randperm(len(z), generator=generator).split(config.batch_size):
            h, d2 = model.distances(z[batch])
            sims = torch.log((d2 + 1.0) / (d2 + model.eps))
            values = sims @ model.weights.T
            if discrete:
                task = F.cross_entropy(values, y[batch])
                mine = own[None, :] == y[batch][:, None]  # (B, P): prototypes of the black box's action
                inf = torch.tensor(math.inf)
                clst = torch.where(mine, d2, inf).min(dim=1).values
                sep = torch.where(~mine, d2, inf).min(dim=1).values
                clst, sep = clst[torch.isfinite(clst)].mean(), -sep[torch.isfinite(sep)].mean()
            else:
                task = F.mse_loss(model.activate(values), y[batch])
                clst = d2.min(dim=0).values.sum()
                gaps = torch.cdist(model.prototypes, model.prototypes).pow(2)
                sep = -gaps.sum()
            loss = task + lam_clst * clst + lam_sep * sep
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        schedule.step()
    rows = model.project(z)
    return model.eval(), setting.splits.train[rows]


def _values(model: SharedHeadPWNet):
    def values_of(latents: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            values, _ = model(torch.as_tensor(latents))
            return model.activate(values).numpy()

    return values_of
