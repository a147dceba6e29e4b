"""pgjax.exact.lqg against plain-numpy float64 recursions and Monte Carlo, finite
differences of the numpy recursion, jax.grad of its own closed-form cost, rollouts of
pgjax.envs.LQG, and large-sample covariances of single-sample gradient estimates."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax import envs, exact
from tests import sequential

# Statistical tolerances are in standard errors estimated from the samples themselves;
# 3 SE for a single comparison, 4.5 SE (as tests/test_exact.py) for a family of entries
# of a covariance matrix compared at once.
SINGLE_SE, FAMILY_SE = 3.0, 4.5


def random_problem(n: int, m: int, seed: int, discount: float = 0.5):
    """A random float64 problem with an unstable A (ρ(A) = 1.6, so that K = 0 does not
    stabilise it: ρ(√γ A) = 1.13) and a gain K that does (the discounted LQR gain,
    slightly perturbed), and σ > 0."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 1.6 / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(n, m))
    root_q, root_r = rng.normal(size=(n, n)), rng.normal(size=(m, m))
    Q = root_q @ root_q.T / n
    R = root_r @ root_r.T / m + 0.5 * np.eye(m)
    root_w, root_0 = 0.3 * rng.normal(size=(n, n)), rng.normal(size=(n, n))
    problem = exact.LinearQuadraticGaussian(
        A=A,
        B=B,
        Q=Q,
        R=R,
        W=root_w @ root_w.T,
        initial_cov=root_0 @ root_0.T,
        discount=np.float64(discount),
    )
    P = Q.copy()
    for _ in range(2000):  # discounted Riccati iteration: the optimal gain
        K = -np.linalg.solve(R + discount * B.T @ P @ B, discount * B.T @ P @ A)
        L = A + B @ K
        P = Q + K.T @ R @ K + discount * L.T @ P @ L
    K = K + 0.1 * rng.normal(size=K.shape)
    std = rng.uniform(0.3, 1.0, size=m)
    assert np.max(np.abs(np.linalg.eigvals(np.sqrt(discount) * (A + B @ K)))) < 0.95
    return problem, K, std


def numpy_cost(problem, K, std, horizon: int) -> float:
    """C_H = Σ_{t<H} γᵗ E[c_t] by the forward covariance recursion Σ_{t+1} = LΣ_tLᵀ + V."""
    A, B, Q, R, W, S0, gamma = (np.asarray(x, np.float64) for x in problem)
    L = A + B @ K
    noise = W + B @ np.diag(std**2) @ B.T
    covariance, total = S0.copy(), 0.0
    for t in range(horizon):
        expected = np.trace((Q + K.T @ R @ K) @ covariance) + np.sum(np.diag(R) * std**2)
        total += gamma**t * expected
        covariance = L @ covariance @ L.T + noise
    return total


def numpy_cost_backward(problem, K, std, horizon: int) -> float:
    """The same C_H by the backward value recursion V_t(x) = xᵀP_t x + q_t."""
    A, B, Q, R, W, S0, gamma = (np.asarray(x, np.float64) for x in problem)
    L = A + B @ K
    noise = W + B @ np.diag(std**2) @ B.T
    P, q = np.zeros_like(A), 0.0
    for _ in range(horizon):
        P, q = (
            Q + K.T @ R @ K + gamma * L.T @ P @ L,
            np.sum(np.diag(R) * std**2) + gamma * (np.trace(P @ noise) + q),
        )
    return float(np.trace(P @ S0) + q)


def numpy_monte_carlo(problem, K, std, horizon: int, episodes: int, seed: int):
    """Mean and standard error of Σ_{t<H} γᵗ c_t over simulated episodes (float64)."""
    A, B, Q, R, W, S0, gamma = (np.asarray(x, np.float64) for x in problem)
    rng = np.random.default_rng(seed)
    n, m = B.shape
    noise_factor, initial_factor = np.linalg.cholesky(W), np.linalg.cholesky(S0)
    x = rng.normal(size=(episodes, n)) @ initial_factor.T
    total = np.zeros(episodes)
    for t in range(horizon):
        u = x @ K.T + rng.normal(size=(episodes, m)) * std
        total += gamma**t * (((x @ Q) * x).sum(-1) + ((u @ R) * u).sum(-1))
        x = x @ A.T + u @ B.T + rng.normal(size=(episodes, n)) @ noise_factor.T
    return total.mean(), total.std(ddof=1) / np.sqrt(episodes)


# The finite horizon compiled (with H = 1, `one_step`'s): the discounted tail beyond it
# is about γ^LONG = 0.5⁴⁵ ≈ 3e-14 of the infinite-horizon cost.
LONG = 45
HORIZONS = (None, LONG)


@functools.partial(jax.jit, static_argnames="horizon")
def evaluate(problem, K, std, horizon):
    """Everything of one horizon in one compiled program, shared by the tests."""
    value, autodiff = jax.value_and_grad(
        lambda k, s: exact.lqg_return(problem, k, s, horizon=horizon), argnums=(0, 1)
    )(K, std)
    return {
        "cost": -value,  # lqg_cost itself: test_vmap_over_gains_agrees_with_single_calls
        "return": value,
        "gradient": exact.lqg_gradient(problem, K, std, horizon=horizon),
        "autodiff": autodiff,
        "state_covariance": exact.lqg_state_covariance(problem, K, std, horizon=horizon),
        "value_matrix": exact.lqg_value_matrix(problem, K, horizon=horizon),
        "stable": exact.lqg_is_stable(problem, K),
    }


@jax.jit
def one_step(problem, K, std, baseline):
    """The H = 1 moments of both estimators, and the H = 1 cost and gradient."""
    return {
        "pathwise": exact.lqg_one_step_moments(problem, K, std, "pathwise"),
        "score_function": exact.lqg_one_step_moments(
            problem, K, std, "score_function", baseline=baseline
        ),
        "cost": exact.lqg_cost(problem, K, std, horizon=1),
        "gradient": exact.lqg_gradient(problem, K, std, horizon=1),
    }


@pytest.fixture(scope="module")
def problem_3x2():
    with jax.enable_x64(True):
        yield random_problem(3, 2, seed=0)


@pytest.fixture(scope="module")
def evaluated(problem_3x2):
    with jax.enable_x64(True):
        problem, K, std = problem_3x2
        yield {h: jax.tree.map(np.asarray, evaluate(problem, K, std, h)) for h in HORIZONS}


@pytest.mark.parametrize("horizon", [1, LONG])
def test_finite_horizon_cost_equals_two_numpy_recursions(problem_3x2, evaluated, horizon):
    problem, K, std = problem_3x2
    if horizon == 1:
        with jax.enable_x64(True):
            result = one_step(problem, K, std, 0.0)
    else:
        result = evaluated[horizon]
        np.testing.assert_allclose(result["return"], -result["cost"], rtol=1e-12)
    assert result["cost"].dtype == np.float64
    np.testing.assert_allclose(result["cost"], numpy_cost(problem, K, std, horizon), rtol=1e-10)
    np.testing.assert_allclose(
        result["cost"], numpy_cost_backward(problem, K, std, horizon), rtol=1e-10
    )


def test_cost_within_three_standard_errors_of_numpy_monte_carlo(problem_3x2, evaluated):
    problem, K, std = problem_3x2
    # 40000 episodes of LONG steps (fixed seed): SE ≈ 0.6 % of the mean here
    mean, se = numpy_monte_carlo(problem, K, std, horizon=LONG, episodes=40000, seed=1)
    assert abs(float(evaluated[LONG]["cost"]) - mean) < SINGLE_SE * se, (mean, se)


def test_infinite_horizon_is_the_limit_of_the_finite_ones(problem_3x2, evaluated):
    problem, K, std = problem_3x2
    infinite = evaluated[None]
    assert infinite["stable"]
    # the numpy series, truncated where (γ ρ(L)²)ᵗ is far below rounding
    np.testing.assert_allclose(infinite["cost"], numpy_cost(problem, K, std, LONG), rtol=1e-9)
    with jax.enable_x64(True):
        first = one_step(problem, K, std, 0.0)["cost"]
    gaps = infinite["cost"] - np.array([first, evaluated[LONG]["cost"]])
    assert gaps[0] > 0.5 * infinite["cost"] and abs(gaps[1]) < 1e-9 * infinite["cost"]
    for name in ("state_covariance", "value_matrix"):
        np.testing.assert_allclose(infinite[name], evaluated[LONG][name], rtol=1e-9)
    np.testing.assert_allclose(
        infinite["gradient"].flat(), evaluated[LONG]["gradient"].flat(), rtol=1e-9
    )


@pytest.mark.parametrize("horizon", [None, LONG])
def test_closed_form_gradient_equals_autodiff_of_the_closed_form_cost(evaluated, horizon):
    closed, autodiff = evaluated[horizon]["gradient"], evaluated[horizon]["autodiff"]
    np.testing.assert_allclose(closed.K, autodiff[0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(closed.std, autodiff[1], rtol=1e-9, atol=1e-12)
    assert np.linalg.norm(closed.K) > 1e-2 and np.linalg.norm(closed.std) > 1e-2


@pytest.mark.parametrize("horizon", [None, 1, LONG])
def test_closed_form_gradient_equals_finite_differences_of_the_numpy_recursion(
    problem_3x2, evaluated, horizon
):
    problem, K, std = problem_3x2
    if horizon == 1:
        with jax.enable_x64(True):
            closed = one_step(problem, K, std, 0.0)["gradient"]
    else:
        closed = evaluated[horizon]["gradient"]
    steps = LONG if horizon is None else horizon
    step = 1e-6
    theta = np.concatenate([K.ravel(), std])

    def numpy_return(flat):
        return -numpy_cost(problem, flat[: K.size].reshape(K.shape), flat[K.size :], steps)

    differences = np.array(
        [
            (numpy_return(theta + step * e) - numpy_return(theta - step * e)) / (2 * step)
            for e in np.eye(theta.size)
        ]
    )
    np.testing.assert_allclose(closed.flat(), differences, rtol=1e-6, atol=1e-6)


def test_environment_rollouts_within_three_standard_errors_of_the_exact_return(
    problem_3x2, evaluated
):
    """The world of `problem_3x2` built by pgjax.envs.make, rolled through LQG.step
    (float32) with u = Kx + σε for LONG steps, against its exact LONG-step return."""
    problem, K, std = problem_3x2
    env, params = envs.make(
        "LQG",
        A=problem.A,
        B=problem.B,
        Q=problem.Q,
        R=problem.R,
        noise_factor=np.linalg.cholesky(problem.W),
        initial_factor=np.linalg.cholesky(problem.initial_cov),
        discount=float(problem.discount),
        max_steps_in_episode=LONG,
    )
    assert (env.num_states, env.num_actions) == (3, 2)
    for built, given in zip(env.problem(params), problem, strict=True):
        np.testing.assert_allclose(built, given, rtol=1e-5, atol=1e-6)
    horizon, episodes = LONG, 8192
    reset = jax.jit(
        lambda key: jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, episodes), params)
    )
    step = jax.jit(
        lambda key, state, action: jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(key, episodes), state, action, params
        )
    )
    obs, state = reset(jax.random.key(0))
    rng = np.random.default_rng(0)
    returns = np.zeros(episodes)
    for t in range(horizon):  # the action noise is drawn here, the process noise by LQG
        action = np.asarray(obs, np.float64) @ K.T + std * rng.normal(size=(episodes, 2))
        obs, state, reward, terminated, truncated, _ = step(
            jax.random.key(t + 1), state, action.astype(np.float32)
        )
        assert not np.any(terminated) and np.all(np.asarray(truncated) == (t == horizon - 1))
        returns += params.discount**t * np.asarray(reward, np.float64)
    # 8192 episodes (fixed keys and seed): SE ≈ 1 % of the mean here
    mean, se = returns.mean(), returns.std(ddof=1) / np.sqrt(episodes)
    expected = float(evaluated[LONG]["return"])
    assert abs(mean - expected) < SINGLE_SE * se, (mean, se, expected)


# ------------------------------------------------------------- one-step estimator moments


def _single_sample_estimates(problem, K, std, baseline, x0, eps):
    """Per-sample gradient estimates by jax.grad of the sampled objectives (float64)."""
    Q, R = jnp.asarray(problem.Q), jnp.asarray(problem.R)

    def reward(theta, x, e):
        k, s = theta
        u = k @ x + s * e
        return -(x @ Q @ x + u @ R @ u)

    def surrogate(theta, x, e):  # log π(sg u | x) · sg(r − b)
        k, s = theta
        u = jax.lax.stop_gradient(k @ x + s * e)
        log_prob = jnp.sum(-0.5 * ((u - k @ x) / s) ** 2 - jnp.log(s))
        return log_prob * jax.lax.stop_gradient(reward(theta, x, e) - baseline)

    def flat(grads):
        return jnp.concatenate([grads[0].ravel(), grads[1]])

    theta = (jnp.asarray(K), jnp.asarray(std))
    pathwise = jax.vmap(lambda x, e: flat(jax.grad(reward)(theta, x, e)))(x0, eps)
    score = jax.vmap(lambda x, e: flat(jax.grad(surrogate)(theta, x, e)))(x0, eps)
    return pathwise, score


_estimates = jax.jit(_single_sample_estimates)


def _assert_moments_match(exact_moments, samples):
    samples = np.asarray(samples, np.float64)
    num = samples.shape[0]
    mean = samples.mean(0)
    mean_se = samples.std(0, ddof=1) / np.sqrt(num)
    assert np.all(np.abs(np.asarray(exact_moments.mean) - mean) < FAMILY_SE * mean_se)
    centred = samples - mean
    products = centred[:, :, None] * centred[:, None, :]
    covariance = products.sum(0) / (num - 1)
    covariance_se = products.std(0, ddof=1) / np.sqrt(num)
    assert np.all(
        np.abs(np.asarray(exact_moments.covariance) - covariance) < FAMILY_SE * covariance_se
    )


@pytest.mark.parametrize("baseline", [0.0, -3.0])
def test_one_step_moments_match_large_sample_moments(problem_3x2, baseline):
    with jax.enable_x64(True):
        problem, K, std = problem_3x2
        # 200000 draws (fixed seed) of (x₀, ε₀); every entry of the means and of the
        # 8 × 8 covariances within 4.5 of its standard error, estimated from the draws
        num = 200_000
        rng = np.random.default_rng(4)
        x0 = rng.multivariate_normal(np.zeros(3), problem.initial_cov, size=num)
        eps = rng.normal(size=(num, 2))
        pathwise, score = _estimates(problem, K, std, baseline, x0, eps)
        result = one_step(problem, K, std, baseline)
        _assert_moments_match(result["pathwise"], pathwise)
        _assert_moments_match(result["score_function"], score)


def test_one_step_means_are_the_exact_one_step_gradient(problem_3x2):
    with jax.enable_x64(True):
        problem, K, std = problem_3x2
        for baseline in (0.0, 2.5):
            results = one_step(problem, K, std, baseline)
            truth = results["gradient"].flat()  # the finite-horizon recursion with H = 1
            for result in (results["pathwise"], results["score_function"]):
                assert result.mean.shape == (K.size + std.size,)
                assert result.covariance.shape == (K.size + std.size,) * 2
                np.testing.assert_allclose(result.mean, truth, rtol=1e-10, atol=1e-12)
                assert np.linalg.eigvalsh(np.asarray(result.covariance)).min() > 0


# ---------------------------------------------------------------------- checks, jit, vmap


# vmapped, lqg_cost's solves and eigh are batched LAPACK kernels, some independent: in a
# process where they cannot deadlock XLA:CPU's scheduler (tests/sequential.py)
COSTS_VMAPPED = """
import jax, jax.numpy as jnp
from pgjax import exact
from tests.test_exact_lqg import random_problem
with jax.enable_x64(True):
    problem, K, std = random_problem(3, 2, seed=0)
    gains = jnp.stack([K, 0.9 * K, K + 0.05])
    costs = jax.jit(jax.vmap(exact.lqg_cost, in_axes=(None, 0, None)))(problem, gains, std)
    result = {"gains": gains, "costs": costs}
"""


def test_vmap_over_gains_agrees_with_single_calls(problem_3x2, evaluated):
    vmapped = sequential.run(COSTS_VMAPPED)
    with jax.enable_x64(True):
        problem, K, std = problem_3x2
        gains = jnp.stack([K, 0.9 * K, K + 0.05])  # all stabilising
        np.testing.assert_array_equal(vmapped["gains"], gains)  # the same problem there
        batched = vmapped["costs"]
        assert batched.dtype == np.float64
        for gain, cost in zip(gains, batched, strict=True):
            np.testing.assert_allclose(
                cost, -evaluate(problem, gain, std, None)["return"], rtol=1e-12
            )
        np.testing.assert_allclose(batched[0], evaluated[None]["cost"], rtol=1e-12)


def test_float32_stays_float32(problem_3x2):
    problem, K, std = problem_3x2
    as32 = [np.asarray(x, np.float32) for x in (*problem, K, std)]
    shapes = jax.eval_shape(  # traced, not compiled: the dtypes of every output
        lambda *x: evaluate(exact.LinearQuadraticGaussian(*x[:7]), x[7], x[8], None), *as32
    )
    assert {np.dtype(leaf.dtype) for leaf in jax.tree.leaves(shapes)} == {
        np.dtype(np.float32),
        np.dtype(bool),
    }


def test_unstable_gains_are_reported_not_silently_wrong(problem_3x2):
    with jax.enable_x64(True):
        problem, K, std = problem_3x2
        unstable = np.zeros_like(K)  # ρ(√γ A) = √0.5 · 1.6 > 1
        with pytest.raises(pgjax.InputError, match=r"lqg_cost: `K` must stabilise .*ρ = 1\.13"):
            exact.lqg_cost(problem, unstable, std)
        with pytest.raises(pgjax.InputError, match="lqg_gradient: `K` must stabilise"):
            exact.lqg_gradient(problem, unstable, std)
        # traced (under jit): +inf cost, NaN gradient, and the stability flag says why
        result = evaluate(problem, unstable, std, None)
        assert np.isposinf(result["cost"]) and np.isneginf(result["return"])
        assert np.all(np.isnan(result["gradient"].K)) and not bool(result["stable"])
        # a finite horizon has a finite cost whatever the gain
        assert np.isfinite(evaluate(problem, unstable, std, LONG)["cost"])


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_autodiff_at_an_unstable_gain_is_nan_not_zero(problem_3x2, dtype):
    # jnp.where(stable, cost, inf) alone differentiates to 0 at an unstable K: a
    # gradient step would then stand still instead of reporting the divergence
    with jax.enable_x64(dtype == np.float64):
        problem, K, std = problem_3x2
        problem = exact.LinearQuadraticGaussian(*(np.asarray(x, dtype) for x in problem))
        unstable, std = np.zeros_like(K, dtype), np.asarray(std, dtype)
        functions = {
            "lqg_return": lambda k, s: exact.lqg_return(problem, k, s),
            "lqg_cost": lambda k, s: exact.lqg_cost(problem, k, s),
            "lqg_state_covariance": lambda k, s: exact.lqg_state_covariance(problem, k, s)[0, 1],
            "lqg_value_matrix": lambda k, s: exact.lqg_value_matrix(problem, k)[1, 2] + 0 * s[0],
        }
        for name, fn in functions.items():
            for gradient in (jax.grad, lambda f, **kw: jax.jit(jax.grad(f, **kw))):
                grad_K, grad_std = gradient(fn, argnums=(0, 1))(unstable, std)
                assert grad_K.dtype == dtype, name
                assert np.all(np.isnan(grad_K)), (name, grad_K)
                if name != "lqg_value_matrix":  # P does not depend on σ
                    assert np.all(np.isnan(grad_std)), (name, grad_std)


@pytest.mark.parametrize(
    "call, message",
    [
        (
            lambda p, K, s: exact.lqg_cost(p, K.T, s),
            r"pgjax.exact.lqg_cost: `K` must be the gain shaped \[m, n\] = \(2, 3\), got \(3, 2\)",
        ),
        (lambda p, K, s: exact.lqg_cost(p, K, s[:1]), r"`std` must be σ shaped \[m\]"),
        (lambda p, K, s: exact.lqg_cost(p, K, -s), r"`std` must be finite and ≥ 0"),
        (lambda p, K, s: exact.lqg_cost(p, K, s, horizon=0), r"`horizon` must be at least 1"),
        (
            lambda p, K, s: exact.lqg_cost(p._replace(discount=np.float64(1.0)), K, s),
            r"`problem.discount` must lie in \[0, 1\) for the infinite horizon",
        ),
        (
            lambda p, K, s: exact.lqg_cost(p._replace(discount=np.float64(1.5)), K, s, horizon=3),
            r"`problem.discount` must lie in \[0, 1\]",
        ),
        (
            lambda p, K, s: exact.lqg_cost(p._replace(R=-p.R), K, s),
            r"`problem.R` must be positive definite",
        ),
        (
            lambda p, K, s: exact.lqg_cost(p._replace(Q=-p.Q), K, s),
            r"`problem.Q` must be positive semi-definite",
        ),
        (lambda p, K, s: exact.lqg_cost(p._replace(W=-p.W), K, s), r"`problem.W` must be"),
        (
            lambda p, K, s: exact.lqg_cost(p._replace(B=p.B[:2]), K, s),
            r"`problem.B` must be the input matrix shaped \[n, m\] with n = 3",
        ),
        (
            lambda p, K, s: exact.lqg_cost(p._replace(initial_cov=p.Q[:2]), K, s),
            r"`problem.initial_cov` must be Σ₀ shaped \[n, n\]",
        ),
        (
            lambda p, K, s: exact.lqg_cost(tuple(p), K, s),
            r"`problem` must be a LinearQuadraticGaussian",
        ),
        (lambda p, K, s: exact.lqg_cost(p, K.astype(int), s), r"`K` must have a floating dtype"),
        (
            lambda p, K, s: exact.lqg_one_step_moments(p, K, s, "reinforce"),
            r"`estimator` must be one of \('pathwise', 'score_function'\)",
        ),
        (
            lambda p, K, s: exact.lqg_one_step_moments(p, K, 0 * s, "score_function"),
            r"`std` must be finite and > 0",
        ),
        (
            lambda p, K, s: exact.lqg_one_step_moments(p, K, s, "pathwise", baseline=1.0),
            r"`baseline` must be None for the pathwise estimator",
        ),
        (
            lambda p, K, s: exact.lqg_one_step_moments(
                p, K, s, "score_function", baseline=np.ones(2)
            ),
            r"`baseline` must be a scalar",
        ),
    ],
)
def test_bad_input_is_one_named_error(problem_3x2, call, message):
    with jax.enable_x64(True):
        problem, K, std = problem_3x2
        with pytest.raises(pgjax.InputError, match=message):
            call(problem, K, std)


def test_shape_errors_are_raised_under_jit_too(problem_3x2):
    with jax.enable_x64(True):
        problem, K, std = problem_3x2
        with pytest.raises(pgjax.InputError, match=r"lqg_gradient: `K` must be the gain"):
            jax.jit(functools.partial(exact.lqg_gradient, problem))(K[:1], std)
