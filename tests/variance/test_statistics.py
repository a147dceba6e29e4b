"""pgjax.variance's statistics on synthetic Gaussian "estimators" with known moments.

estimate(key, θ, n) = μ + L z / √n with z ∼ N(0, I): mean μ, covariance Σ = LLᵀ/n. Each
statistic is checked against its closed form (or, for the cosines, a numpy Monte Carlo
of 10⁶ draws) within a few of the standard errors the tool itself reports.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pgjax import variance

MU = np.array([1.0, -0.5, 0.25, 2.0], np.float32)
L = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.5, 0.8, 0.0, 0.0], [0.0, -0.3, 0.6, 0.0], [0.2, 0.0, 0.4, 1.5]],
    np.float32,
)
REPEATS = 4000
Z = 5.0


def gaussian_estimator(key, params, n):
    del params
    z = jax.random.normal(key, (4,))
    return {"g": jnp.asarray(MU) + jnp.asarray(L) @ z / np.sqrt(n)}


PARAMS = {"g": jnp.zeros(4)}


@functools.cache
def report():
    reference = {"g": jnp.asarray(MU)}
    return variance.compare(
        {"gauss": gaussian_estimator},
        PARAMS,
        num_samples=[1, 4],
        repeats=REPEATS,
        key=jax.random.key(0),
        reference=reference,
    )


def sigma(n):
    return L @ L.T / n


def test_mean_variance_and_trace_match_the_known_moments():
    r = report()["gauss"]
    for i, n in enumerate((1, 4)):
        assert np.all(np.abs(r["mean"][i] - MU) <= Z * r["mean_se"][i])
        assert np.all(np.abs(r["variance"][i] - np.diag(sigma(n))) <= Z * r["variance_se"][i])
        assert abs(r["trace"][i] - np.trace(sigma(n))) <= Z * r["trace_se"][i]


def test_trace_standard_error_matches_its_gaussian_closed_form():
    # Var ‖g − μ‖² = 2 tr(Σ²) for a Gaussian: SE = √(2 tr Σ² / R)
    r = report()["gauss"]
    expected = np.sqrt(2 * np.trace(sigma(1) @ sigma(1)) / REPEATS)
    np.testing.assert_allclose(r["trace_se"][0], expected, rtol=0.15)


def test_variance_falls_as_one_over_n_over_the_curve():
    r = report()["gauss"]
    np.testing.assert_array_equal(r["num_samples"], [1, 4])
    ratio = r["trace"][0] / r["trace"][1]
    assert abs(ratio - 4) <= Z * 4 * np.hypot(
        r["trace_se"][0] / r["trace"][0], r["trace_se"][1] / r["trace"][1]
    )


def test_bias_is_zero_for_the_true_mean_and_the_shift_otherwise():
    unbiased = report()["gauss"]
    assert np.all(np.abs(unbiased["bias"]) <= Z * unbiased["bias_se"])
    shift = np.array([0.3, 0.0, -0.4, 0.0], np.float32)
    shifted = variance.compare(
        {"gauss": gaussian_estimator},
        PARAMS,
        num_samples=4,
        repeats=REPEATS,
        key=jax.random.key(0),
        reference={"g": jnp.asarray(MU + shift)},
    )["gauss"]
    assert abs(shifted["bias_norm"][0] - np.linalg.norm(shift)) <= Z * shifted["bias_norm_se"][0]
    # mse = ‖bias‖² + trace (up to R/(R−1))
    np.testing.assert_allclose(
        shifted["mse"][0],
        np.linalg.norm(shift) ** 2 + np.trace(sigma(4)),
        rtol=Z * shifted["mse_se"][0] / shifted["mse"][0],
    )


def test_snr_matches_its_definition():
    r = report()["gauss"]
    for i, n in enumerate((1, 4)):
        expected = np.linalg.norm(MU) / np.sqrt(np.trace(sigma(n)))
        assert abs(r["snr"][i] - expected) <= Z * r["snr_se"][i]


@pytest.mark.parametrize("index, n", [(0, 1), (1, 4)])
def test_cosines_match_a_large_monte_carlo(index, n):
    rng = np.random.default_rng(1)
    draws = MU + rng.normal(size=(1_000_000, 4)) @ L.T / np.sqrt(n)
    units = draws / np.linalg.norm(draws, axis=1, keepdims=True)
    to_reference = np.mean(units @ (MU / np.linalg.norm(MU)))
    between = np.sum(np.mean(units, axis=0) ** 2)  # E[u]·E[u'] for independent pairs
    r = report()["gauss"]
    assert abs(r["cosine"][index] - to_reference) <= Z * r["cosine_se"][index]
    assert abs(r["cosine_between"][index] - between) <= Z * r["cosine_between_se"][index]


def test_without_a_reference_only_reference_free_figures_are_given():
    r = variance.compare(
        {"gauss": gaussian_estimator}, PARAMS, num_samples=2, repeats=50, key=jax.random.key(0)
    )["gauss"]
    assert "bias" not in r and "cosine" not in r
    assert {"mean", "trace", "snr", "cosine_between", "trace_se"} <= set(r)


def test_large_sample_reference_is_the_mean_with_its_error():
    mean, se = variance.large_sample_reference(
        gaussian_estimator, PARAMS, num_samples=100, repeats=1000, key=jax.random.key(3)
    )
    assert np.all(np.abs(np.asarray(mean) - MU) <= Z * np.asarray(se))
    np.testing.assert_allclose(se, np.sqrt(np.diag(sigma(100)) / 1000), rtol=0.15)


# ------------------------------------------------------------ at any number of repeats
# R = 10⁵ > 46 341, where R(R − 1) no longer fits an int32 (it raised OverflowError). Each
# figure against numpy in float64 on the same repeats; three components keep it cheap.
MANY = 100_000


def _numpy_cosine_between(estimates):
    """Mean over ordered pairs r ≠ r′ of cos(gᵣ, gᵣ′), as (‖Σ uᵣ‖² − Σ ‖uᵣ‖²) / (R(R − 1))."""
    g = np.asarray(estimates, np.float64)
    units = g / np.linalg.norm(g, axis=1, keepdims=True)
    summed = units.sum(axis=0)
    r = len(g)
    return (summed @ summed - np.sum(units * units)) / (r * (r - 1.0))


def _three_component_estimator(key, params, n):
    del n
    z = jax.random.normal(key, (3,), params["g"].dtype)
    return {"g": params["g"] + jnp.array([1.0, 0.5, -2.0], params["g"].dtype) * z}


def _check_against_numpy(stats, estimates, rtol):
    g = np.asarray(estimates, np.float64)
    np.testing.assert_allclose(stats["cosine_between"], _numpy_cosine_between(g), rtol=rtol)
    np.testing.assert_allclose(stats["variance"], np.var(g, axis=0, ddof=1), rtol=rtol)
    np.testing.assert_allclose(stats["trace"], np.var(g, axis=0, ddof=1).sum(), rtol=rtol)
    np.testing.assert_allclose(
        stats["mean_se"], np.std(g, axis=0, ddof=1) / np.sqrt(len(g)), rtol=rtol
    )


def test_compare_at_a_hundred_thousand_repeats_matches_numpy():
    params = {"g": jnp.array([0.3, -0.1, 0.2])}
    key = jax.random.key(7)
    report = variance.compare(
        {"g": _three_component_estimator},
        params,
        num_samples=1,
        repeats=MANY,
        key=key,
        bootstrap=20,
    )["g"]
    estimates = variance.estimate_repeats(_three_component_estimator, params, 1, MANY, key)
    stats = {name: values[0] for name, values in report.items()}
    _check_against_numpy(stats, estimates, rtol=1e-4)  # float32 sums of 10⁵ terms
    assert 0.0 < report["cosine_between"][0] < 0.1  # neither 0 nor 1: a real test of it
    assert np.isfinite(report["cosine_between_se"][0]) and report["cosine_between_se"][0] > 0


def test_statistics_at_a_hundred_thousand_repeats_in_float64_mode():
    with jax.enable_x64(True):
        rng = np.random.default_rng(8)
        estimates = rng.normal(size=(MANY, 3)) * [1.0, 0.5, 2.0] + [0.3, -0.1, 0.2]
        stats = variance.statistics(estimates, bootstrap=20)
        assert stats["cosine_between"].dtype == np.float64
        _check_against_numpy(stats, estimates, rtol=1e-10)
        # float32 estimates stay float32 in x64 mode (no float64 count slips in)
        single = variance.statistics(estimates.astype(np.float32), bootstrap=2)
        assert all(value.dtype == np.float32 for value in single.values())
        np.testing.assert_allclose(single["cosine_between"], stats["cosine_between"], rtol=1e-4)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: variance.statistics(np.zeros((1, 3), np.float32)), "R ≥ 2"),
        (lambda: variance.statistics(np.zeros((5, 3), np.float32), np.zeros(2)), "reference"),
        (
            lambda: variance.compare(
                {"g": gaussian_estimator}, PARAMS, num_samples=0, repeats=10, key=jax.random.key(0)
            ),
            "num_samples",
        ),
        (
            lambda: variance.compare(
                {"g": gaussian_estimator}, PARAMS, num_samples=2, repeats=1, key=jax.random.key(0)
            ),
            "repeats",
        ),
        (
            lambda: variance.compare(
                {"g": lambda k, p, n: jnp.zeros(3)},
                PARAMS,
                num_samples=2,
                repeats=3,
                key=jax.random.key(0),
            ),
            "shaped like",
        ),
    ],
)
def test_bad_arguments_are_named(call, message):
    with pytest.raises((ValueError, TypeError), match=message):
        call()


def test_bootstrap_errors_leave_out_resamples_of_one_repeat():
    # with 4 repeats one resample in 64 draws a single repeat R times: zero spread and an
    # SNR of ‖ḡ‖/√0. The errors are the spread over the other resamples, recomputed here
    # in numpy from the same resample indices
    estimates = np.array([[1.0, 0.5], [1.4, 0.2], [0.7, 0.9], [1.1, 0.4]], np.float32)
    r = variance.statistics(estimates, bootstrap=200)
    resamples = np.asarray(jax.random.randint(jax.random.key(0), (200, 4), 0, 4))
    kept = [idx for idx in resamples if len(set(idx)) > 1]
    assert len(kept) < 200  # the fixed key does draw degenerate resamples

    def snr(sample):
        return np.linalg.norm(sample.mean(0)) / np.sqrt(sample.var(0, ddof=1).sum())

    expected = np.std([snr(estimates[idx]) for idx in kept], ddof=1)
    np.testing.assert_allclose(r["snr_se"], expected, rtol=1e-4)
    assert np.isfinite(r["snr_se"]) and r["snr_se"] < 10 * r["snr"]


def test_two_repeats_give_no_error_of_a_spread_and_three_give_numpy_s():
    # `pgjax variance --repeats 2` printed "1314 ± 0": at R = 2 both centred squares are
    # ‖g₁ − g₂‖²/4 and every resample with spread holds the same pair, so those errors are
    # no number (NaN); the errors of means over repeats stay, as numpy computes them
    pair = np.array([[1.0, 0.5], [1.4, 0.2]], np.float32)
    reference = np.array([1.2, 0.3], np.float32)
    two = variance.statistics(pair, reference)
    for name in ("variance", "trace", "snr", "cosine_between", "bias_norm"):
        assert np.isnan(two[f"{name}_se"]).all(), name
    np.testing.assert_allclose(two["trace"], np.var(pair, axis=0, ddof=1).sum(), rtol=1e-6)
    np.testing.assert_allclose(two["mean_se"], np.std(pair, 0, ddof=1) / np.sqrt(2), rtol=1e-6)
    cosines = pair @ reference / np.linalg.norm(pair, axis=1) / np.linalg.norm(reference)
    np.testing.assert_allclose(two["cosine_se"], np.std(cosines, ddof=1) / np.sqrt(2), rtol=1e-5)
    # three repeats: every error a number, the trace's and the SNR's as numpy has them
    three = np.array([[1.0, 0.5], [1.4, 0.2], [0.7, 0.9]], np.float32)
    r = variance.statistics(three, reference, bootstrap=200)
    squares = ((three - three.mean(0)) ** 2).sum(1)
    np.testing.assert_allclose(r["trace_se"], np.std(squares, ddof=1) / np.sqrt(3), rtol=1e-5)
    resamples = np.asarray(jax.random.randint(jax.random.key(0), (200, 3), 0, 3))
    kept = [three[idx] for idx in resamples if len(set(idx)) > 1]

    def snr(sample):
        return np.linalg.norm(sample.mean(0)) / np.sqrt(sample.var(0, ddof=1).sum())

    np.testing.assert_allclose(r["snr_se"], np.std([snr(s) for s in kept], ddof=1), rtol=1e-4)
    assert all(float(r[f"{name}_se"]) > 0 for name in ("trace", "snr", "cosine_between"))
