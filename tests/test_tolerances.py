"""pwconvert.pipeline.tolerances, the gate between the torch wrapper and its ONNX graph, on hand-built arrays.

Similarities are built in float64 from known squared distances d^2, so every tolerance can be checked against
the formula written out from d^2 directly, and perturbations of h - p of known size either stay inside it or not.
"""

from __future__ import annotations

import numpy as np
import pytest

from pwconvert.pipeline.tolerances import COMPONENT_ERROR, Comparison, compare_outputs, similarity_tolerance

EPS = 1e-5


def sim(d2: np.ndarray | float) -> np.ndarray:
    d2 = np.asarray(d2, np.float64)
    return np.log((d2 + 1.0) / (d2 + EPS))


def widening(d2: np.ndarray, size: int, delta: np.ndarray) -> np.ndarray:
    """The near-prototype term written from d^2 (no inversion of the similarity): error of d^2 times d(sim)/d(d^2)."""
    return (2.0 * np.sqrt(d2 * size) * delta + size * delta**2) * (1.0 / (d2 + EPS) - 1.0 / (d2 + 1.0))


def explained(out: dict[str, np.ndarray], weights: np.ndarray) -> dict[str, np.ndarray]:
    """`out` with the explanation outputs the graph computes from its similarities."""
    return {**out, "contributions": out["similarities"] * weights.sum(axis=0), "familiarity": out["similarities"].mean(axis=-1)}


def outputs(sims: np.ndarray, weights: np.ndarray) -> dict[str, np.ndarray]:
    values = sims @ weights.T
    return explained({"similarities": sims, "action_values": values, "action": np.argmax(values, axis=1)}, weights)


def test_similarity_tolerance_follows_the_formula_over_every_decade_of_d2() -> None:
    d2 = np.logspace(-12, 4, 33)[:, None] * np.ones((1, 2))  # (B, P)
    prototypes = np.array([[0.5, -0.25, 0.0, 0.1], [3.0, -7.0, 1.0, 0.0]])  # max|p| 0.5 (floored at 1) and 7
    delta = COMPONENT_ERROR * np.array([1.0, 7.0])
    got = similarity_tolerance(sim(d2), prototypes, EPS, rtol=1e-5, atol=1e-5)
    want = 1e-5 + 1e-5 * sim(d2) + widening(d2, 4, delta)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    # steep near the prototype: there the widening is most of the tolerance and grows as d^2 shrinks towards eps
    near, far = got[0, 1] - 1e-5 - 1e-5 * sim(1e-12), got[-1, 1] - 1e-5 - 1e-5 * sim(1e4)
    assert near > 1e3 * far


def test_at_the_prototype_only_the_squared_error_term_is_left() -> None:
    """d^2 = 0 (sim = log(1/eps)): 2 sqrt(d^2 D) delta vanishes, D delta^2 (1/eps - 1) stays."""
    prototypes = np.full((1, 8), 2.0)
    delta = COMPONENT_ERROR * 2.0
    got = similarity_tolerance(np.array([[np.log(1.0 / EPS)]]), prototypes, EPS, rtol=0.0, atol=0.0)
    np.testing.assert_allclose(got, [[8 * delta**2 * (1.0 / EPS - 1.0)]], rtol=1e-9)


def test_float32_rounding_above_the_maximum_and_absurd_similarities_stay_finite() -> None:
    """A float32 similarity may come out a hair above log(1/eps) (taken as d^2 = 0); far ones are 0 or below."""
    prototypes = np.zeros((1, 4))
    top = np.log(1.0 / EPS)
    sims = np.array([[top], [top + 1e-5], [60.0], [800.0], [0.0], [-1e-7], [1e-300]])  # exp(800) overflows
    got = similarity_tolerance(sims, prototypes, EPS, rtol=0.0, atol=1e-5)
    assert np.all(np.isfinite(got))
    at_prototype = 1e-5 + 4 * COMPONENT_ERROR**2 * (1.0 / EPS - 1.0)  # zeros: delta is COMPONENT_ERROR * 1
    np.testing.assert_allclose(got[:4, 0], at_prototype, rtol=1e-9)
    np.testing.assert_allclose(got[4:, 0], 1e-5, rtol=1e-9)  # infinitely far: nothing but atol


def test_the_error_allowed_scales_with_large_prototypes_and_is_floored_at_one() -> None:
    d2 = np.array([[1e-6]])
    small = similarity_tolerance(sim(d2), np.full((1, 4), 1e-3), EPS, 0.0, 0.0)
    unit = similarity_tolerance(sim(d2), np.full((1, 4), 1.0), EPS, 0.0, 0.0)
    large = similarity_tolerance(sim(d2), np.full((1, 4), 1e3), EPS, 0.0, 0.0)
    assert small[0, 0] == unit[0, 0]  # components below 1 are held to the error of 1
    np.testing.assert_allclose(large, widening(d2, 4, COMPONENT_ERROR * 1e3), rtol=1e-6)
    assert 1e2 < large[0, 0] / unit[0, 0] < 1e6  # between linear and quadratic in delta


@pytest.mark.parametrize("d2", [0.0, 1e-10, 1e-8, 1e-5, 1e-2])
@pytest.mark.parametrize(("factor", "passes"), [(0.99, True), (1.01, False)])
def test_a_float32_sized_error_of_h_minus_p_passes_and_a_larger_one_fails(d2: float, factor: float, passes: bool) -> None:
    """h - p with equal-sized components, each moved away from p by factor * delta: the largest change of d^2 the
    tolerance assumes is reached exactly at factor 1, so just inside passes and just outside fails (rtol = atol = 0)."""
    size = 16
    p = np.zeros((2, size))
    p[0, :] = np.linspace(-3.0, 3.0, size)  # max|p| 3: delta 3 COMPONENT_ERROR
    p[1, 0] = 0.5
    delta = COMPONENT_ERROR * 3.0
    signs = np.where(np.arange(size) % 3 == 0, -1.0, 1.0)
    u = signs * np.sqrt(d2 / size)  # h - p: |u|^2 = d2
    error = factor * delta * signs  # every component off by factor * delta, each away from p
    near = np.array([np.sum(u**2), 1.0])  # prototype 1 far away and untouched
    moved = np.array([np.sum((u + error) ** 2), 1.0])
    np.testing.assert_allclose(near[0], d2, rtol=1e-12, atol=0)
    weights = np.eye(2)
    expected, got = outputs(sim(near)[None], weights), outputs(sim(moved)[None], weights)
    result = compare_outputs(got, expected, weights, None, p, EPS, rtol=0.0, atol=1e-12)
    assert result.passed is passes, result.problems
    assert (result.tolerance_used < 1.0) is passes
    assert result.tolerance_used == pytest.approx(factor, rel=0.02)  # the tolerance is tight, not merely large enough
    if not passes:
        assert result.problems[0].startswith("similarities differ beyond tolerance on 1 states")


@pytest.mark.parametrize(("factor", "passes"), [(0.99, True), (1.01, False)])
def test_cancelling_prototypes_give_an_action_value_the_sum_of_their_tolerances(factor: float, passes: bool) -> None:
    """a' = sim_0 - sim_1 is 0 while both terms are ~11.5: its tolerance is atol + tol_0 + tol_1, not rtol * |a'|."""
    p = np.zeros((2, 4))
    sims = sim(np.array([[1e-9, 1e-9]]))
    weights = np.array([[1.0, -1.0], [0.0, 0.0]])
    expected = outputs(sims, weights)
    tol = similarity_tolerance(sims, p, EPS, 1e-5, 1e-5)
    allowed = 1e-5 + tol.sum()
    assert expected["action_values"][0, 0] == 0.0 and allowed > 2e-4
    got = {k: v.copy() for k, v in expected.items()}
    got["action_values"][0, 0] += factor * allowed  # the similarities themselves agree
    result = compare_outputs(got, expected, weights, None, p, EPS, 1e-5, 1e-5)
    assert result.passed is passes
    assert result.tolerance_used == pytest.approx(factor, rel=1e-9)
    assert result.max_abs_diff["action_values"] == pytest.approx(factor * allowed, rel=1e-9)
    assert result.max_abs_diff["similarities"] == 0.0


def test_a_discrete_action_counts_only_where_the_decision_is_clear() -> None:
    p = np.zeros((3, 4))
    weights = np.eye(3)
    sims = sim(np.array([[1e-2, 1.0, 2.0], [1.0, 1.0 + 1e-9, 3.0]]))  # row 0: a clear lead; row 1: a near tie
    expected = outputs(sims, weights)
    assert list(expected["action"]) == [0, 0]
    tie = {**expected, "action": np.array([0, 1])}  # the tie broken the other way: float32 may do that
    assert compare_outputs(tie, expected, weights, None, p, EPS, 1e-5, 1e-5).passed
    flipped = {**expected, "action": np.array([2, 0])}
    result = compare_outputs(flipped, expected, weights, None, p, EPS, 1e-5, 1e-5)
    assert not result.passed and result.action_mismatches == 1 and result.problems == ["1 actions differ"]
    single = compare_outputs(outputs(sims[:, :1], np.eye(1)) | {"action": np.array([1, 0])}, outputs(sims[:, :1], np.eye(1)),
                             np.eye(1), None, p[:1], EPS, 1e-5, 1e-5)
    assert single.action_mismatches == 1  # one action: always decided


@pytest.mark.parametrize(("factor", "passes"), [(0.99, True), (1.01, False)])
def test_continuous_actions_inherit_scale_times_the_value_tolerance(factor: float, passes: bool) -> None:
    p = np.zeros((2, 4))
    weights = np.array([[1.0, -1.0]])
    sims = sim(np.array([[0.5, 2.0]]))
    scale = np.array([2.0])
    expected = {"similarities": sims, "action_values": sims @ weights.T}
    expected["action"] = np.tanh(expected["action_values"]) * scale
    expected = explained(expected, weights)
    allowed = 1e-5 + scale * (1e-5 + similarity_tolerance(sims, p, EPS, 1e-5, 1e-5) @ np.abs(weights).T)
    got = {k: v.copy() for k, v in expected.items()}
    got["action"] = got["action"] + factor * allowed
    result = compare_outputs(got, expected, weights, scale, p, EPS, 1e-5, 1e-5)
    assert result.passed is passes
    assert result.action_mismatches == (0 if passes else 1)
    assert result.tolerance_used == pytest.approx(factor, rel=1e-9)
    if not passes:
        assert result.problems[0].startswith("action differ beyond tolerance on 1 states")


def test_identical_zero_and_empty_outputs_pass_with_nothing_used() -> None:
    p = np.zeros((2, 4))
    weights = np.eye(2)
    zeros = explained({"similarities": np.zeros((3, 2)), "action_values": np.zeros((3, 2)), "action": np.zeros(3, np.int64)}, weights)
    result = compare_outputs(zeros, zeros, weights, None, p, EPS, 1e-5, 1e-5)
    assert result.passed and result.tolerance_used == 0.0
    assert result.max_abs_diff == {"similarities": 0.0, "action_values": 0.0, "contributions": 0.0, "familiarity": 0.0}
    empty = explained({"similarities": np.zeros((0, 2)), "action_values": np.zeros((0, 2)), "action": np.zeros(0, np.int64)}, weights)
    result = compare_outputs(empty, empty, weights, None, p, EPS, 1e-5, 1e-5)
    assert result.passed and result.tolerance_used == 0.0 and result.action_mismatches == 0


def test_a_float32_copy_of_large_similarities_is_within_tolerance_and_a_real_difference_is_not() -> None:
    """Far from the prototypes only atol + rtol |sim| is left: float32 storage of the values passes, 1e-3 does not."""
    rng = np.random.default_rng(0)
    p = rng.normal(0, 50.0, (3, 8))  # large prototypes widen only the near-prototype term
    weights = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    expected = outputs(sim(rng.uniform(0.5, 100.0, (64, 3))), weights)
    as_float32 = {k: v.astype(np.float32) for k, v in expected.items()}
    assert compare_outputs(as_float32, expected, weights, None, p, EPS, 1e-5, 1e-5).passed
    off = {k: v.copy() for k, v in expected.items()}
    off["similarities"][5, 1] += 1e-3
    result = compare_outputs(off, expected, weights, None, p, EPS, 1e-5, 1e-5)
    assert not result.passed and result.tolerance_used > 10
    assert isinstance(result, Comparison) and "similarities differ beyond tolerance on 1 states" in result.problems[0]


@pytest.mark.parametrize("name", ["contributions", "familiarity"])
@pytest.mark.parametrize(("factor", "passes"), [(0.99, True), (1.01, False)])
def test_the_explanation_outputs_get_their_similarities_tolerance(name: str, factor: float, passes: bool) -> None:
    p = np.zeros((2, 4))
    weights = np.array([[-3.0, 0.0], [0.0, 1.0]])
    sims = sim(np.array([[0.5, 2.0]]))
    expected = outputs(sims, weights)
    per_sim = similarity_tolerance(sims, p, EPS, 1e-5, 1e-5)
    allowed = 1e-5 + (per_sim * np.abs(weights).sum(axis=0) if name == "contributions" else per_sim.mean(axis=-1))
    got = {k: v.copy() for k, v in expected.items()}
    got[name] = got[name] - factor * allowed  # only this output is off
    result = compare_outputs(got, expected, weights, None, p, EPS, 1e-5, 1e-5)
    assert result.passed is passes
    assert result.tolerance_used == pytest.approx(factor, rel=1e-9)
    if not passes:
        assert result.problems == [f"{name} differ beyond tolerance on 1 states (max |difference| {result.max_abs_diff[name]:.3g})"]
