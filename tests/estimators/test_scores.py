"""scores.py against autodiff of independently written log-densities and known gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pgjax import InputError
from pgjax.estimators import scores
from tests.conftest import tolerance
from tests.estimators import assert_input_error

softmax_linear_score = jax.jit(scores.softmax_linear_score)
gaussian_linear_score = jax.jit(scores.gaussian_linear_score)
BATCH = (3, 2)  # a trailing batch shape of two axes, no vmap


# Independent log-densities of one sample, written from their definitions.
def softmax_log_prob(theta, features, action):
    """features [A, D]: log exp(φ(s,a)ᵀθ) / Σ_b exp(φ(s,b)ᵀθ)."""
    preferences = features @ theta
    top = jnp.max(preferences)
    return preferences[action] - top - jnp.log(jnp.sum(jnp.exp(preferences - top)))


def gaussian_log_density(theta, log_std, features, action):
    """features [D]; N(action; φᵀθ, σ²) summed over independent action dimensions."""
    mean = features @ theta
    sigma = jnp.exp(log_std) * jnp.ones_like(mean)
    log_density = -0.5 * ((action - mean) / sigma) ** 2 - jnp.log(sigma) - 0.5 * jnp.log(2 * jnp.pi)
    return jnp.sum(log_density)


def batched(fn, in_axes):
    """fn vmapped over the two BATCH axes of the arguments mapped in `in_axes`."""
    return jax.vmap(jax.vmap(fn, in_axes=in_axes), in_axes=in_axes)


# The autodiff references, jitted: one compiled program per shape and dtype instead of an
# eager vmap of jax.grad compiling each of its ops (≈18 programs a test); the comparison
# with the closed forms is to tolerance(dtype), and test_modes.py compares eager with jit.
softmax_autodiff_score = jax.jit(batched(jax.grad(softmax_log_prob), (None, 0, 0)))
gaussian_autodiff_score = jax.jit(
    batched(jax.grad(gaussian_log_density, argnums=(0, 1)), (None, None, 0, 0))
)


def random_arrays(seed, dtype, *shapes):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=shape).astype(dtype) for shape in shapes]


def test_softmax_linear_score_equals_autodiff(float_dtype):
    num_actions, dim = 4, 3
    theta, features = random_arrays(0, float_dtype, (dim,), BATCH + (num_actions, dim))
    actions = np.random.default_rng(1).integers(0, num_actions, BATCH)
    expected = softmax_autodiff_score(theta, features, actions)
    got = softmax_linear_score(theta, features, actions)
    assert got.shape == BATCH + (dim,) and got.dtype == float_dtype
    np.testing.assert_allclose(got, expected, **tolerance(float_dtype))


@pytest.mark.parametrize(
    "action_dims, log_std_shape",
    [(None, ()), (2, ()), (2, (2,))],
    ids=["scalar_action", "vector_action_shared_sigma", "vector_action_per_dim_sigma"],
)
def test_gaussian_linear_score_equals_autodiff(float_dtype, action_dims, log_std_shape):
    dim = 3
    theta_shape = (dim,) if action_dims is None else (dim, action_dims)
    action_shape = BATCH if action_dims is None else BATCH + (action_dims,)
    theta, log_std, features, actions = random_arrays(
        2, float_dtype, theta_shape, log_std_shape, BATCH + (dim,), action_shape
    )
    log_std = 0.3 * log_std
    expected_theta, expected_log_std = gaussian_autodiff_score(theta, log_std, features, actions)
    got = gaussian_linear_score(theta, log_std, features, actions)
    assert got.theta.shape == BATCH + theta_shape
    assert got.log_std.shape == BATCH + log_std_shape
    assert got.theta.dtype == float_dtype
    np.testing.assert_allclose(got.theta, expected_theta, **tolerance(float_dtype))
    np.testing.assert_allclose(got.log_std, expected_log_std, **tolerance(float_dtype))


def test_gaussian_linear_score_is_the_closed_form():
    """Scalar action: (a − φᵀθ)φ/σ² (Silver, UCL RL course (2015), lecture 7 "Policy
    Gradient", "Gaussian Policy") and (a − μ)²/σ² − 1, by hand."""
    theta, features, sigma = np.array([0.5, -1.0]), np.array([[2.0, 1.0]]), 0.5
    action = np.array([1.0])  # μ = 0, a − μ = 1
    got = gaussian_linear_score(
        jnp.asarray(theta, jnp.float32),
        jnp.float32(np.log(sigma)),
        jnp.asarray(features, jnp.float32),
        jnp.asarray(action, jnp.float32),
    )
    np.testing.assert_allclose(got.theta, [[8.0, 4.0]], rtol=1e-6)
    np.testing.assert_allclose(got.log_std, [3.0], rtol=1e-6)


def test_closed_form_scores_under_vmap():
    theta, features = random_arrays(3, np.float32, (3,), BATCH + (4, 3))
    actions = np.random.default_rng(4).integers(0, 4, BATCH)
    direct = softmax_linear_score(theta, features, actions)
    mapped = jax.vmap(softmax_linear_score, in_axes=(None, 1, 1), out_axes=1)(
        theta, features, actions
    )
    np.testing.assert_allclose(mapped, direct, rtol=1e-6, atol=1e-6)


# --- per-sample autodiff scores ------------------------------------------------------


def linear_softmax_log_prob(params, obs, action):
    """A pytree-parameterised policy: logits = obs @ w + b."""
    logits = obs @ params["w"] + params["b"]
    return jax.nn.log_softmax(logits)[action]


PARAMS = {"w": random_arrays(5, np.float32, (3, 4))[0], "b": np.arange(4.0, dtype=np.float32)}
per_sample_scores = jax.jit(
    scores.per_sample_scores, static_argnums=0, static_argnames="sample_ndim"
)


def test_per_sample_scores_are_one_gradient_per_sample():
    (obs,) = random_arrays(6, np.float32, BATCH + (3,))
    actions = np.random.default_rng(7).integers(0, 4, BATCH)
    got = per_sample_scores(linear_softmax_log_prob, PARAMS, obs, actions, sample_ndim=2)
    assert got["w"].shape == BATCH + (3, 4) and got["b"].shape == BATCH + (4,)
    one_grad = jax.jit(jax.grad(linear_softmax_log_prob))
    for index in np.ndindex(*BATCH):
        expected = one_grad(PARAMS, obs[index], actions[index])
        for name in PARAMS:
            np.testing.assert_allclose(got[name][index], expected[name], rtol=1e-5, atol=1e-6)


def test_per_sample_scores_match_the_softmax_closed_form():
    theta, features = random_arrays(8, np.float32, (3,), (5, 4, 3))
    actions = np.random.default_rng(9).integers(0, 4, (5,))
    got = per_sample_scores(softmax_log_prob, theta, features, actions)
    np.testing.assert_allclose(
        got, softmax_linear_score(theta, features, actions), rtol=1e-5, atol=1e-6
    )


# --- the score-function estimator on problems with a known gradient -------------------


def gaussian_sample(params, key):
    return params["mu"] + params["sigma"] * jax.random.normal(key, dtype=params["mu"].dtype)


def gaussian_log_prob(params, x):
    z = (x - params["mu"]) / params["sigma"]
    return -0.5 * z**2 - jnp.log(params["sigma"])


def square(x):
    return x**2


def cube(x):
    return x**3


MU, SIGMA = 1.5, 0.8
GAUSSIAN_PARAMS = {"mu": np.float32(MU), "sigma": np.float32(SIGMA)}
# ∇ E[x²] = ∇(μ² + σ²) and ∇ E[x³] = ∇(μ³ + 3μσ²), for x ~ N(μ, σ²).
EXACT = {
    square: {"mu": 2 * MU, "sigma": 2 * SIGMA},
    cube: {"mu": 3 * MU**2 + 3 * SIGMA**2, "sigma": 6 * MU * SIGMA},
}
NUM_SAMPLES = 4000
estimate = jax.jit(
    scores.score_function_gradient,
    static_argnums=(1, 2, 3),
    static_argnames=("num_samples", "baseline"),
)


def mean_and_standard_error(terms):
    terms = np.asarray(terms, np.float64)
    return terms.mean(axis=0), terms.std(axis=0, ddof=1) / np.sqrt(terms.shape[0])


def assert_within_4_standard_errors(result, exact):
    for name, truth in exact.items():
        mean, se = mean_and_standard_error(result.per_sample[name])
        np.testing.assert_allclose(result.gradient[name], mean, rtol=1e-5)
        assert np.all(np.abs(mean - truth) < 4 * se), (name, mean, truth, se)


@pytest.mark.parametrize("f", [square, cube], ids=["x^2", "x^3"])
@pytest.mark.parametrize("baseline", [None, "leave_one_out"], ids=["no_baseline", "loo"])
def test_score_function_gradient_is_unbiased_for_a_gaussian(f, baseline):
    result = estimate(
        jax.random.PRNGKey(0),
        f,
        gaussian_sample,
        gaussian_log_prob,
        GAUSSIAN_PARAMS,
        num_samples=NUM_SAMPLES,
        baseline=baseline,
    )
    assert result.per_sample["mu"].shape == (NUM_SAMPLES,)
    assert_within_4_standard_errors(result, EXACT[f])


def test_a_constant_baseline_keeps_the_mean_and_reduces_the_variance():
    key = jax.random.PRNGKey(1)
    args = (key, square, gaussian_sample, gaussian_log_prob, GAUSSIAN_PARAMS)
    plain = estimate(*args, num_samples=NUM_SAMPLES)
    expected_f = MU**2 + SIGMA**2  # a good constant: E[f]
    with_baseline = estimate(*args, num_samples=NUM_SAMPLES, baseline=expected_f)
    assert_within_4_standard_errors(with_baseline, EXACT[square])
    for name in GAUSSIAN_PARAMS:
        plain_mean, plain_se = mean_and_standard_error(plain.per_sample[name])
        base_mean, base_se = mean_and_standard_error(with_baseline.per_sample[name])
        assert base_se < 0.9 * plain_se, name
        assert abs(base_mean - plain_mean) < 4 * plain_se, name


def test_a_baseline_equal_to_a_constant_f_cancels_every_term():
    args = (lambda x: jnp.float32(3.0), gaussian_sample, gaussian_log_prob, GAUSSIAN_PARAMS)
    for baseline in ("leave_one_out", 3.0):
        result = estimate(jax.random.PRNGKey(4), *args, num_samples=64, baseline=baseline)
        for name in GAUSSIAN_PARAMS:
            np.testing.assert_allclose(result.per_sample[name], np.zeros(64), atol=1e-5)


REWARDS = np.array([1.0, -0.5, 2.0, 0.3])
BANDIT_LOGITS = np.asarray([0.2, -0.4, 0.1, 0.5], np.float32)


def bandit_sample(logits, key):
    return jax.random.categorical(key, logits)


def bandit_log_prob(logits, action):
    return jax.nn.log_softmax(logits)[action]


def bandit_reward(action):
    return jnp.asarray(REWARDS, jnp.float32)[action]


@pytest.mark.parametrize(
    "baseline", [None, "leave_one_out", 0.8], ids=["no_baseline", "loo", "constant"]
)
def test_score_function_gradient_is_unbiased_for_a_softmax_bandit(baseline):
    probs = np.exp(np.asarray(BANDIT_LOGITS, np.float64))
    probs /= probs.sum()
    # Σₐ ∇π(a) R(a) with ∂π(a)/∂θ_b = π(a)(1[a = b] − π(b)).
    exact = probs * (REWARDS - probs @ REWARDS)
    result = estimate(
        jax.random.PRNGKey(2),
        bandit_reward,
        bandit_sample,
        bandit_log_prob,
        BANDIT_LOGITS,
        num_samples=NUM_SAMPLES,
        baseline=baseline,
    )
    mean, se = mean_and_standard_error(result.per_sample)
    assert result.per_sample.shape == (NUM_SAMPLES, 4)
    assert np.all(np.abs(mean - exact) < 4 * se), (mean, exact, se)


def test_the_bandit_baseline_reduces_the_total_variance():
    # A scalar baseline minimises the trace of the covariance, not every component's
    # variance: here the component of the worst arm gets noisier.
    args = (jax.random.PRNGKey(3), bandit_reward, bandit_sample, bandit_log_prob, BANDIT_LOGITS)
    plain = estimate(*args, num_samples=NUM_SAMPLES)
    loo = estimate(*args, num_samples=NUM_SAMPLES, baseline="leave_one_out")
    _, plain_se = mean_and_standard_error(plain.per_sample)
    _, loo_se = mean_and_standard_error(loo.per_sample)
    assert np.sum(loo_se**2) < 0.7 * np.sum(plain_se**2)


# --- bad input fails at trace time, naming the argument --------------------------------

F32 = jnp.float32


@pytest.mark.parametrize(
    "call, error, match",
    [
        (
            lambda: softmax_linear_score(jnp.ones(2), jnp.ones((3, 4, 3)), jnp.zeros(3, int)),
            InputError,
            "`theta`",
        ),
        (
            lambda: softmax_linear_score(jnp.ones(3), jnp.ones((3, 4, 3)), jnp.zeros(3)),
            TypeError,
            "`actions`",
        ),
        (
            lambda: softmax_linear_score(jnp.ones(3), jnp.ones((3, 4, 3)), jnp.zeros(4, int)),
            InputError,
            "`actions`",
        ),
        (
            lambda: scores.softmax_linear_score(jnp.ones(3), jnp.ones((3, 4, 3)), jnp.full(3, 4)),
            ValueError,
            "`actions` must lie in",
        ),
        (
            lambda: softmax_linear_score(jnp.ones(3), jnp.ones(3), jnp.zeros((), int)),
            ValueError,
            "`features`",
        ),
        (
            lambda: softmax_linear_score(jnp.ones(3), jnp.ones((3, 4, 3), int), jnp.zeros(3, int)),
            TypeError,
            "`features`",
        ),
        (
            lambda: gaussian_linear_score(jnp.ones(3), jnp.zeros(2), jnp.ones((5, 3)), jnp.ones(5)),
            ValueError,
            "`log_std`",
        ),
        (
            lambda: gaussian_linear_score(jnp.ones(2), F32(0), jnp.ones((5, 3)), jnp.ones(5)),
            ValueError,
            "`theta`",
        ),
        (
            lambda: gaussian_linear_score(jnp.ones((3, 2)), F32(0), jnp.ones((5, 3)), jnp.ones(5)),
            InputError,
            "`actions`",
        ),
        (
            lambda: gaussian_linear_score(jnp.ones(3), F32(0), jnp.ones((5, 3)), jnp.ones(5, int)),
            TypeError,
            "`actions`",
        ),
        (
            lambda: scores.per_sample_scores(
                linear_softmax_log_prob, PARAMS, jnp.ones((5, 3)), jnp.zeros(4, int)
            ),
            ValueError,
            "`samples`",
        ),
        (
            lambda: scores.per_sample_scores(lambda p, x: p * x, jnp.ones(2), jnp.ones((5, 2))),
            ValueError,
            "`log_prob_fn`",
        ),
        (
            lambda: scores.per_sample_scores(
                lambda p, x: jnp.sum(p * x), jnp.ones(2, int), jnp.ones((5, 2))
            ),
            TypeError,
            "`params`",
        ),
        (
            lambda: scores.per_sample_scores(
                linear_softmax_log_prob, PARAMS, jnp.ones((5, 3)), jnp.zeros(5, int), sample_ndim=0
            ),
            ValueError,
            "`sample_ndim`",
        ),
        (
            lambda: scores.score_function_gradient(
                jax.random.PRNGKey(0),
                bandit_reward,
                bandit_sample,
                bandit_log_prob,
                BANDIT_LOGITS,
                num_samples=8,
                baseline="mean",
            ),
            ValueError,
            "`baseline`",
        ),
        (
            lambda: scores.score_function_gradient(
                jax.random.PRNGKey(0),
                lambda a: jnp.ones(2),
                bandit_sample,
                bandit_log_prob,
                BANDIT_LOGITS,
                num_samples=8,
            ),
            ValueError,
            "`f`",
        ),
        (
            lambda: scores.score_function_gradient(
                jax.random.PRNGKey(0),
                bandit_reward,
                bandit_sample,
                bandit_log_prob,
                BANDIT_LOGITS,
                num_samples=0,
            ),
            ValueError,
            "`num_samples`",
        ),
    ],
)
def test_bad_input_names_the_argument(call, error, match):
    assert_input_error(call, error, match)


# --- the callables: parameters first, and a bad one is an InputError before tracing ------


def never_called(*args):
    raise AssertionError("called before the callables were checked")


def sample_with_keyword_only_key(params, *, key):
    return bandit_sample(params, key)


GOOD = {"f": bandit_reward, "sample_fn": bandit_sample, "log_prob_fn": bandit_log_prob}
EXPECTED_CALL = {
    "f": "f(x) -> scalar",
    "sample_fn": "sample_fn(params, key) -> x",
    "log_prob_fn": "log_prob_fn(params, x) -> log p(x)",
}
BAD_CALLABLES = [
    ("f", 3.0, "must be callable as"),
    ("sample_fn", None, "must be callable as"),
    ("log_prob_fn", "bandit_log_prob", "must be callable as"),
    ("f", lambda x, y: x, "must be callable as .*, got a callable of signature"),
    ("f", lambda: 0.0, "must be callable as .*, got a callable of signature"),
    ("sample_fn", lambda key: key, "must be callable as .*, got a callable of signature"),
    (
        "sample_fn",
        sample_with_keyword_only_key,
        "must be callable as .*, got a callable of signature",
    ),
    ("log_prob_fn", lambda x: x, "must be callable as .*, got a callable of signature"),
    (
        "log_prob_fn",
        lambda params, obs, action: obs,
        "must be callable as .*, got a callable of signature",
    ),
]


@pytest.mark.parametrize("mode", ["eager", "jit"])
@pytest.mark.parametrize(
    "argument, bad, problem",
    BAD_CALLABLES,
    ids=[f"{argument}-{i}" for i, (argument, _, _) in enumerate(BAD_CALLABLES)],
)
def test_a_bad_callable_is_an_input_error_naming_it(argument, bad, problem, mode):
    # every other callable raises if called: the check comes before any of them runs
    callables = {name: never_called for name in GOOD} | {argument: bad}

    def call(key):
        return scores.score_function_gradient(
            key,
            callables["f"],
            callables["sample_fn"],
            callables["log_prob_fn"],
            BANDIT_LOGITS,
            num_samples=8,
        )

    run = call if mode == "eager" else jax.jit(call)
    error = assert_input_error(
        lambda: run(jax.random.PRNGKey(0)),
        InputError,
        rf"`{argument}` {problem}",
        function="score_function_gradient",
    )
    assert EXPECTED_CALL[argument] in str(error)


class Unreadable:
    """A callable whose signature inspect cannot read, like some builtins."""

    __signature__ = "unreadable"

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, *args):
        return self.fn(*args)


def test_callables_whose_signature_cannot_be_read_and_partials_are_accepted():
    import functools

    key = jax.random.PRNGKey(5)
    expected = scores.score_function_gradient(
        key, bandit_reward, bandit_sample, bandit_log_prob, BANDIT_LOGITS, num_samples=16
    )
    got = scores.score_function_gradient(
        key,
        Unreadable(bandit_reward),
        Unreadable(bandit_sample),
        functools.partial(lambda scale, logits, a: scale * bandit_log_prob(logits, a), 1.0),
        BANDIT_LOGITS,
        num_samples=16,
    )
    np.testing.assert_array_equal(got.per_sample, expected.per_sample)


def test_the_samples_come_from_sample_fn_params_first():
    """sample_fn(params, key): θ is the first argument, one key per sample."""
    seen = []

    def sample(params, key):
        seen.append((jnp.shape(params), jnp.shape(key)))
        return bandit_sample(params, key)

    scores.score_function_gradient(
        jax.random.PRNGKey(6), bandit_reward, sample, bandit_log_prob, BANDIT_LOGITS, num_samples=8
    )
    assert seen == [(BANDIT_LOGITS.shape, jax.random.PRNGKey(6).shape)]  # traced once, vmapped


@pytest.mark.parametrize(
    "bad, problem",
    [
        (None, "must be callable as"),
        (lambda params, obs: obs, "must be callable as .*, got a callable of signature"),
        (
            lambda params, obs, action, extra: obs,
            "must be callable as .*, got a callable of signature",
        ),
    ],
    ids=["not_callable", "too_few", "too_many"],
)
def test_per_sample_scores_checks_log_prob_fn(bad, problem):
    (obs,) = random_arrays(10, np.float32, (5, 3))
    actions = np.zeros(5, int)
    error = assert_input_error(
        lambda: scores.per_sample_scores(bad, PARAMS, obs, actions),
        InputError,
        rf"`log_prob_fn` {problem}",
        function="per_sample_scores",
    )
    assert "log_prob_fn(params, samples[0], samples[1])" in str(error)
