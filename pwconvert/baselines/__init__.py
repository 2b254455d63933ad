"""The paper's alternatives to PW-Net, trained on the same data and scored on the same episodes.

Each method turns a `Setting` (the black box, its collected data, the manifest) and a seed into a `Policy` that
maps observations to actions. `METHODS` names them as `pwconvert compare --methods` does.
"""

from __future__ import annotations

from collections.abc import Callable

from pwconvert.baselines.common import Setting
from pwconvert.baselines.kmeans import train_kmeans
from pwconvert.baselines.pwnet import train_pwnet_method, train_random_prototypes
from pwconvert.baselines.pwnet_star import train_pwnet_star
from pwconvert.baselines.viper import train_viper
from pwconvert.pipeline.collect import Policy

METHODS: dict[str, tuple[str, Callable[[Setting, int], Policy]]] = {
    "pwnet": ("PW-Net", train_pwnet_method),
    "pwnet-star": ("PW-Net*", train_pwnet_star),
    "kmeans": ("k-means", train_kmeans),
    "viper": ("VIPER", train_viper),
    "random-prototypes": ("PW-Net, random prototypes", train_random_prototypes),
}

__all__ = ["METHODS", "Setting"]
