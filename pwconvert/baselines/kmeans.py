"""k-means prototypes in the latent space z, as the paper sets them up.

Discrete actions: per action, one cluster (its mean) of the latents where the black box chose that action, mapped
onto the nearest training latent; the action is the one whose prototype is most similar (W' the identity, nothing
learned). Continuous actions: as many clusters of all training latents as the manifest has prototypes, each mapped
onto the nearest training latent; a last linear layer from the similarities to the actions is learned (least
squares, no activation after it).
"""

from __future__ import annotations

import numpy as np

from pwconvert.baselines.common import Setting, similarity
from pwconvert.pipeline.collect import Policy

_CHUNK = 65536


def _squared_distances(z: np.ndarray, centres: np.ndarray) -> np.ndarray:
    return (z**2).sum(1)[:, None] - 2 * z @ centres.T + (centres**2).sum(1)[None, :]


def nearest_rows(latents: np.ndarray, rows: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """For each centre, the row (of `rows`) whose latent is nearest."""
    best, found = np.full(len(centres), np.inf), np.zeros(len(centres), np.int64)
    for start in range(0, len(rows), _CHUNK):
        chunk = rows[start : start + _CHUNK]
        d2 = _squared_distances(latents[chunk].astype(np.float64), centres)
        index = d2.argmin(axis=0)
        value = d2[index, np.arange(len(centres))]
        better = value < best
        best[better], found[better] = value[better], chunk[index[better]]
    return found


def train_kmeans(setting: Setting, seed: int) -> Policy:
    prototypes, weights, bias = fit_kmeans(setting, seed)
    eps = setting.manifest.training.eps

    def values_of(z: np.ndarray) -> np.ndarray:  # continuous: the learned linear layer's output is the action itself
        return similarity(_squared_distances(z.astype(np.float64), prototypes), eps) @ weights.T + bias

    return setting.latent_policy(values_of)


def fit_kmeans(setting: Setting, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(prototype latents (P, L), weights (M, P), bias (M,)) of the k-means model."""
    z, train = setting.latents, setting.splits.train
    space = setting.actions.space
    if space.discrete:
        labels = setting.targets[train]
        present = [a for a in range(space.size) if np.any(labels == a)]
        centres = np.stack([z[train][labels == a].mean(axis=0) for a in present]).astype(np.float64)
        prototypes = z[nearest_rows(z, train, centres)].astype(np.float64)
        weights = np.zeros((space.size, len(present)))
        weights[present, np.arange(len(present))] = 1.0
        return prototypes, weights, np.zeros(space.size)
    from sklearn.cluster import KMeans

    count = setting.weights.shape[1]
    clusters = KMeans(n_clusters=count, n_init=3, random_state=seed).fit(z[train])
    prototypes = z[nearest_rows(z, train, clusters.cluster_centers_.astype(np.float64))].astype(np.float64)
    sims = similarity(_squared_distances(z[train].astype(np.float64), prototypes), setting.manifest.training.eps)
    design = np.concatenate([sims, np.ones((len(sims), 1))], axis=1)
    solution, *_ = np.linalg.lstsq(design, setting.targets[train].astype(np.float64), rcond=None)  # (P + 1, M)
    return prototypes, solution[:-1].T, solution[-1]
