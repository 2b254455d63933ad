"""What every method trains on: the black box, the data it produced, the split and the manifest's prototypes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pwconvert.agents import BlackBox
from pwconvert.manifest import Manifest
from pwconvert.pipeline.actions import ActionMap
from pwconvert.pipeline.collect import Policy, Trajectories
from pwconvert.pipeline.train import Splits
from pwconvert.spaces import ObservationSpace


@dataclass
class Setting:
    manifest: Manifest
    observation: ObservationSpace
    black_box: BlackBox
    actions: ActionMap
    data: Trajectories
    splits: Splits
    weights: np.ndarray
    """W' (M, P) of the manifest's prototypes: which prototype drives which action, with which sign."""
    prototype_actions: np.ndarray
    """(P,) the action each manifest prototype drives."""

    @property
    def targets(self) -> np.ndarray:
        """What a wrapper learns: action indices, or actions before the black box's affine map."""
        return self.actions.normalized(self.data.actions)

    @property
    def latents(self) -> np.ndarray:
        return self.data.extras["latents"]

    @property
    def agent_values(self) -> np.ndarray | None:
        """The black box's action values, which pwconvert's trainer learns for a value-based agent (else None)."""
        return self.black_box.values_to_learn(self.data.extras["outputs"])

    def latent_policy(self, values_of) -> Policy:
        """A Policy from a function latents (B, L) -> action values (B, M), acting as the bundle's graph does."""
        space = self.actions.space

        def act(obs: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
            values = values_of(self.black_box.latents(obs))
            if space.discrete:
                return space.to_env(values), {}
            return space.to_env(self.actions.offset + self.actions.scale * values), {}

        return act


def torch_values(model, activate: bool = True):
    """latents -> action values (after the continuous activations) of a PWNet-like torch module."""

    def values_of(z: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            values, _ = model(torch.as_tensor(z))
            return (model.activate(values) if activate else values).numpy()

    return values_of


def similarity(d2: np.ndarray, eps: float) -> np.ndarray:
    return np.log((d2 + 1.0) / (d2 + eps))
