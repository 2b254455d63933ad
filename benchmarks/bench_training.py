"""Training: pwconvert's batched heads against the paper-style loop trainer, on the LunarLander example's latents.

Same cached latents, same split, same epochs (as many as pwconvert's default stopping rule ran), same seed. Also: achieved GFLOP/s against the machine's matmul
throughput, and seconds per epoch as the number of prototypes (4, 16, 64) and of latents (10k, 100k, 1M) grows.
"""

from __future__ import annotations

import numpy as np
from common import example_data, matmul_gflops
from reference_trainer import accuracy, train_reference

REFERENCE_STEPS_FOR_SCALING = 60  # the loop trainer is timed on this many steps and extrapolated to an epoch


def _flops_per_sample(latent: int, count: int, size: int) -> float:
    """Forward-pass multiply-adds x2 of all heads on one latent; a training step costs about 3 forward passes."""
    return 2.0 * count * (latent * size + size * size) + 10.0 * count * size


def _ours(data, config, train_rows=None, test_rows=None):
    from pwconvert.pipeline.train import Splits, train_pwnet

    splits = data.splits if train_rows is None else Splits(train_rows, np.zeros(0, np.int64), test_rows, "episode")
    return train_pwnet(data.prototype_latents, data.weights, (), data.latents, data.targets, splits, config, data.actions, agent_values=data.agent_values)


def _resampled(data, rows: int, count: int, seed: int = 0):
    """`rows` latents drawn (with a little noise) from the example's, and `count` prototypes over its actions."""
    from dataclasses import replace

    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(data.latents), rows)
    latents = (data.latents[picks] + rng.normal(0, 0.01, (rows, data.latents.shape[1]))).astype(np.float32)
    actions = data.weights.shape[0]
    prototype_latents = latents[rng.integers(0, rows, count)]
    weights = np.zeros((actions, count), np.float32)
    weights[np.arange(count) % actions, np.arange(count)] = 1.0
    values = None if data.agent_values is None else data.agent_values[picks]
    return replace(data, latents=latents, targets=data.targets[picks], prototype_latents=prototype_latents, weights=weights, agent_values=values)


def run() -> dict:
    from dataclasses import replace

    data = example_data("lunarlander", "agent.zip")
    config = data.manifest.training
    test = data.splits.test
    ours = _ours(data, config)
    ours_epoch = float(np.median([e["seconds"] for e in ours.history]))
    epochs = len(ours.history)  # as many epochs as the default stopping rule ran
    ref_model, ref_epoch = train_reference(data.prototype_latents, data.weights, data.latents, data.targets, data.splits.train, epochs, config.seed, size=config.prototype_size)
    ref_accuracy = accuracy(ref_model, data.latents[test], data.targets[test])
    small_batch = _ours(data, replace(config, batch_size=32, epochs=epochs))
    latent, count, size = data.latents.shape[1], data.weights.shape[1], config.prototype_size
    achieved = 3 * _flops_per_sample(latent, count, size) * len(data.splits.train) / ours_epoch / 1e9
    roof = matmul_gflops()
    result = {
        "data": {"states": int(len(data.latents)), "train": int(len(data.splits.train)), "test": int(len(test)), "latent": latent, "prototypes": count, "prototype_size": size, "epochs": epochs},
        "reference": {"batch_size": 32, "seconds_per_epoch": ref_epoch, "test_accuracy": ref_accuracy},
        "pwconvert": {"batch_size": config.batch_size, "seconds_per_epoch": ours_epoch, "test_accuracy": ours.fidelity["test"], "best_epoch": ours.best_epoch},
        "pwconvert_batch_32": {"seconds_per_epoch": float(np.median([e["seconds"] for e in small_batch.history])), "test_accuracy": small_batch.fidelity["test"]},
        "speedup": ref_epoch / ours_epoch,
        "gflops": {"achieved": achieved, "matmul_1024": roof, "fraction": achieved / roof},
        "scaling": [],
    }
    few_epochs = replace(config, epochs=3, validation=0.0)
    for rows, count in ((10_000, 4), (10_000, 16), (10_000, 64), (100_000, 4), (1_000_000, 4)):
        sample = _resampled(data, rows, count)
        train_rows, test_rows = np.arange(rows - min(1000, rows // 10)), np.arange(rows - min(1000, rows // 10), rows)
        timed = _ours(sample, few_epochs, train_rows, test_rows)
        _, ref_seconds = train_reference(sample.prototype_latents, sample.weights, sample.latents, sample.targets, train_rows, 1, 0, size=size, max_steps=REFERENCE_STEPS_FOR_SCALING)
        ours_seconds = float(np.median([e["seconds"] for e in timed.history]))
        result["scaling"].append({"latents": rows, "prototypes": count, "pwconvert_seconds_per_epoch": ours_seconds, "reference_seconds_per_epoch_extrapolated": ref_seconds, "speedup": ref_seconds / ours_seconds})
    return result


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=2))
