"""Compare a bundle's outputs with reference outputs, with tolerances that follow float32 error.

A similarity gets atol + rtol * |sim|, plus what float32 rounding of the head outputs does to it near its
prototype: there d^2 = |h - p|^2 is tiny, each component of h - p carries an absolute error of about
COMPONENT_ERROR * max|p|, and d(sim)/d(d^2) = 1/(d^2 + 1) - 1/(d^2 + eps) amplifies it by up to 1/eps.
An action value a' = sum_j W'_j sim_j can be small while its terms are large (a +1 and a -1 prototype cancel), so
its tolerance is the sum of its terms' tolerances, |W'| times each; a contribution W' sim gets |W'| times its
similarity's, the familiarity (mean similarity) the mean of the similarities'. A continuous action offset + scale * act(a')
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


def output_tolerances(
    expected: dict[str, np.ndarray], weights: np.ndarray, scale: np.ndarray | None, prototypes: np.ndarray, eps: float, rtol: float, atol: float
) -> dict[str, np.ndarray]:
    """Per entry of each output: how far another float32 computation may lie from `expected`.

    `weights` is W' (M, P); `scale` the continuous action scale (M,), None for discrete actions; `prototypes` the
    cached latent prototypes p (P, D) and `eps` the similarity's epsilon. A discrete action's tolerance is 0 where
    the best action value leads the next by more than twice its tolerance and +inf at the near ties left uncompared.
    """
    sim_tolerance = similarity_tolerance(expected["similarities"], prototypes, eps, rtol, atol)
    tolerances = {
        "similarities": sim_tolerance,
        "action_values": atol + sim_tolerance @ np.abs(weights).T,
        "contributions": atol + sim_tolerance * np.abs(weights).sum(axis=0),
        "familiarity": atol + sim_tolerance.mean(axis=-1),
    }
    if scale is not None:
        tolerances["action"] = atol + scale * tolerances["action_values"]
    else:
        values = expected["action_values"]
        ordered = np.sort(values, axis=1)
        margin = ordered[:, -1] - ordered[:, -2] if values.shape[1] > 1 else np.full(len(values), np.inf)
        tolerances["action"] = np.where(margin > 2 * tolerances["action_values"].max(axis=1), 0.0, np.inf)
    return tolerances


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
    """`got` against `expected` within output_tolerances (same arguments)."""
    result = Comparison()
    tolerances = output_tolerances(expected, weights, scale, prototypes, eps, rtol, atol)
    for name, tolerance in tolerances.items():
        gap = np.abs(got[name].astype(np.float64) - expected[name])
        over = gap > tolerance
        if name == "action":
            result.action_mismatches = int(np.sum(np.any(over, axis=1) if over.ndim > 1 else over))
            if scale is None:
                if result.action_mismatches:
                    result.problems.append(f"{result.action_mismatches} actions differ")
                continue
        result.max_abs_diff[name] = float(gap.max()) if gap.size else 0.0
        result.tolerance_used = max(result.tolerance_used, float(np.max(gap / tolerance)) if gap.size else 0.0)
        states = int(np.sum(np.any(over, axis=-1) if over.ndim > 1 else over))
        if states:
            result.problems.append(f"{name} differ beyond tolerance on {states} states (max |difference| {result.max_abs_diff[name]:.3g})")
    return result
