"""pgjax.variance.pathwise: the registry of pathwise, score-function and mixed estimators.

Checked against independent truths on the LQG world: each per-trajectory estimate against
a float64 numpy rollout of the same noise (central finite differences of the return for
the pathwise variants, with the cut pieces held at their values; the closed-form score
∇ log N(u; Kx, σ²) for the score functions); the estimators' means against the exact
finite-horizon gradient of pgjax.exact.lqg_gradient; and, at H = 1, their covariances
against the exact moments of pgjax.exact.lqg_one_step_moments.

One compiled program serves the first three tests (module fixture).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import pgjax
from pgjax.variance import pathwise

HORIZON, TRAJECTORIES, REPEATS = 4, 16, 256
GAIN, STD = np.array([[-0.8, -1.2]]), 0.5
NAMES = [
    "pathwise",
    "pathwise_truncated(1)",
    f"pathwise_truncated({HORIZON})",
    "pathwise_no_dynamics",
    "score_function",
    "score_function_baseline",
    "alpha_mixture(0.3)",
    "inverse_variance_mixture",
]


def _theta():
    return {
        "K": jnp.asarray(GAIN, jnp.float32),
        "log_std": jnp.log(jnp.full((1,), STD, jnp.float32)),
    }


def _flat(tree) -> np.ndarray:
    """``[..., D]`` over θ in ravel order (K row-major, then log σ), leading axes kept."""
    leaves = [np.asarray(tree["K"]), np.asarray(tree["log_std"])]
    lead = leaves[1].shape[:-1]
    return np.concatenate([x.reshape(*lead, -1) for x in leaves], axis=-1).astype(np.float64)


@pytest.fixture(scope="module")
def lqg():
    problem = pathwise.lqg_problem()
    theta = _theta()
    gradients = pathwise.per_sample_gradients(problem, HORIZON, NAMES)
    combine = pathwise.combine(HORIZON, NAMES)  # what estimators()' Family computes

    def one(key):
        samples = gradients(key, theta, TRAJECTORIES)
        return (
            pathwise.trajectories(problem, key, TRAJECTORIES, HORIZON),
            samples,
            combine(samples),
        )

    keys = jax.random.split(jax.random.key(7), REPEATS)
    noise, samples, estimates = jax.jit(jax.vmap(one))(keys)
    return problem, theta, noise, samples, estimates


# ------------------------------------------------------------- an independent rollout


def _numpy_rollout(
    problem, K, log_std, x0, eps, w, reference=None, *, truncation=None, dynamics=True
):
    """Σₜ γᵗ rₜ of one trajectory in float64, and its states. With `reference` (the states
    of the unperturbed rollout) the pieces the estimator cuts are those constants: the
    state at t = k, 2k, … (`truncation`), or the step's state everywhere (not `dynamics`)."""
    p = problem.env.problem(problem.env_params)
    A, B, Q, R = (np.asarray(m, np.float64) for m in (p.A, p.B, p.Q, p.R))
    gamma, sigma = problem.gamma, np.exp(log_std)
    x, total, states = x0, 0.0, []
    for t in range(eps.shape[0]):
        if reference is not None and truncation is not None and t > 0 and t % truncation == 0:
            x = reference[t]
        states.append(x)
        u = K @ x + sigma * eps[t]
        held = x if (dynamics or reference is None) else reference[t]
        total += gamma**t * -(held @ Q @ held + u @ R @ u)
        x = A @ held + B @ u + w[t]
    return total, np.array(states)


def _finite_differences(problem, x0, eps, w, **cut) -> np.ndarray:
    """[∂/∂K, ∂/∂log σ] of the numpy return by central differences (h = 1e-6)."""
    point = np.concatenate([GAIN.ravel(), [math.log(STD)]])
    _, states = _numpy_rollout(problem, GAIN, math.log(STD), x0, eps, w)

    def value(v):
        return _numpy_rollout(problem, v[:2].reshape(1, 2), v[2:], x0, eps, w, states, **cut)[0]

    h = 1e-6
    return np.array([(value(point + h * e) - value(point - h * e)) / (2 * h) for e in np.eye(3)])


def _numpy_scores(problem, x0, eps, w) -> tuple[np.ndarray, np.ndarray]:
    """Per-step scores [ε xᵀ/σ, ε² − 1] ``[H, 3]`` and discounted rewards-to-go ``[H]``."""
    _, states = _numpy_rollout(problem, GAIN, math.log(STD), x0, eps, w)
    p = problem.env.problem(problem.env_params)
    Q, R = np.asarray(p.Q, np.float64), np.asarray(p.R, np.float64)
    scores, rewards = [], []
    for t, x in enumerate(states):
        u = GAIN @ x + STD * eps[t]
        rewards.append(problem.gamma**t * -(x @ Q @ x + u @ R @ u))
        scores.append(np.concatenate([(eps[t, 0] * x) / STD, [eps[t, 0] ** 2 - 1.0]]))
    to_go = np.cumsum(np.array(rewards)[::-1])[::-1]
    return np.array(scores), to_go


def test_per_trajectory_estimates_equal_an_independent_float64_rollout(lqg):
    problem, _, noise, samples, estimates = lqg
    # repeat 0's trajectories: s₀ [n, 2], ε [n, H, 1], w [n, H, 2] (their batch of 1 dropped)
    x0, eps, w = (
        np.asarray(a[0], np.float64)[:, 0] if i == 0 else np.asarray(a[0], np.float64)[:, :, 0]
        for i, a in enumerate(noise)
    )
    first = jax.tree.map(lambda x: x[0], samples)  # repeat 0's n trajectories
    cuts = {
        "pathwise": {},
        "pathwise_truncated(1)": {"truncation": 1},
        f"pathwise_truncated({HORIZON})": {"truncation": HORIZON},
        "pathwise_no_dynamics": {"dynamics": False},
    }
    for component, cut in cuts.items():
        expected = np.stack(
            [_finite_differences(problem, x0[i], eps[i], w[i], **cut) for i in range(TRAJECTORIES)]
        )
        got = _flat(first[component])
        np.testing.assert_allclose(
            got, expected, rtol=1e-3, atol=1e-3 * np.abs(expected).max(), err_msg=str(component)
        )
    scored = [_numpy_scores(problem, x0[i], eps[i], w[i]) for i in range(TRAJECTORIES)]
    to_go = np.stack([g for _, g in scored])  # [n, H]
    loo = (to_go.sum(axis=0) - to_go) / (TRAJECTORIES - 1)
    plain = np.stack([s.T @ g for s, g in scored])
    baseline = np.stack([s.T @ (g - b) for (s, g), b in zip(scored, loo, strict=True)])
    for name, expected in (("score_function", plain), ("score_function_baseline", baseline)):
        got = _flat(first[name])
        np.testing.assert_allclose(
            got, expected, rtol=1e-3, atol=1e-3 * np.abs(expected).max(), err_msg=name
        )
    # the estimates: means, and the mixtures of the means (α from the paired samples)
    pw, sfb = _flat(first["pathwise"]), _flat(first["score_function_baseline"])
    cpw, csf = pw - pw.mean(0), sfb - sfb.mean(0)
    alpha = np.clip((np.sum(csf * csf) - np.sum(cpw * csf)) / np.sum((cpw - csf) ** 2), 0.0, 1.0)
    expected = {
        "pathwise": pw.mean(0),
        "score_function_baseline": sfb.mean(0),
        f"pathwise_truncated({HORIZON})": pw.mean(0),
        "alpha_mixture(0.3)": 0.3 * pw.mean(0) + 0.7 * sfb.mean(0),
        "inverse_variance_mixture": alpha * pw.mean(0) + (1 - alpha) * sfb.mean(0),
    }
    for name, value in expected.items():
        got = _flat(jax.tree.map(lambda x: x[0], estimates[name]))
        np.testing.assert_allclose(
            got, value, rtol=1e-4, atol=1e-4 * np.abs(value).max(), err_msg=name
        )
    assert 0.0 < alpha < 1.0  # an interior weight: the mixture is not one of its parts


def test_pathwise_truncated_at_the_horizon_is_the_full_pathwise_gradient(lqg):
    _, _, _, samples, estimates = lqg
    np.testing.assert_allclose(
        _flat(samples[f"pathwise_truncated({HORIZON})"]),
        _flat(samples["pathwise"]),
        rtol=1e-6,
        atol=1e-6,
    )
    np.testing.assert_allclose(
        _flat(estimates[f"pathwise_truncated({HORIZON})"]),
        _flat(estimates["pathwise"]),
        rtol=1e-6,
        atol=1e-6,
    )


def test_unbiased_estimators_agree_with_the_exact_gradient_and_biased_ones_do_not(lqg):
    problem, theta, _, _, estimates = lqg
    exact, direct = jax.jit(
        lambda th: (  # one program, not op-by-op dispatch
            ravel_pytree(pathwise.exact_gradient(problem, th, HORIZON))[0],
            pgjax.exact.lqg_gradient(
                problem.env.problem(problem.env_params), GAIN, STD, horizon=HORIZON
            ),
        )
    )(theta)
    # the chain rule for log σ, checked against lqg_gradient directly
    np.testing.assert_allclose(
        exact, np.concatenate([np.ravel(direct.K), STD * np.asarray(direct.std)]), rtol=1e-6
    )
    exact = np.asarray(exact, np.float64)
    # each of the 256 estimates (n = 16 trajectories) is independent: the mean's SE is
    # std/√256 per component. 3 SE per component as a bound, Bonferroni-widened to a 1%
    # family-wise false-alarm rate over the 4 estimators × 3 components (z = 3.34).
    z = 3.34
    for name in ("pathwise", "score_function", "score_function_baseline", "alpha_mixture(0.3)"):
        values = _flat(estimates[name])
        mean, se = values.mean(0), values.std(0, ddof=1) / math.sqrt(REPEATS)
        assert np.all(np.abs(mean - exact) <= z * se), (name, mean, exact, se)
    # the test's power: the biased cuts are told apart at the same sample size
    for name in ("pathwise_truncated(1)", "pathwise_no_dynamics"):
        values = _flat(estimates[name])
        mean, se = values.mean(0), values.std(0, ddof=1) / math.sqrt(REPEATS)
        assert np.any(np.abs(mean - exact) > 10 * se), (name, mean, exact, se)
    # and the pathwise estimate's own error is small next to the gradient
    pw = _flat(estimates["pathwise"])
    assert np.linalg.norm(pw.std(0, ddof=1) / math.sqrt(REPEATS)) < 0.05 * np.linalg.norm(exact)


def test_one_step_covariances_match_the_exact_moments():
    problem = pathwise.lqg_problem()
    theta = _theta()
    n = 20_000
    names = ("pathwise", "score_function")
    exact_problem = problem.env.problem(problem.env_params)
    gradients, exact = jax.jit(
        lambda key: (  # one program, not op-by-op dispatch
            pathwise.per_sample_gradients(problem, 1, names)(key, theta, n),
            {
                name: pgjax.exact.lqg_one_step_moments(exact_problem, GAIN, STD, name)
                for name in names
            },
        )
    )(jax.random.key(3))
    jacobian = np.array([1.0, 1.0, STD])  # ∂/∂log σ = σ ∂/∂σ
    for name in names:
        moments = exact[name]
        mean = np.asarray(moments.mean, np.float64) * jacobian
        covariance = np.asarray(moments.covariance, np.float64) * np.outer(jacobian, jacobian)
        samples = _flat(gradients[name])
        centred = samples - samples.mean(0)
        products = centred[:, :, None] * centred[:, None, :]  # [n, D, D]
        sample_cov = products.sum(0) / (n - 1)
        # the SE of each covariance entry from the spread of its products; the mean's SE
        # from the samples' own spread: 4 SE each (21 comparisons per estimator)
        cov_se = products.std(0, ddof=1) / math.sqrt(n)
        mean_se = samples.std(0, ddof=1) / math.sqrt(n)
        assert np.all(np.abs(samples.mean(0) - mean) <= 4 * mean_se), name
        assert np.all(np.abs(sample_cov - covariance) <= 4 * cov_se), (name, sample_cov, covariance)
        # a test that can fail: the SEs are small next to the variances compared
        assert np.all(cov_se.diagonal() < 0.2 * covariance.diagonal()), name


# ------------------------------------------------------------------ names and problems


@pytest.mark.parametrize(
    "names,message",
    [
        (["pathwise", "nope"], "unknown 'nope'"),
        (["pathwise_truncated(0)"], "at least 1"),
        (["alpha_mixture(1.5)"], "in [0, 1]"),
        (["alpha_mixture(x)"], "in [0, 1]"),
        (["pathwise", "pathwise"], "more than once"),
        ([], "no estimator"),
    ],
)
def test_bad_names_are_refused_with_a_reason(names, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("(", r"\(")):
        pathwise.check_names(names)


def test_problems_that_cannot_be_compared_are_refused():
    with pytest.raises(ValueError, match="discrete action space"):
        pathwise.problem("CartPole-v1")
    pendulum = pathwise.problem("Pendulum-v1", hidden=(4,))
    with pytest.raises(ValueError, match="episode length 200"):
        pathwise.estimators(pendulum, 201)
    gradients = pathwise.per_sample_gradients(
        pathwise.lqg_problem(), 2, ["inverse_variance_mixture"]
    )
    with pytest.raises(ValueError, match="at least 2 trajectories"):
        gradients(jax.random.key(0), _theta(), 1)
    assert pathwise.is_name("pathwise_truncated(3)") and not pathwise.is_name("gae(0.95)")
