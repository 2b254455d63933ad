"""Compare a bundle's outputs with reference outputs, with tolerances that follow float32 error.

A similarity gets atol + rtol * |sim|, plus what float32 rounding of the head outputs does to it near its
prototype: there d^2 = |h - p|^2 is tiny, each component of h - p carries an absolute error of about
COMPONENT_ERROR * max|p|, and d(sim)/d(d^2) = 1/(d^2 + 1) - 1/(d^2 + eps) amplifies it by up to 1/eps.
An action value a' = sum_j W'_j sim_j can be small while its terms are large (a +1 and a -1 prototype cancel), so
its tolerance is the sum of its terms' tolerances, |W'| times each. A continuous action offset + scale * act(a')
inherits scale times that (every activation pwconvert offers has slope at most 1). A discrete action is compared
only where the best action value leads the next by more than twice its tolerance. Numpy only: `validate` runs
without torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Comparison:
    max_abs_diff: dict[str, float] = field(default_factory=dict)
    tolerance_used: float = 0.0
    """Largest |difference| / tolerance over all compared entries: below 1 passes."""
    action_mismatches: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.problems


COMPONENT_ERROR = 5e-6
"""Absolute float32 error of one component of h - p, relative to the prototype's largest component (floored at 1).

Set from benchmarks/bench_tolerances.py (results in benchmarks/tolerances.json), which measures the ONNX graph's
h - p against torch's on the examples' wrappers, with a margin for other CPUs' kernels and summation orders. The
error grows with |h|, so it is largest far from the prototypes, where this term is negligible beside atol + rtol |sim|."""


def similarity_tolerance(sims: np.ndarray, prototypes: np.ndarray, eps: float, rtol: float, atol: float) -> np.ndarray:
    """Per entry of `sims` (B, P): how far two float32 computations of the same similarity may drift apart."""
    sims = np.asarray(sims, np.float64)
    e = np.exp(np.minimum(sims, 50.0))
    d2 = np.maximum((1.0 - eps * e) / np.maximum(e - 1.0, 1e-300), 0.0)  # invert sim = log((d2 + 1) / (d2 + eps))
    size = prototypes.shape[1]
    delta = COMPONENT_ERROR * np.maximum(np.abs(prototypes).max(axis=1), 1.0)  # (P,)
    d2_error = 2.0 * np.sqrt(d2 * size) * delta + size * delta**2
    slope = 1.0 / (d2 + eps) - 1.0 / (d2 + 1.0)
    return atol + rtol * np.abs(sims) + d2_error * slope


def compare_outputs(
    got: dict[str, np.ndarray],
    expected: dict[str, np.ndarray],
    weights: np.ndarray,
    scale: np.ndarray | None,
    prototypes: np.ndarray,
    eps: float,
    rtol: float,
    atol: float,
) -> Comparison:
    """`weights` is W' (M, P); `scale` the continuous action scale (M,), None for discrete actions; `prototypes`
    the cached latent prototypes p (P, D) and `eps` the similarity's epsilon."""
    result = Comparison()
    sim_tolerance = similarity_tolerance(expected["similarities"], prototypes, eps, rtol, atol)
    tolerances = {
        "similarities": sim_tolerance,
        "action_values": atol + sim_tolerance @ np.abs(weights).T,
    }
    if scale is not None:
        tolerances["action"] = atol + scale * tolerances["action_values"]
    for name, tolerance in tolerances.items():
        gap = np.abs(got[name].astype(np.float64) - expected[name])
        result.max_abs_diff[name] = float(gap.max()) if gap.size else 0.0
        result.tolerance_used = max(result.tolerance_used, float(np.max(gap / tolerance)) if gap.size else 0.0)
        over = int(np.sum(np.any(gap > tolerance, axis=-1) if gap.ndim > 1 else gap > tolerance))
        if over:
            result.problems.append(f"{name} differ beyond tolerance on {over} states (max |difference| {result.max_abs_diff[name]:.3g})")
    if scale is None:
        values = expected["action_values"]
        ordered = np.sort(values, axis=1)
        margin = ordered[:, -1] - ordered[:, -2] if values.shape[1] > 1 else np.full(len(values), np.inf)
        decided = margin > 2 * tolerances["action_values"].max(axis=1)
        result.action_mismatches = int(np.sum((got["action"] != expected["action"]) & decided))
        if result.action_mismatches:
            result.problems.append(f"{result.action_mismatches} actions differ")
    if scale is not None:
        result.action_mismatches = int(np.sum(np.any(np.abs(got["action"] - expected["action"]) > tolerances["action"], axis=1)))
    return result
