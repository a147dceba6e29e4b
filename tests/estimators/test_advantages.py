"""Baselines and normalisation against numpy formulas and exact expectations.

gae and n_step_advantages are checked with the other return estimators in
test_returns.py (same numpy references, rlax cross-checks and properties).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax


def test_mean_baseline_is_the_masked_mean():
    rng = np.random.default_rng(0)
    returns = rng.normal(size=(6, 4)).astype(np.float32)
    mask = rng.random((6, 4)) < 0.6
    np.testing.assert_allclose(pgjax.mean_baseline(returns, mask), returns[mask].mean(), rtol=1e-6)
    np.testing.assert_allclose(pgjax.mean_baseline(returns), returns.mean(), rtol=1e-6)
    assert pgjax.mean_baseline(returns, np.zeros_like(mask)) == 0.0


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
        got = pgjax.optimal_baseline(scores, returns, mask)
        got_pc = pgjax.optimal_baseline(scores, returns, mask, per_component=True)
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


def test_normalize_advantages_over_valid_entries():
    rng = np.random.default_rng(3)
    adv = rng.normal(3.0, 2.0, size=(7, 5)).astype(np.float32)
    mask = rng.random((7, 5)) < 0.7
    got = np.asarray(pgjax.normalize_advantages(adv, mask))
    valid = adv[mask]
    np.testing.assert_allclose(got[mask], (valid - valid.mean()) / (valid.std() + 1e-8),
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(got[~mask], 0.0)


def test_normalize_constant_or_empty_batch_is_finite():
    np.testing.assert_array_equal(pgjax.normalize_advantages(jnp.full((4, 2), 7.0)), 0.0)
    out = pgjax.normalize_advantages(jnp.ones((4, 2)), jnp.zeros((4, 2), bool))
    np.testing.assert_array_equal(out, 0.0)


def test_baselines_work_under_jit_and_vmap():
    rng = np.random.default_rng(4)
    returns = rng.normal(size=(3, 10)).astype(np.float32)
    scores = rng.normal(size=(3, 10, 4)).astype(np.float32)
    per_row = jax.jit(jax.vmap(pgjax.optimal_baseline))(scores, returns)
    for i in range(3):
        np.testing.assert_allclose(per_row[i], pgjax.optimal_baseline(scores[i], returns[i]),
                                   rtol=1e-6)
    np.testing.assert_allclose(jax.jit(pgjax.normalize_advantages)(returns),
                               pgjax.normalize_advantages(returns), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize(
    "call,message",
    [
        (lambda: pgjax.mean_baseline(np.ones(3, np.int32)), "returns"),
        (lambda: pgjax.mean_baseline(np.ones(3, np.float32), np.ones(4, bool)), "mask"),
        (lambda: pgjax.optimal_baseline(np.ones((4, 2), np.float32), np.ones(5, np.float32)),
         "scores"),
        (lambda: pgjax.optimal_baseline(np.ones((4, 2), np.int32), np.ones(4, np.float32)),
         "scores"),
        (lambda: pgjax.optimal_baseline({}, np.ones(4, np.float32)), "scores"),
        (lambda: pgjax.normalize_advantages(np.ones((3, 2), np.float32), np.ones((2, 3))),
         "mask"),
        (lambda: pgjax.normalize_advantages(np.ones(3, np.int64)), "advantages"),
    ],
)
def test_bad_input_names_the_argument(call, message):
    with pytest.raises((TypeError, ValueError, AssertionError), match=message):
        call()
