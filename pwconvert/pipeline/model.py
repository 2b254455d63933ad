"""The Prototype-Wrapper Network (Kenny et al., ICLR 2023), working on cached latents z = f_enc(s).

    z_ij = h_ij(z)                      one projection head per prototype (all heads batched)
    sim_ij = log((d^2 + 1) / (d^2 + eps)),  d = |z_ij - p_ij|,  p_ij = h_ij(f_enc(s_p_ij))
    a'_i = sum_j W'_ij sim_ij           W' fixed, set by a person
    action = argmax a' (discrete) | clip(offset + scale * act_i(a'_i)) (continuous; see pwconvert.pipeline.actions)

Each head is Linear -> row-wise normalisation -> ReLU -> Linear (the paper's InstanceNorm1d on a 2-D input
normalises each row over its features, which is layer_norm without affine parameters).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pwconvert.pipeline.actions import ActionMap

NORM_EPS = 1e-5  # InstanceNorm1d's default
ACTIVATIONS = {"identity": lambda x: x, "tanh": torch.tanh, "sigmoid": torch.sigmoid, "relu": torch.relu}
APPROXIMATION_SLACK = 1e-3
"""Runtimes approximate tanh and sigmoid: onnxruntime 1.32's reach 1 + 2e-7 (tests/test_export.py measures it)."""
ACTIVATION_RANGES = {
    "identity": (-math.inf, math.inf),
    "tanh": (-1.0 - APPROXIMATION_SLACK, 1.0 + APPROXIMATION_SLACK),
    "sigmoid": (-APPROXIMATION_SLACK, 1.0 + APPROXIMATION_SLACK),
    "relu": (0.0, math.inf),  # max(x, 0): exact in every runtime
}
"""Ranges the activations' float32 outputs stay within, in any runtime."""


def needed_action_steps(activations: tuple[str, ...], actions: ActionMap) -> dict[str, bool]:
    """Which of scale, offset, floor (max with low) and ceiling (min with high) can change a continuous action.

    A step that cannot is left out of the exported graph (every node costs at least half a microsecond at batch 1).
    Float32 multiplication by a positive constant and addition of a constant are monotone, so an activation's range
    mapped through the affine step in float32 bounds every output: where it lies within [low, high], clipping
    changes nothing.
    """
    scale, offset = actions.scale.astype(np.float32), actions.offset.astype(np.float32)
    ends = np.array([ACTIVATION_RANGES[kind] for kind in activations], np.float32).T  # (2, M)
    with np.errstate(invalid="ignore", over="ignore"):
        reach = offset + scale * ends  # float32 throughout, as the graph computes it
    lower, upper = np.nanmin(reach, axis=0), np.nanmax(reach, axis=0)
    return {
        "scale": bool(np.any(scale != 1)),
        "offset": bool(np.any(offset != 0)),
        "floor": bool(np.any(~(lower >= actions.space.low))),
        "ceiling": bool(np.any(~(upper <= actions.space.high))),
    }


class PrototypeHeads(nn.Module):
    """P projection heads with stacked weights: one matmul per layer for all heads, not a loop over P modules."""

    def __init__(self, count: int, latent_size: int, size: int) -> None:
        super().__init__()
        self.w1 = nn.Parameter(torch.empty(count, latent_size, size))
        self.b1 = nn.Parameter(torch.empty(count, size))
        self.w2 = nn.Parameter(torch.empty(count, size, size))
        self.b2 = nn.Parameter(torch.empty(count, size))
        for weight, bias, fan_in in ((self.w1, self.b1, latent_size), (self.w2, self.b2, size)):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default initialisation, per head
            nn.init.uniform_(weight, -bound, bound)
            nn.init.uniform_(bias, -bound, bound)

    @property
    def size(self) -> int:
        return self.w2.shape[-1]

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Every head on every latent: (B, L) -> (B, P, D)."""
        return self.project(z).transpose(0, 1)

    def project(self, z: torch.Tensor, features: torch.Tensor | None = None) -> torch.Tensor:
        """Every head on every latent, heads first (the layout the batched matmul produces): (B, L) -> (P, B, D).

        `features`: z holds only these latent features, the others being zero (see PWNet.similarities)."""
        count, _, size = self.w1.shape
        w1 = self.w1 if features is None else self.w1[:, features]
        h = torch.addmm(self.b1.reshape(-1), z, w1.transpose(0, 1).reshape(-1, count * size))  # (B, P*D)
        h = F.relu(F.layer_norm(h.view(-1, count, size), (size,), eps=NORM_EPS))  # (B, P, D)
        return torch.baddbmm(self.b2.unsqueeze(1), h.transpose(0, 1), self.w2)  # (P, B, D)

    def own(self, z: torch.Tensor) -> torch.Tensor:
        """Head p on latent p only (the prototypes): (P, L) -> (P, D)."""
        h = torch.einsum("pl,pld->pd", z, self.w1) + self.b1
        h = F.relu(F.layer_norm(h, (self.size,), eps=NORM_EPS))
        return torch.einsum("pd,pde->pe", h, self.w2) + self.b2


class PWNet(nn.Module):
    """Only `heads` is trained; the prototype latents and W' are fixed buffers."""

    def __init__(
        self,
        prototype_latents: torch.Tensor,
        weights: torch.Tensor,
        activations: tuple[str, ...],
        prototype_size: int,
        eps: float,
    ) -> None:
        super().__init__()
        count, latent_size = prototype_latents.shape
        self.heads = PrototypeHeads(count, latent_size, prototype_size)
        self.register_buffer("prototype_latents", prototype_latents.float())  # (P, L) f_enc(s_p)
        self.register_buffer("weights", weights.float())  # (M, P) W'
        self.activations = tuple(activations)
        self.eps = float(eps)
        self.register_buffer("cached_prototypes", None)  # (P, D) once cache_prototypes() ran

    def prototypes(self) -> torch.Tensor:
        """p_ij = h_ij(f_enc(s_p_ij)): (P, D); recomputed while training, a constant once cached."""
        return self.cached_prototypes if self.cached_prototypes is not None else self.heads.own(self.prototype_latents)

    def cache_prototypes(self) -> None:
        """Freeze p_ij after training (Algorithm 1, line 13): inference no longer runs the prototypes' heads."""
        with torch.no_grad():
            self.cached_prototypes = self.heads.own(self.prototype_latents).detach()

    def similarities(self, z: torch.Tensor, features: torch.Tensor | None = None) -> torch.Tensor:
        """(B, L) -> (B, P), each in (0, log(1/eps)].

        `features` (training only): z holds just these latent features, and the others are zero on z and on every
        prototype. Their weights then neither change the result nor get a gradient, so the first layers' matmuls
        can leave them out (ReLU latents often have units that never fire on the training states)."""
        if self.cached_prototypes is not None:
            h, p = self.heads.project(z), self.cached_prototypes
        else:  # training: the prototypes ride along in the same batched pass, and head p's view of prototype p is kept
            prototypes = self.prototype_latents if features is None else self.prototype_latents[:, features]
            both = self.heads.project(torch.cat([z, prototypes]), features)  # (P, B + P, D)
            h, p = both[:, : len(z)], torch.diagonal(both[:, len(z) :]).T  # (P, B, D), (P, D)
        d2 = (h - p.unsqueeze(1)).pow(2).sum(dim=-1).T  # (B, P)
        return torch.log((d2 + 1.0) / (d2 + self.eps))

    def forward(self, z: torch.Tensor, features: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(action values a' (B, M), similarities (B, P)); `features` as in `similarities`."""
        sims = self.similarities(z, features)
        return sims @ self.weights.T, sims

    def activate(self, values: torch.Tensor) -> torch.Tensor:
        """Continuous actions: each dimension's activation; discrete scores are returned unchanged."""
        if not self.activations:
            return values
        return torch.stack([ACTIVATIONS[name](values[:, i]) for i, name in enumerate(self.activations)], dim=1)


BLOCK_DIAGONAL_LIMIT = 128
"""Up to this many head units (P * D) the second layers run as one block-diagonal matmul (one node fewer, P times
the multiply-adds), beyond as a batched matmul. Measured (benchmarks/bench_inference.py): block-diagonal is faster
at P*D = 32 at batch 1 and 1024; at P*D = 200 it ties at batch 1 and is 35% slower at batch 1024."""


class ExportedPolicy(nn.Module):
    """z -> the bundle's outputs (pwconvert.runtime.OUTPUTS), laid out for a fast ONNX graph.

    `forward` computes exactly PWNet's function, plus each prototype's contribution W' * sim and the familiarity
    (mean similarity), in fewer, cheaper graph nodes (per-node dispatch dominates at batch 1): all first layers are
    one matmul on stacked weights, the cached prototypes are folded into the second layers' biases
    (h - p = W2 r + (b2 - p)), the second layers are one block-diagonal matmul while small, and one matmul with a
    bias gives [d^2 + 1 | d^2 + eps] per head. After one Log, similarities, contributions and action values are
    all linear in [log(d^2 + 1) | log(d^2 + eps)], so one matmul and one Split give the three of them.
    `reference` is the plain PWNet computation the exported graph is checked against.
    """

    def __init__(self, model: PWNet, actions: ActionMap) -> None:
        super().__init__()
        if model.cached_prototypes is None:
            model.cache_prototypes()
        self.model = model
        self.discrete = actions.space.discrete
        self.start = actions.space.start
        if not self.discrete:
            for name, value in (("low", actions.space.low), ("high", actions.space.high), ("offset", actions.offset), ("scale", actions.scale)):
                self.register_buffer(name, torch.as_tensor(value, dtype=torch.float32))
            self.needed = needed_action_steps(model.activations, actions)
        heads = model.heads
        count, latent, size = heads.w1.shape
        self.count, self.size, self.actions = count, size, model.weights.shape[0]
        self.block_diagonal = count * size <= BLOCK_DIAGONAL_LIMIT
        with torch.no_grad():
            self.register_buffer("w1", heads.w1.permute(1, 0, 2).reshape(latent, count * size).clone())  # (L, P*D)
            self.register_buffer("b1", heads.b1.reshape(count * size).clone())
            shift = heads.b2 - model.cached_prototypes  # (P, D)
            pair = torch.cat([torch.eye(count)] * 2, dim=1)  # (P, 2P): d^2 twice
            if self.block_diagonal:
                self.register_buffer("w2", torch.block_diag(*heads.w2.unbind(0)).clone())  # (P*D, P*D)
                self.register_buffer("shift", shift.reshape(count * size).clone())
                self.register_buffer("block_sum", torch.block_diag(*[torch.ones(size, 1)] * count) @ pair)  # (P*D, 2P)
            else:
                self.register_buffer("w2", heads.w2.clone())  # (P, D, D)
                self.register_buffer("shift", shift.unsqueeze(1).clone())  # (P, 1, D)
                self.register_buffer("block_sum", pair)
            self.register_buffer("offsets", torch.cat([torch.ones(count), torch.full((count,), model.eps)]))  # (2P,)
            weights_t = model.weights.T.contiguous()  # (P, M)
            linear = torch.cat([torch.eye(count), torch.diag(weights_t.sum(dim=1)), weights_t], dim=1)  # sims, contributions, values
            self.register_buffer("readout", torch.cat([linear, -linear]))  # (2P, 2P + M)

    def _act(self, values: torch.Tensor) -> torch.Tensor:
        if self.discrete:
            return torch.argmax(values, dim=-1) + self.start
        return torch.minimum(torch.maximum(self.offset + self.scale * self.model.activate(values), self.low), self.high)

    def _activate_in_graph(self, values: torch.Tensor) -> torch.Tensor:
        """PWNet.activate with one node per distinct activation (a per-column stack exports as ~10 nodes)."""
        kinds = self.model.activations
        first, *others = sorted(set(kinds), key=lambda kind: (kind != "identity", kind))  # identity first: it costs no node
        out = ACTIVATIONS[first](values)
        for kind in others:
            out = torch.where(torch.tensor([k == kind for k in kinds]), ACTIVATIONS[kind](values), out)
        return out

    def _act_in_graph(self, values: torch.Tensor) -> torch.Tensor:
        """`_act` without the steps that cannot change the result here (see needed_action_steps)."""
        if self.discrete:
            return self._act(values)
        out = self._activate_in_graph(values)
        if self.needed["scale"]:
            out = out * self.scale
        if self.needed["offset"]:
            out = out + self.offset
        if self.needed["floor"]:
            out = torch.maximum(out, self.low)
        if self.needed["ceiling"]:
            out = torch.minimum(out, self.high)
        return out

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, ...]:
        r = (z @ self.w1 + self.b1).reshape(-1, self.count, self.size)  # (B, P, D)
        r = F.relu(F.layer_norm(r, (self.size,), eps=NORM_EPS))
        if self.block_diagonal:
            u = r.reshape(-1, self.count * self.size) @ self.w2 + self.shift  # (B, P*D): h - p per head
            squares = u * u
        else:
            u = torch.matmul(r.transpose(0, 1), self.w2) + self.shift  # (P, B, D)
            squares = (u * u).sum(dim=-1).transpose(0, 1)  # (B, P)
        logs = torch.log(torch.addmm(self.offsets, squares, self.block_sum))  # (B, 2P): [log(d2 + 1) | log(d2 + eps)]
        sims, contributions, values = torch.split(logs @ self.readout, [self.count, self.count, self.actions], dim=1)
        return self._act_in_graph(values), values, sims, contributions, sims.mean(dim=-1)

    def reference(self, z: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The same outputs by PWNet's own computation."""
        values, sims = self.model(z)
        contributions = sims * self.model.weights.sum(dim=0)  # W' has one nonzero per prototype: its own action's
        return self._act(values), values, sims, contributions, sims.mean(dim=-1)
