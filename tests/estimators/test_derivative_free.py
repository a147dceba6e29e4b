"""ES, CEM, finite differences and SPSA on quadratics whose gradient is known exactly.

J(θ) = −½(θ − c)ᵀA(θ − c) + η·z, z ∼ N(0, 1) drawn from the evaluation key: ∇J =
−A(θ − c); Gaussian smoothing shifts J by −½σ² tr(A) and leaves its gradient unchanged,
so ES is unbiased for ∇J. Statistical checks use fixed keys, many repeats (vmapped) and
tolerances of a few standard errors computed from the repeats themselves.
"""

import functools
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax import InputError
from tests.estimators import assert_input_error

DIM = 3
A = np.array([[2.0, 0.5, 0.0], [0.5, 1.0, 0.2], [0.0, 0.2, 3.0]], np.float32)
C = np.array([1.0, -2.0, 0.5], np.float32)
THETA = np.array([0.3, 0.1, -0.4], np.float32)
TRUE_GRADIENT = -A @ (THETA - C)
REPEATS = 4000
Z = 5.0  # standard errors allowed


def quadratic(noise_std=0.0):
    def objective(key, theta):
        d = theta - C
        return -0.5 * d @ A @ d + noise_std * jax.random.normal(key, ())

    return objective


def repeated(estimator):
    """`estimator(key)` for REPEATS keys: ``[REPEATS, D]`` as numpy."""
    keys = jax.random.split(jax.random.key(0), REPEATS)
    return np.asarray(jax.jit(jax.vmap(estimator))(keys), np.float64)


def assert_unbiased(estimates, expected):
    mean = estimates.mean(axis=0)
    se = estimates.std(axis=0, ddof=1) / np.sqrt(len(estimates))
    assert np.all(np.abs(mean - expected) <= Z * se + 1e-6), (mean, expected, se)


def covariance_trace(estimates):
    return float(np.trace(np.cov(estimates, rowvar=False)))


@functools.cache
def es_estimates(
    num_samples, antithetic, fitness_shaping="none", noise_std=0.0, common_random_numbers=False
):
    return repeated(
        lambda key: pgjax.es_gradient(
            key,
            quadratic(noise_std),
            jnp.asarray(THETA),
            sigma=0.5,
            num_samples=num_samples,
            antithetic=antithetic,
            fitness_shaping=fitness_shaping,
            common_random_numbers=common_random_numbers,
        )[0]
    )


@pytest.mark.parametrize("antithetic", [False, True])
@pytest.mark.parametrize("fitness_shaping", ["none", "mean"])
def test_es_is_unbiased_for_the_gradient_of_a_quadratic(antithetic, fitness_shaping):
    estimates = es_estimates(8, antithetic, fitness_shaping, noise_std=0.3)
    if fitness_shaping == "mean" and not antithetic:
        # the population mean includes each member's own J: E[ĝ] = (1 − 1/n)∇J exactly
        assert_unbiased(estimates, (1 - 1 / 8) * TRUE_GRADIENT)
    else:
        assert_unbiased(estimates, TRUE_GRADIENT)


def test_es_mean_fitness_is_the_gaussian_smoothed_objective():
    sigma = 0.5
    fitness = repeated(
        lambda key: pgjax.es_gradient(
            key, quadratic(), jnp.asarray(THETA), sigma=sigma, num_samples=8, antithetic=False
        )[1]
    )
    d = THETA - C
    smoothed = -0.5 * d @ A @ d - 0.5 * sigma**2 * np.trace(A)
    per_repeat = fitness.mean(axis=1)
    se = per_repeat.std(ddof=1) / np.sqrt(REPEATS)
    assert abs(per_repeat.mean() - smoothed) <= Z * se


def test_es_variance_falls_as_one_over_n():
    # without shaping, ĝ is the mean of n i.i.d. terms: Var ∝ 1/n exactly
    ratio = covariance_trace(es_estimates(8, False)) / covariance_trace(es_estimates(32, False))
    # a ratio of two variances from REPEATS samples each: relative SE ≈ 2/√REPEATS
    assert abs(ratio - 4.0) <= Z * 4.0 * 2 / np.sqrt(REPEATS)


def test_antithetic_sampling_has_the_exact_covariance_for_a_quadratic():
    # noise-free quadratic: mirrored pairs cancel the curvature, ĝ = (1/m) Σ εεᵀ∇J, whose
    # covariance is (‖g‖² I + ggᵀ)/m: trace (D + 1)‖g‖²/m
    m = 4
    expected = (DIM + 1) * float(TRUE_GRADIENT @ TRUE_GRADIENT) / m
    antithetic = covariance_trace(es_estimates(2 * m, True))
    assert abs(antithetic - expected) <= Z * expected * np.sqrt(2 / REPEATS) * 2
    assert antithetic < 0.5 * covariance_trace(es_estimates(2 * m, False))


def test_common_random_numbers_cancel_evaluation_noise_within_a_pair():
    noise_std, sigma, pairs = 1.0, 0.5, 4
    with_crn = es_estimates(2 * pairs, True, noise_std=noise_std, common_random_numbers=True)
    without = es_estimates(2 * pairs, True, noise_std=noise_std)
    noise_free = es_estimates(2 * pairs, True)
    np.testing.assert_allclose(with_crn, noise_free, rtol=1e-4, atol=1e-4)  # noise cancels
    # same perturbations, so the difference is the noise term Σⱼ (z⁺ⱼ − z⁻ⱼ)εⱼ/(2σm):
    # covariance trace D η² / (2σ²m)
    expected = DIM * noise_std**2 / (2 * sigma**2 * pairs)
    assert (
        abs(covariance_trace(without - with_crn) - expected)
        <= Z * expected * np.sqrt(2 / REPEATS) * 2
    )


def test_centered_ranks_span_minus_half_to_half_in_order():
    values = jnp.array([3.0, -1.0, 10.0, 0.5])
    np.testing.assert_allclose(pgjax.centered_ranks(values), [1 / 6, -0.5, 0.5, -1 / 6], rtol=1e-6)


def test_rank_shaping_is_invariant_to_increasing_transformations():
    def shaped(transform):
        objective = lambda key, theta: transform(quadratic()(key, theta))  # noqa: E731
        return pgjax.es_gradient(
            jax.random.key(3),
            objective,
            jnp.asarray(THETA),
            sigma=0.5,
            num_samples=16,
            fitness_shaping="centered_ranks",
        )[0]

    np.testing.assert_allclose(
        shaped(lambda j: j), shaped(lambda j: jnp.exp(j / 10) * 7 + 1), rtol=1e-6
    )


def test_es_on_a_pytree_returns_a_pytree_of_the_same_structure():
    params = {"w": jnp.ones((2, 2)), "b": jnp.zeros(3)}
    objective = lambda key, p: -jnp.sum(p["w"] ** 2) - jnp.sum((p["b"] - 1) ** 2)  # noqa: E731
    grad, fitness = pgjax.es_gradient(
        jax.random.key(0), objective, params, sigma=0.1, num_samples=6
    )
    assert jax.tree.structure(grad) == jax.tree.structure(params)
    assert grad["w"].shape == (2, 2) and fitness.shape == (6,)


@pytest.mark.parametrize("noise_std", [0.0, 0.5])
def test_central_differences_are_exact_for_a_quadratic_with_common_random_numbers(noise_std):
    grad = pgjax.finite_difference_gradient(
        jax.random.key(1), quadratic(noise_std), jnp.asarray(THETA), epsilon=0.1
    )
    np.testing.assert_allclose(grad, TRUE_GRADIENT, rtol=1e-4, atol=1e-4)


def test_forward_differences_have_their_known_bias():
    epsilon = 0.1  # ĝₖ − ∇ₖJ = ½ε J''ₖₖ = −½ε Aₖₖ for this quadratic
    grad = pgjax.finite_difference_gradient(
        jax.random.key(1), quadratic(), jnp.asarray(THETA), epsilon=epsilon, scheme="forward"
    )
    np.testing.assert_allclose(grad, TRUE_GRADIENT - 0.5 * epsilon * np.diag(A), atol=1e-4)


def test_finite_differences_without_common_random_numbers_are_unbiased_but_noisy():
    estimates = repeated(
        lambda key: pgjax.finite_difference_gradient(
            key, quadratic(0.05), jnp.asarray(THETA), epsilon=0.1, common_random_numbers=False
        )
    )
    assert_unbiased(estimates, TRUE_GRADIENT)
    # independent noise η on both sides: Var ĝₖ = 2η²/(2ε)² exactly
    np.testing.assert_allclose(
        estimates.var(axis=0, ddof=1), 2 * 0.05**2 / 0.2**2, rtol=Z * np.sqrt(2 / REPEATS)
    )


@pytest.mark.parametrize("num_directions", [1, 8])
def test_spsa_is_unbiased_for_a_quadratic_and_averaging_lowers_its_variance(num_directions):
    def spsa(n, key):
        return pgjax.spsa_gradient(
            key, quadratic(0.1), jnp.asarray(THETA), epsilon=0.1, num_directions=n
        )

    estimates = repeated(functools.partial(spsa, num_directions))
    assert_unbiased(estimates, TRUE_GRADIENT)
    if num_directions > 1:
        single = repeated(functools.partial(spsa, 1))
        ratio = covariance_trace(single) / covariance_trace(estimates)
        assert abs(ratio - num_directions) <= Z * num_directions * 2 / np.sqrt(REPEATS)


def test_cem_converges_on_a_quadratic():
    def step(state, key):
        mean, std = state
        mean, std, _ = pgjax.cem_update(
            key, quadratic(), mean, std, num_samples=64, elite_fraction=0.25, noise_floor=0.01
        )
        return (mean, std), None

    (mean, std), _ = jax.lax.scan(
        step, (jnp.zeros(DIM), jnp.ones(DIM)), jax.random.split(jax.random.key(2), 60)
    )
    np.testing.assert_allclose(mean, C, atol=0.02)  # within ~2 floor widths
    np.testing.assert_allclose(std, 0.01)  # collapsed onto the noise floor


def test_cem_refit_is_the_maximum_likelihood_fit_of_the_elite():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(20, 3)).astype(np.float32)
    fitness = rng.normal(size=20).astype(np.float32)
    old = pgjax.CEMState(jnp.full(3, 5.0), jnp.full(3, 2.0))
    new = pgjax.cem_refit(old, points, fitness, elite_fraction=0.25, smoothing=0.3, noise_floor=0.4)
    elite = points[np.argsort(fitness)[-5:]]
    np.testing.assert_allclose(new.mean, 0.3 * 5.0 + 0.7 * elite.mean(0), rtol=1e-5)
    np.testing.assert_allclose(new.std, np.maximum(0.3 * 2.0 + 0.7 * elite.std(0), 0.4), rtol=1e-5)


@pytest.mark.parametrize(
    "call, message",
    [
        (
            lambda: pgjax.es_gradient(
                jax.random.key(0), quadratic(), jnp.asarray(THETA), sigma=0.1, num_samples=5
            ),
            "num_samples",
        ),
        (
            lambda: pgjax.es_gradient(
                jax.random.key(0), quadratic(), jnp.asarray(THETA), sigma=0.0, num_samples=4
            ),
            "sigma",
        ),
        (
            lambda: pgjax.es_gradient(
                jax.random.key(0), lambda k, t: t, jnp.asarray(THETA), sigma=0.1, num_samples=4
            ),
            "scalar",
        ),
        (
            lambda: pgjax.es_gradient(
                jax.random.key(0),
                quadratic(),
                jnp.asarray(THETA),
                sigma=0.1,
                num_samples=4,
                fitness_shaping="rank",
            ),
            "fitness_shaping",
        ),
        (
            lambda: pgjax.es_gradient(
                jax.random.key(0), quadratic(), jnp.arange(3), sigma=0.1, num_samples=4
            ),
            "params",
        ),
        (
            lambda: pgjax.cem_update(
                jax.random.key(0),
                quadratic(),
                jnp.zeros(3),
                1.0,
                num_samples=10,
                elite_fraction=0.0,
            ),
            "elite_fraction",
        ),
        (
            lambda: pgjax.cem_update(
                jax.random.key(0), quadratic(), jnp.zeros(3), jnp.ones(2), num_samples=10
            ),
            "std",
        ),
        (
            lambda: pgjax.cem_refit(
                pgjax.CEMState(jnp.zeros(3), jnp.ones(3)),
                jnp.zeros((4, 3)),
                jnp.zeros(4),
                smoothing=1.0,
            ),
            "smoothing",
        ),
        (  # the order before 0.2.0: the samples where the search distribution goes
            lambda: pgjax.cem_refit(
                jnp.zeros((4, 3)),
                jnp.zeros(4),
                pgjax.CEMState(jnp.zeros(3), jnp.ones(3)),
            ),
            "`old` must be a CEMState",
        ),
        (
            lambda: pgjax.es_evaluation_keys(
                jax.random.key(0), num_samples=5, antithetic=True, common_random_numbers=True
            ),
            "`num_samples` must be even",
        ),
        (
            lambda: pgjax.es_evaluation_keys(
                jax.random.key(0), num_samples=0, antithetic=False, common_random_numbers=False
            ),
            "`num_samples`",
        ),
        (
            lambda: pgjax.finite_difference_gradient(
                jax.random.key(0), quadratic(), jnp.asarray(THETA), epsilon=0.1, scheme="backward"
            ),
            "scheme",
        ),
        (
            lambda: pgjax.spsa_gradient(
                jax.random.key(0), quadratic(), jnp.asarray(THETA), epsilon=-1.0
            ),
            "epsilon",
        ),
    ],
)
def test_bad_arguments_are_named(call, message):
    assert_input_error(call, InputError, message)


def test_evaluation_keys_are_shared_within_antithetic_pairs_only_with_common_random_numbers():
    key = jax.random.key(4)
    shared = jax.random.key_data(
        pgjax.es_evaluation_keys(key, num_samples=6, antithetic=True, common_random_numbers=True)
    )
    assert shared.shape[0] == 6
    np.testing.assert_array_equal(shared[0::2], shared[1::2])
    assert len({tuple(np.ravel(k)) for k in np.asarray(shared)}) == 3
    for antithetic, crn in [(True, False), (False, True), (False, False)]:
        keys = jax.random.key_data(
            pgjax.es_evaluation_keys(
                key, num_samples=6, antithetic=antithetic, common_random_numbers=crn
            )
        )
        assert len({tuple(np.ravel(k)) for k in np.asarray(keys)}) == 6


def _not_a_function():
    return 0.0


OBJECTIVE_CALLS = {  # name → call(objective)
    "es_gradient": lambda f: pgjax.es_gradient(
        jax.random.key(0), f, jnp.asarray(THETA), sigma=0.1, num_samples=4
    ),
    "cem_update": lambda f: pgjax.cem_update(
        jax.random.key(0), f, jnp.asarray(THETA), 1.0, num_samples=4
    ),
    "finite_difference_gradient": lambda f: pgjax.finite_difference_gradient(
        jax.random.key(0), f, jnp.asarray(THETA), epsilon=0.1
    ),
    "spsa_gradient": lambda f: pgjax.spsa_gradient(
        jax.random.key(0), f, jnp.asarray(THETA), epsilon=0.1
    ),
}


@pytest.mark.parametrize("name", list(OBJECTIVE_CALLS))
@pytest.mark.parametrize(
    "objective, got",
    [
        (None, "got None"),
        (np.ones(3), "got a float32\\[3\\] array"),
        (
            lambda theta: -jnp.sum(theta**2),
            "got a callable of signature \\(theta\\)",
        ),  # (params) only
        (_not_a_function, "got a callable of signature \\(\\)"),
    ],
    ids=["none", "array", "one_argument", "no_argument"],
)
def test_an_objective_that_cannot_be_called_with_key_and_params_is_named(name, objective, got):
    error = assert_input_error(
        lambda: OBJECTIVE_CALLS[name](objective),
        InputError,
        f"`objective` must be callable as objective\\(key, params\\), {got}",
        name,
    )
    assert error.argument == "objective"


@pytest.mark.parametrize("name", list(OBJECTIVE_CALLS))
def test_objectives_with_defaults_or_varargs_are_accepted(name):
    def with_default(key, theta, scale=1.0):
        return scale * quadratic()(key, theta)

    def variadic(*args):
        return quadratic()(*args)

    for objective in (with_default, variadic, jax.jit(quadratic())):
        OBJECTIVE_CALLS[name](objective)


@pytest.mark.parametrize(
    "function, positional",
    [
        (pgjax.es_gradient, ["key", "objective", "params"]),
        (pgjax.es_population, ["key", "params"]),
        (pgjax.es_gradient_from_fitness, ["population", "fitness"]),
        (pgjax.es_evaluation_keys, ["key"]),
        (pgjax.cem_update, ["key", "objective", "mean", "std"]),
        (pgjax.cem_population, ["key", "mean", "std"]),
        (pgjax.cem_refit, ["old", "points", "fitness"]),
        (pgjax.centered_ranks, ["values"]),
        (pgjax.finite_difference_gradient, ["key", "objective", "params"]),
        (pgjax.spsa_gradient, ["key", "objective", "params"]),
    ],
    ids=lambda x: x.__name__ if callable(x) else "arguments",
)
def test_arrays_are_positional_and_every_option_keyword_only(function, positional):
    parameters = inspect.signature(function).parameters.values()
    assert [p.name for p in parameters if p.kind == p.POSITIONAL_OR_KEYWORD] == positional
    assert all(p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) for p in parameters)
