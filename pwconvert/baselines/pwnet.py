"""PW-Net itself (the manifest's prototypes) and its sensitivity check: the same with prototypes drawn at random."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pwconvert.baselines.common import Setting, torch_values
from pwconvert.manifest import Manifest, StateChoice
from pwconvert.pipeline.collect import Policy
from pwconvert.pipeline.select import select_prototypes
from pwconvert.pipeline.train import train_pwnet


def _train(setting: Setting, manifest: Manifest, seed: int) -> Policy:
    chosen = select_prototypes(manifest, setting.data, setting.splits.train, setting.actions.space, setting.observation, setting.black_box.q_values)
    prototype_latents = setting.black_box.latents(np.stack([p.state for p in chosen]))
    activations = () if setting.actions.space.discrete else tuple(a.activation or "identity" for a in manifest.actions)
    config = replace(manifest.training, seed=seed)
    trained = train_pwnet(prototype_latents, setting.weights, activations, setting.latents, setting.targets, setting.splits, config, setting.actions,
                          agent_values=setting.agent_values)
    return setting.latent_policy(torch_values(trained.model))


def train_pwnet_method(setting: Setting, seed: int) -> Policy:
    """PW-Net with the manifest's human-chosen prototypes, trained with `seed`."""
    return _train(setting, setting.manifest, seed)


def train_random_prototypes(setting: Setting, seed: int) -> Policy:
    """PW-Net with every prototype drawn at random from the training data (the paper's section 5.2)."""
    manifest = setting.manifest
    randomised = tuple(
        replace(action, prototypes=tuple(replace(p, state=StateChoice(kind="select", selector="random")) for p in action.prototypes)) for action in manifest.actions
    )
    return _train(setting, replace(manifest, actions=randomised, training=replace(manifest.training, seed=seed)), seed)
