"""Baselines and normalisation against numpy formulas and exact expectations.

gae and n_step_advantages are checked with the other return estimators in
test_returns.py (same numpy references, rlax cross-checks and properties).
"""

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax import InputError
from tests.conftest import tolerance
from tests.estimators import assert_input_error


def test_mean_baseline_is_the_masked_mean():
    rng = np.random.default_rng(0)
    returns = rng.normal(size=(6, 4)).astype(np.float32)
    mask = rng.random((6, 4)) < 0.6
    np.testing.assert_allclose(
        pgjax.mean_baseline(returns, mask=mask), returns[mask].mean(), rtol=1e-6
    )
    np.testing.assert_allclose(pgjax.mean_baseline(returns), returns.mean(), rtol=1e-6)
    assert pgjax.mean_baseline(returns, mask=np.zeros_like(mask)) == 0.0


def _numpy_optimal(scores, returns, mask):
    sq = (scores**2).reshape(len(returns), -1)[mask]
    g = returns[mask]
    scalar = (sq.sum(1) * g).sum() / sq.sum()
    per_component = (sq * g[:, None]).sum(0) / sq.sum(0)
    return scalar, per_component


def test_optimal_baseline_matches_the_numpy_formula():
    rng = np.random.default_rng(1)
    scores = rng.normal(size=(50, 3, 2))
    returns = rng.normal(size=50) + 2.0
    mask = rng.random(50) < 0.8
    scalar, per_component = _numpy_optimal(scores, returns, mask)
    with jax.enable_x64(True):
        got = pgjax.optimal_baseline(scores, returns, mask=mask)
        got_pc = pgjax.optimal_baseline(scores, returns, mask=mask, per_component=True)
    np.testing.assert_allclose(got, scalar, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(got_pc).reshape(-1), per_component, rtol=1e-12)


def test_optimal_baseline_takes_pytrees_and_sample_batch_shapes():
    rng = np.random.default_rng(2)
    w = rng.normal(size=(4, 5, 3)).astype(np.float32)
    b = rng.normal(size=(4, 5)).astype(np.float32)
    returns = rng.normal(size=(4, 5)).astype(np.float32)
    got = pgjax.optimal_baseline({"w": w, "b": b}, returns)
    flat = np.concatenate([w.reshape(20, 3), b.reshape(20, 1)], axis=1)
    scalar, per_component = _numpy_optimal(flat, returns.reshape(20), np.ones(20, bool))
    np.testing.assert_allclose(got, scalar, rtol=1e-5)
    got_pc = pgjax.optimal_baseline({"w": w, "b": b}, returns, per_component=True)
    assert got_pc["w"].shape == (3,) and got_pc["b"].shape == ()
    np.testing.assert_allclose(got_pc["w"], per_component[:3], rtol=1e-5)
    np.testing.assert_allclose(got_pc["b"], per_component[3], rtol=1e-5)


def test_optimal_baseline_with_zero_scores_is_zero_not_nan():
    assert pgjax.optimal_baseline(jnp.zeros((8, 3)), jnp.ones(8)) == 0.0
    pc = pgjax.optimal_baseline(jnp.zeros((8, 3)), jnp.ones(8), per_component=True)
    np.testing.assert_array_equal(pc, 0.0)


# A three-armed softmax bandit: every expectation is an exact finite sum over actions.
PROBS_LOGITS = np.array([0.3, -0.5, 1.2])
REWARDS = np.array([1.0, 4.0, -2.0])


def _softmax(x):
    e = np.exp(x - x.max())
    return e / e.sum()


def _bandit():
    pi = _softmax(PROBS_LOGITS)
    scores = np.eye(3) - pi  # ∇θ log π(a) for logits θ, row a
    return pi, scores


def _exact_gradient_moments(b):
    """E[g(R − b)] and tr Var[g(R − b)] for the bandit, by enumeration."""
    pi, scores = _bandit()
    terms = scores * (REWARDS - b)[:, None]
    mean = (pi[:, None] * terms).sum(0)
    second = (pi * (terms**2).sum(1)).sum()
    return mean, second - (mean**2).sum()


@pytest.mark.parametrize("b", [-3.0, 0.0, 0.7, 10.0])
def test_any_constant_baseline_leaves_the_expected_gradient_unchanged(b):
    pi, _ = _bandit()
    exact = pi * (REWARDS - pi @ REWARDS)  # ∇θ Σₐ π(a)R(a) for softmax logits
    mean, _ = _exact_gradient_moments(b)
    np.testing.assert_allclose(mean, exact, atol=1e-12)


def test_optimal_baseline_minimises_the_exact_variance():
    pi, scores = _bandit()
    # weight the three actions by π through repetition, to 0.001 resolution
    counts = np.round(pi * 1000).astype(int)
    samples = np.repeat(np.arange(3), counts)
    with jax.enable_x64(True):
        b_star = float(pgjax.optimal_baseline(scores[samples], REWARDS[samples]))
    grid = np.linspace(b_star - 2, b_star + 2, 401)
    variances = [_exact_gradient_moments(b)[1] for b in grid]
    empirical_pi = counts / counts.sum()
    exact_b = (empirical_pi * (scores**2).sum(1) * REWARDS).sum() / (
        empirical_pi * (scores**2).sum(1)
    ).sum()
    np.testing.assert_allclose(b_star, exact_b, rtol=1e-12)
    # on the rounded distribution the minimiser is b*; on the exact one it is within 0.01
    assert abs(grid[int(np.argmin(variances))] - b_star) <= 0.02
    assert _exact_gradient_moments(b_star)[1] < _exact_gradient_moments(pi @ REWARDS)[1]
    assert _exact_gradient_moments(b_star)[1] < _exact_gradient_moments(0.0)[1]


# ---------------------------------------------------------------- cross-fitted baselines
# Each leave-one-out function against a plain loop that literally deletes sample i (an
# episode: a batch column) and refits the batch formula on what is left.


def _numpy_refit_without_each(columns, refit):
    """[refit(every column but i) for each column i]; columns indexed by np.ndindex."""
    return np.array([refit([j for j in columns if j != i]) for i in columns])


def test_leave_one_out_mean_baseline_refits_without_each_column(float_dtype):
    rng = np.random.default_rng(10)
    returns = rng.normal(size=(7, 3, 4)).astype(float_dtype)
    mask = rng.random((7, 3, 4)) < 0.7
    mask[:, 1, 2] = False  # a column without a valid step: nothing of its own to leave out
    columns = list(np.ndindex(3, 4))

    def refit(kept):
        values = np.concatenate([returns[:, i, j][mask[:, i, j]] for i, j in kept])
        return values.astype(np.float64).mean() if values.size else 0.0

    expected = _numpy_refit_without_each(columns, refit).reshape(3, 4)
    got = pgjax.leave_one_out_mean_baseline(returns, mask=mask)
    assert got.shape == (3, 4) and got.dtype == float_dtype
    np.testing.assert_allclose(got, expected, **tolerance(float_dtype))
    # one column: no other column to fit on
    assert pgjax.leave_one_out_mean_baseline(returns[:, :1, 0], mask=mask[:, :1, 0])[0] == 0.0


def test_leave_one_out_optimal_baseline_refits_without_each_sample(float_dtype):
    rng = np.random.default_rng(11)
    scores = rng.normal(size=(12, 3, 2)).astype(float_dtype)
    returns = (rng.normal(size=12) - 4.0).astype(float_dtype)
    mask = rng.random(12) < 0.8
    samples = list(range(12))

    def refit(kept, component=None):
        sq = (scores[kept].astype(np.float64) ** 2).reshape(len(kept), -1)
        keep = mask[kept]
        g = returns[kept].astype(np.float64)
        if component is None:
            return (sq.sum(1) * g)[keep].sum() / sq.sum(1)[keep].sum()
        return (sq[:, component] * g)[keep].sum() / sq[keep, component].sum()

    got = pgjax.leave_one_out_optimal_baseline(scores, returns, mask=mask)
    np.testing.assert_allclose(
        got, _numpy_refit_without_each(samples, refit), **tolerance(float_dtype)
    )
    per_component = pgjax.leave_one_out_optimal_baseline(
        scores, returns, mask=mask, per_component=True
    )
    assert per_component.shape == scores.shape
    for k in range(6):
        expected = _numpy_refit_without_each(samples, lambda kept, k=k: refit(kept, k))
        np.testing.assert_allclose(
            np.asarray(per_component).reshape(12, 6)[:, k], expected, **tolerance(float_dtype)
        )
    # a pytree of scores is one parameter vector, as for optimal_baseline
    tree = pgjax.leave_one_out_optimal_baseline(
        {"a": scores[:, 0], "b": scores[:, 1:]}, returns, mask=mask
    )
    np.testing.assert_allclose(tree, got, **tolerance(float_dtype))


def _numpy_reward_to_go_terms(scores, returns, mask, weights):
    """Per column i: uᵢ·vᵢ and ‖vᵢ‖², uᵢ = Σₜ wₜGₜψₜ, vᵢ = Σₜ wₜψₜ, by explicit loops."""
    num_steps, num_columns = returns.shape
    dots, squares = np.zeros(num_columns), np.zeros(num_columns)
    for i in range(num_columns):
        u = np.zeros(scores.shape[-1])
        v = np.zeros(scores.shape[-1])
        for t in range(num_steps):
            if mask[t, i]:
                u += weights[t, i] * returns[t, i] * scores[t, i]
                v += weights[t, i] * scores[t, i]
        dots[i], squares[i] = u @ v, v @ v
    return dots, squares


def test_reward_to_go_optimal_baseline_and_its_leave_one_out_match_numpy_loops(float_dtype):
    rng = np.random.default_rng(12)
    scores = rng.normal(size=(9, 6, 3)).astype(float_dtype)
    returns = (rng.normal(size=(9, 6)) - 3.0).astype(float_dtype)
    mask = rng.random((9, 6)) < 0.75
    weights = (0.9 ** np.arange(9))[:, None] * np.ones((1, 6))
    weights = weights.astype(float_dtype)
    dots, squares = _numpy_reward_to_go_terms(scores.astype(np.float64), returns, mask, weights)
    got = pgjax.reward_to_go_optimal_baseline(scores, returns, mask=mask, weights=weights)
    np.testing.assert_allclose(got, dots.sum() / squares.sum(), **tolerance(float_dtype))
    columns = list(range(6))
    expected = _numpy_refit_without_each(
        columns, lambda kept: dots[kept].sum() / squares[kept].sum()
    )
    loo = pgjax.leave_one_out_reward_to_go_optimal_baseline(
        scores, returns, mask=mask, weights=weights
    )
    assert loo.shape == (6,)
    np.testing.assert_allclose(loo, expected, **tolerance(float_dtype))
    # without weights every wₜ is 1
    ones_dots, ones_squares = _numpy_reward_to_go_terms(
        scores.astype(np.float64), returns, mask, np.ones((9, 6))
    )
    np.testing.assert_allclose(
        pgjax.reward_to_go_optimal_baseline(scores, returns, mask=mask),
        ones_dots.sum() / ones_squares.sum(),
        **tolerance(float_dtype),
    )


def test_reward_to_go_baseline_is_not_the_per_step_optimal_baseline():
    # One episode of two steps, scores ψ = (1, 2) (one parameter), returns-to-go G = (3, 1):
    # u = Σ Gₜψₜ = 3 + 2 = 5, v = Σ ψₜ = 3, so b = uv / v² = 5/3; the per-step formula
    # Σ ψₜ²Gₜ / Σ ψₜ² = (3 + 4) / (1 + 4) = 7/5 drops the cross term ψ₀ψ₁(G₀ + G₁).
    scores = np.array([[[1.0]], [[2.0]]], np.float32)  # [T = 2, batch = 1, K = 1]
    returns = np.array([[3.0], [1.0]], np.float32)
    np.testing.assert_allclose(
        pgjax.reward_to_go_optimal_baseline(scores, returns), 5 / 3, rtol=1e-6
    )
    np.testing.assert_allclose(pgjax.optimal_baseline(scores, returns), 7 / 5, rtol=1e-6)


def test_leave_one_out_keeps_the_digits_when_one_sample_dominates():
    # Σ − own would give (1e4 + 1e-3) − 1e4 in float32: 0 or 0.00098, not 0.001. The
    # left-out sums are formed from the others alone, so the small sample's own fit
    # (its return, 2.5) survives exactly.
    scores = np.array([[1e2], [np.sqrt(1e-3)], [1e2]], np.float32) * [[1.0], [1.0], [0.0]]
    returns = np.array([-7.0, 2.5, 4.0], np.float32)
    got = pgjax.leave_one_out_optimal_baseline(scores, returns)
    np.testing.assert_allclose(got[0], 2.5, rtol=1e-6)
    np.testing.assert_allclose(got[2], (1e4 * -7.0 + 1e-3 * 2.5) / (1e4 + 1e-3), rtol=1e-6)
    assert np.isclose(got[1], -7.0, rtol=1e-6)


def test_leave_one_out_baselines_work_under_jit_and_vmap():
    rng = np.random.default_rng(13)
    scores = rng.normal(size=(3, 5, 4, 2)).astype(np.float32)
    returns = rng.normal(size=(3, 5, 4)).astype(np.float32)
    batched = jax.jit(jax.vmap(pgjax.leave_one_out_reward_to_go_optimal_baseline))(scores, returns)
    for i in range(3):
        np.testing.assert_allclose(
            batched[i],
            pgjax.leave_one_out_reward_to_go_optimal_baseline(scores[i], returns[i]),
            rtol=1e-5,
        )
    np.testing.assert_allclose(
        jax.jit(pgjax.leave_one_out_mean_baseline)(returns[0]),
        pgjax.leave_one_out_mean_baseline(returns[0]),
        rtol=1e-6,
    )


def test_normalize_advantages_over_valid_entries():
    rng = np.random.default_rng(3)
    adv = rng.normal(3.0, 2.0, size=(7, 5)).astype(np.float32)
    mask = rng.random((7, 5)) < 0.7
    got = np.asarray(pgjax.normalize_advantages(adv, mask=mask))
    valid = adv[mask]
    np.testing.assert_allclose(
        got[mask], (valid - valid.mean()) / (valid.std() + 1e-8), rtol=1e-5, atol=1e-6
    )
    np.testing.assert_array_equal(got[~mask], 0.0)


def test_normalize_constant_or_empty_batch_is_finite():
    np.testing.assert_array_equal(pgjax.normalize_advantages(jnp.full((4, 2), 7.0)), 0.0)
    out = pgjax.normalize_advantages(jnp.ones((4, 2)), mask=jnp.zeros((4, 2), bool))
    np.testing.assert_array_equal(out, 0.0)


def test_baselines_work_under_jit_and_vmap():
    rng = np.random.default_rng(4)
    returns = rng.normal(size=(3, 10)).astype(np.float32)
    scores = rng.normal(size=(3, 10, 4)).astype(np.float32)
    per_row = jax.jit(jax.vmap(pgjax.optimal_baseline))(scores, returns)
    for i in range(3):
        np.testing.assert_allclose(
            per_row[i], pgjax.optimal_baseline(scores[i], returns[i]), rtol=1e-6
        )
    np.testing.assert_allclose(
        jax.jit(pgjax.normalize_advantages)(returns),
        pgjax.normalize_advantages(returns),
        rtol=1e-6,
        atol=1e-7,
    )


@pytest.mark.parametrize(
    "call,message",
    [
        (lambda: pgjax.mean_baseline(np.ones(3, np.int32)), "returns"),
        (
            lambda: pgjax.mean_baseline(np.ones(3, np.float32), mask=np.ones(4, bool)),
            r"`mask` must have the shape of `returns` \(3,\), got \(4,\)$",
        ),
        (
            lambda: pgjax.optimal_baseline(np.ones((4, 2), np.float32), np.ones(5, np.float32)),
            "scores",
        ),
        (
            lambda: pgjax.optimal_baseline(np.ones((4, 2), np.int32), np.ones(4, np.float32)),
            "scores",
        ),
        (lambda: pgjax.optimal_baseline({}, np.ones(4, np.float32)), "scores"),
        (
            lambda: pgjax.normalize_advantages(
                np.ones((3, 2), np.float32), mask=np.ones((2, 3), bool)
            ),
            r"`mask` must have the shape of `advantages` \(3, 2\), got \(2, 3\)$",
        ),
        (lambda: pgjax.normalize_advantages(np.ones(3, np.int64)), "advantages"),
        (lambda: pgjax.leave_one_out_mean_baseline(np.ones((3, 2), np.int32)), "returns"),
        (
            lambda: pgjax.leave_one_out_mean_baseline(
                np.ones((3, 2), np.float32), mask=np.ones((3, 3), bool)
            ),
            r"`mask` must have the shape of `returns` \(3, 2\), got \(3, 3\)$",
        ),
        (
            lambda: pgjax.leave_one_out_optimal_baseline(
                np.ones((4, 2), np.float32), np.ones(5, np.float32)
            ),
            "scores",
        ),
        (
            lambda: pgjax.reward_to_go_optimal_baseline(
                np.ones((3, 4, 2), np.float32), np.ones((3, 5), np.float32)
            ),
            "scores",
        ),
        (
            lambda: pgjax.reward_to_go_optimal_baseline(
                np.ones((3, 4, 2), np.float32),
                np.ones((3, 4), np.float32),
                weights=np.ones((3, 5), np.float32),
            ),
            "weights",
        ),
        (
            lambda: pgjax.leave_one_out_reward_to_go_optimal_baseline(
                np.ones((3, 4, 2), np.float32), np.ones(3, np.int32)
            ),
            "returns",
        ),
        (lambda: pgjax.leave_one_out_reward_to_go_optimal_baseline({}, np.ones((3, 4))), "scores"),
    ],
)
def test_bad_input_names_the_argument(call, message):
    assert_input_error(call, InputError, message)


@pytest.mark.parametrize(
    "fn, arrays",
    [
        (pgjax.mean_baseline, (np.ones(4, np.float32),)),
        (pgjax.leave_one_out_mean_baseline, (np.ones((4, 2), np.float32),)),
        (pgjax.optimal_baseline, (np.ones((4, 2), np.float32), np.ones(4, np.float32))),
        (
            pgjax.leave_one_out_optimal_baseline,
            (np.ones((4, 2), np.float32), np.ones(4, np.float32)),
        ),
        (
            pgjax.reward_to_go_optimal_baseline,
            (np.ones((3, 4, 2), np.float32), np.ones((3, 4), np.float32)),
        ),
        (
            pgjax.leave_one_out_reward_to_go_optimal_baseline,
            (np.ones((3, 4, 2), np.float32), np.ones((3, 4), np.float32)),
        ),
        (pgjax.normalize_advantages, (np.ones((3, 4), np.float32),)),
    ],
)
def test_mask_and_options_are_keyword_only(fn, arrays):
    parameters = inspect.signature(fn).parameters
    positional = [
        name
        for name, p in parameters.items()
        if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)
    ]
    assert len(positional) == len(arrays) and "mask" not in positional
    assert parameters["mask"].kind is inspect.Parameter.KEYWORD_ONLY
    with pytest.raises(TypeError, match="positional"):
        fn(*arrays, np.ones(np.shape(arrays[-1]), bool))
