"""pathwise.py against float64 numpy loops, finite differences and exact LQG expectations.

The truths: a linear system x' = A x + b u + w with reward −(xᵀ diag(q) x + R u²) and the
linear-Gaussian policy u = gᵀx + σε, written once more as a plain numpy loop; central
finite differences of that loop's return (and of its variants with frozen states) for
the pathwise gradients; the closed-form expected return of the linear-Gaussian system
(mean and second moment propagated exactly) for unbiasedness; explicit Jacobians for the
deterministic policy gradient; numpy sample covariances for the mixtures. float64 tests
switch x64 on inside the test only.
"""

import functools
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from pgjax import InputError
from pgjax.estimators import pathwise
from tests.estimators import assert_input_error

# ------------------------------------------------------------------- the linear system

H, B, GAMMA, R_COST = 4, 3, 0.9, 0.2
SYSTEMS = {  # n → (A, b, q, gain); gᵀb ≠ 0, so a_t reaches a_{t+1} through the state
    1: (np.array([[0.9]]), np.array([0.7]), np.array([1.0]), np.array([-0.4])),
    2: (
        np.array([[0.9, 0.3], [-0.2, 0.8]]),
        np.array([0.5, 1.0]),
        np.array([1.0, 0.5]),
        np.array([-0.3, 0.4]),
    ),
}
LOG_STD = np.log(0.5)


class LinearSystem:
    """The jax policy and step of one system (one object per n: shared compilations)."""

    def __init__(self, n):
        self.n = n
        self.A, self.b, self.q, self.gain = SYSTEMS[n]

    def policy(self, params, x):
        return (x @ params["gain"])[..., None], jnp.exp(params["log_std"])

    def step(self, x, u, w):
        # fresh constants in the state's dtype each trace (the tests switch x64 on and off)
        A, b, q = (np.asarray(c, x.dtype) for c in (self.A, self.b, self.q))
        reward = -(jnp.sum(q * x**2, axis=-1) + R_COST * u[..., 0] ** 2)
        return x @ A.T + u * b + w, reward

    def params(self, theta=None):
        theta = self.theta0() if theta is None else theta
        return {"gain": jnp.asarray(theta[:-1]), "log_std": jnp.asarray(theta[-1])}

    def theta0(self):
        return np.concatenate([self.gain, [LOG_STD]])


ENVS = {n: LinearSystem(n) for n in SYSTEMS}


def flat(grads):
    return np.concatenate([np.ravel(grads["gain"]), np.ravel(grads["log_std"])])


def inputs(n, seed=0, batch=(B,), horizon=H):
    rng = np.random.default_rng(seed)
    x0 = rng.normal(size=batch + (n,))
    eps = rng.normal(size=(horizon,) + batch + (1,))
    w = 0.1 * rng.normal(size=(horizon,) + batch + (n,))
    return x0, eps, w


def numpy_rollout(env, theta, x0, eps, w, *, frozen_times=(), nominal=None, freeze_dynamics=False):
    """The rollout as a float64 numpy loop over t (batch vectorized).

    `frozen_times`: at those t the state is replaced by `nominal[t]` (the states of the
    unperturbed rollout); `freeze_dynamics`: the step's state argument (dynamics and
    reward) is `nominal[t]` while the policy sees the live state.
    """
    gain, sigma = np.asarray(theta[:-1]), np.exp(theta[-1])
    x = np.array(x0, np.float64)
    states, rewards, actions, log_probs = [], [], [], []
    for t in range(eps.shape[0]):
        if t in frozen_times:
            x = nominal[t].copy()
        states.append(x.copy())
        mean = x @ gain
        u = mean + sigma * eps[t, ..., 0]
        x_step = nominal[t] if freeze_dynamics else x
        rewards.append(-(np.sum(env.q * x_step**2, axis=-1) + R_COST * u**2))
        actions.append(u)
        log_probs.append(-0.5 * ((u - mean) / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi))
        x = x_step @ env.A.T + np.outer(u, env.b).reshape(x.shape) + w[t]
    states.append(x)
    return (np.array(rewards), np.array(actions), np.array(log_probs), np.array(states))


def numpy_return(rewards, gamma=GAMMA):
    weights = gamma ** np.arange(rewards.shape[0])
    return np.mean(np.tensordot(weights, rewards, axes=1))


def central_differences(f, theta, h=1e-6):
    return np.array([(f(theta + h * e) - f(theta - h * e)) / (2 * h) for e in np.eye(theta.size)])


# Shared compiled functions (the env's policy and step are static).
rollout = jax.jit(
    pathwise.reparameterized_rollout,
    static_argnames=("policy", "step", "truncation", "dynamics_gradient", "pathwise"),
)
alpha_of = jax.jit(pathwise.inverse_variance_alpha, static_argnames=("paired",))
mixture = jax.jit(pathwise.alpha_mixture)


def _call(f, env, params, x0, eps, w, **kw):
    return f(
        policy=env.policy,
        step=env.step,
        params=params,
        state=x0,
        action_noise=eps,
        env_inputs=w,
        **kw,
    )


VARIANTS = {  # name → (truncation, dynamics_gradient)
    "full": (None, True),
    "truncation_1": (1, True),
    "truncation_2": (2, True),
    "truncation_H": (H, True),
    "no_dynamics_gradient": (None, False),
}
PER_STEP_BASELINE = np.random.default_rng(9).normal(size=(H, B))
BASELINES = {"none": None, "constant": -2.0, "per_step": PER_STEP_BASELINE}


@functools.cache
def float64_results(n):
    """Everything the float64 tests of system n compare, from one compiled program."""
    env = ENVS[n]
    x0, eps, w = inputs(n, seed=n)

    def everything(params, x0, eps, w):
        out = {"rollout": _call(pathwise.reparameterized_rollout, env, params, x0, eps, w)}
        for name, (truncation, dynamics_gradient) in VARIANTS.items():
            out[name] = _call(
                pathwise.pathwise_gradient,
                env,
                params,
                x0,
                eps,
                w,
                gamma=GAMMA,
                truncation=truncation,
                dynamics_gradient=dynamics_gradient,
            )[0]
        for name, baseline in BASELINES.items():
            out[f"score_{name}"] = _call(
                pathwise.rollout_score_function_gradient,
                env,
                params,
                x0,
                eps,
                w,
                gamma=GAMMA,
                baseline=baseline,
            )[0]
        out["held"] = _call(
            pathwise.reparameterized_rollout, env, params, x0, eps, w, pathwise=False
        )
        out["held_reward_grad"] = jax.grad(
            lambda p: jnp.sum(
                _call(pathwise.reparameterized_rollout, env, p, x0, eps, w, pathwise=False).rewards
            )
        )(params)
        # one batch entry at a time, batch shape ()
        out["singles"] = jax.vmap(
            lambda x, e, ww: _call(pathwise.pathwise_gradient, env, params, x, e, ww, gamma=GAMMA)[
                0
            ],
            in_axes=(0, 1, 1),
        )(x0, eps, w)
        return out

    with jax.enable_x64(True):
        return jax.device_get(jax.jit(everything)(env.params(), x0, eps, w))


# ------------------------------------------------------------------------ the rollout


@pytest.mark.parametrize("n", [1, 2])
def test_rollout_matches_the_numpy_loop_in_float64(n):
    env = ENVS[n]
    x0, eps, w = inputs(n, seed=n)
    got = float64_results(n)["rollout"]
    rewards, actions, log_probs, states = numpy_rollout(env, env.theta0(), x0, eps, w)
    assert got.rewards.shape == (H, B) and got.actions.shape == (H, B, 1)
    assert got.rewards.dtype == np.float64
    np.testing.assert_allclose(got.rewards, rewards, rtol=1e-12)
    np.testing.assert_allclose(got.actions[..., 0], actions, rtol=1e-12)
    np.testing.assert_allclose(got.log_probs, log_probs, rtol=1e-12)
    np.testing.assert_allclose(got.final_state, states[-1], rtol=1e-12)


def test_rollout_matches_the_numpy_loop_in_float32():
    env = ENVS[2]
    x0, eps, w = (x.astype(np.float32) for x in inputs(2))
    got = _call(rollout, env, env.params(env.theta0().astype(np.float32)), x0, eps, w)
    rewards, actions, log_probs, states = numpy_rollout(env, env.theta0(), x0, eps, w)
    assert got.rewards.dtype == np.float32 and got.log_probs.dtype == np.float32
    for value, want in [
        (got.rewards, rewards),
        (got.actions[..., 0], actions),
        (got.log_probs, log_probs),
        (got.final_state, states[-1]),
    ]:
        np.testing.assert_allclose(value, want, rtol=1e-5, atol=1e-5)


def test_rollout_is_one_scan_over_the_horizon():
    env = ENVS[2]
    x0, eps, w = inputs(2)
    jaxpr = jax.make_jaxpr(
        lambda p: pathwise.reparameterized_rollout(
            env.policy, env.step, p, x0, eps, w, truncation=2
        )
    )(env.params())
    scans = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"]
    assert len(scans) == 1 and scans[0].params["length"] == H
    assert all(e.primitive.name != "while" for e in jaxpr.jaxpr.eqns)


def test_rollout_under_vmap_equals_the_batched_rollout():
    env = ENVS[2]
    x0, eps, w = (x.astype(np.float32) for x in inputs(2))
    params = env.params(env.theta0().astype(np.float32))
    batched = _call(rollout, env, params, x0, eps, w)
    one = jax.jit(
        jax.vmap(
            lambda x, e, ww: pathwise.reparameterized_rollout(
                env.policy, env.step, params, x, e, ww
            ),
            in_axes=(0, 1, 1),
            out_axes=pathwise.Rollout(1, 1, 1, 0),
        )
    )(x0, eps, w)
    for got, want in zip(one, batched, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-6)


def test_log_probs_stay_exact_for_a_tiny_std_in_float32():
    # σ = 1e-6 with |μ| ≈ 1: (μ + σε) − μ in float32 would lose z = ε entirely.
    env = ENVS[2]
    x0, eps, w = (x.astype(np.float32) for x in inputs(2))
    theta = np.concatenate([env.gain, [np.log(1e-6)]]).astype(np.float32)
    got = _call(rollout, env, env.params(theta), 3 * x0, eps, w)
    want = -0.5 * eps[..., 0].astype(np.float64) ** 2 - np.log(1e-6) - 0.5 * np.log(2 * np.pi)
    assert np.all(np.isfinite(got.log_probs))
    np.testing.assert_allclose(got.log_probs, want, rtol=1e-6)


@pytest.mark.parametrize("n", [1, 2])
def test_pathwise_false_holds_the_actions(n):
    results = float64_results(n)
    np.testing.assert_allclose(results["held"].actions, results["rollout"].actions, rtol=1e-12)
    np.testing.assert_allclose(results["held"].log_probs, results["rollout"].log_probs, rtol=1e-12)
    np.testing.assert_array_equal(flat(results["held_reward_grad"]), 0.0)


# ------------------------------------------------------------- pathwise gradients


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_pathwise_gradient_equals_finite_differences_of_the_numpy_return(n, variant):
    # truncation=k: the numpy states at t = k, 2k, … are frozen at their nominal values;
    # no dynamics gradient: the step's state argument is frozen, the policy's is not.
    truncation, dynamics_gradient = VARIANTS[variant]
    env = ENVS[n]
    x0, eps, w = inputs(n, seed=n)
    theta0 = env.theta0()
    *_, nominal = numpy_rollout(env, theta0, x0, eps, w)
    frozen = () if truncation is None else tuple(range(truncation, H, truncation))

    def numpy_objective(theta):
        rewards, *_ = numpy_rollout(
            env,
            theta,
            x0,
            eps,
            w,
            frozen_times=frozen,
            nominal=nominal,
            freeze_dynamics=not dynamics_gradient,
        )
        return numpy_return(rewards)

    want = central_differences(numpy_objective, theta0)
    np.testing.assert_allclose(flat(float64_results(n)[variant]), want, rtol=1e-6, atol=1e-8)
    if truncation == 1 or not dynamics_gradient:  # the cut is not a no-op here
        full = central_differences(
            lambda th: numpy_return(numpy_rollout(env, th, x0, eps, w)[0]), theta0
        )
        assert np.max(np.abs(full - want)) > 1e-2


@pytest.mark.parametrize("n", [1, 2])
def test_a_scalar_batch_works_and_the_gradient_is_the_batch_mean(n):
    results = float64_results(n)
    np.testing.assert_allclose(
        flat(results["full"]),
        np.mean(
            np.concatenate(
                [results["singles"]["gain"], results["singles"]["log_std"][:, None]], axis=1
            ),
            axis=0,
        ),
        rtol=1e-12,
    )


def _numpy_score_gradient(env, theta, x0, eps, w, gamma, baseline):
    """Σₜ ∇ log π(uₜ|xₜ) (Σ_{t'≥t} γ^{t'} r_{t'} − bₜ), batch mean; the scores written out:
    ∂/∂g = (u − gᵀx) x / σ², ∂/∂log σ = ((u − gᵀx)/σ)² − 1."""
    rewards, actions, _, states = numpy_rollout(env, theta, x0, eps, w)
    gain, sigma = theta[:-1], np.exp(theta[-1])
    weights = np.cumprod(np.concatenate([[1.0], np.full(H - 1, gamma)]))
    total = np.zeros(theta.size)
    for i in range(x0.shape[0]):
        for t in range(H):
            to_go = sum(weights[k] * rewards[k, i] for k in range(t, H))
            to_go -= baseline if np.ndim(baseline) == 0 else baseline[t, i]
            x, u = states[t, i], actions[t, i]
            z = (u - x @ gain) / sigma
            score = np.concatenate([z / sigma * x, [z**2 - 1]])
            total += score * to_go
    return total / x0.shape[0]


@pytest.mark.parametrize("n", [1, 2])
@pytest.mark.parametrize("baseline", list(BASELINES))
def test_score_function_gradient_matches_the_numpy_formula(n, baseline):
    env = ENVS[n]
    x0, eps, w = inputs(n, seed=n)
    b = BASELINES[baseline]
    want = _numpy_score_gradient(env, env.theta0(), x0, eps, w, GAMMA, 0.0 if b is None else b)
    np.testing.assert_allclose(flat(float64_results(n)[f"score_{baseline}"]), want, rtol=1e-10)


def test_objectives_match_numpy_with_per_step_discounts():
    rng = np.random.default_rng(4)
    rewards, log_probs = rng.normal(size=(5, 2)), rng.normal(size=(5, 2))
    gamma = rng.uniform(0.0, 1.0, size=(5, 2))
    gamma[2, 0] = 0.0
    baseline = rng.normal(size=(5, 2))
    want_return = np.zeros(2)
    want_surrogate = np.zeros(2)
    for i in range(2):
        weight = [np.prod(gamma[:t, i]) for t in range(5)]
        want_return[i] = sum(weight[t] * rewards[t, i] for t in range(5))
        for t in range(5):
            to_go = sum(weight[k] * rewards[k, i] for k in range(t, 5)) - baseline[t, i]
            want_surrogate[i] += log_probs[t, i] * to_go

    def everything(rewards, log_probs, gamma, baseline):
        got_return = pathwise.pathwise_objective(rewards, gamma=gamma)
        got_surrogate = pathwise.score_function_objective(
            log_probs, rewards, gamma=gamma, baseline=baseline
        )
        # the surrogate's gradient flows to the log-probs only
        d_rewards, d_log_probs = jax.grad(
            lambda r, lp: jnp.sum(pathwise.score_function_objective(lp, r, gamma=gamma)),
            argnums=(0, 1),
        )(rewards, log_probs)
        d_gamma = jax.grad(lambda g: jnp.sum(pathwise.pathwise_objective(rewards, gamma=g)))(0.0)
        return got_return, got_surrogate, d_rewards, d_log_probs, d_gamma

    with jax.enable_x64(True):
        got_return, got_surrogate, d_rewards, d_log_probs, d_gamma = jax.jit(everything)(
            rewards, log_probs, gamma, baseline
        )
    np.testing.assert_allclose(got_return, want_return, rtol=1e-12)
    np.testing.assert_allclose(got_surrogate, want_surrogate, rtol=1e-12)
    np.testing.assert_array_equal(d_rewards, 0.0)
    assert np.all(np.isfinite(d_log_probs))
    np.testing.assert_allclose(d_gamma, np.sum(rewards[1]), rtol=1e-12)  # d/dγ Σ γᵗ rₜ at 0


# --------------------------------------------------------------------- unbiasedness

W_STD = np.array([0.3, 0.2])
UNBIASED_H, UNBIASED_N = 3, 4000
X0 = np.array([1.0, -0.5])


def exact_expected_return(theta, horizon=UNBIASED_H, gamma=GAMMA):
    """E[Σₜ γᵗ rₜ] of the linear-Gaussian system from x₀, propagating S = E[x xᵀ]:
    E[rₜ] = −(tr(diag(q) S) + R (gᵀSg + σ²)), S ← (A + bgᵀ)S(A + bgᵀ)ᵀ + σ²bbᵀ + W."""
    A, b, q, _ = SYSTEMS[2]
    gain, sigma = theta[:-1], np.exp(theta[-1])
    S, total = np.outer(X0, X0), 0.0
    for t in range(horizon):
        total += gamma**t * -(np.sum(q * np.diag(S)) + R_COST * (gain @ S @ gain + sigma**2))
        closed = A + np.outer(b, gain)
        S = closed @ S @ closed.T + sigma**2 * np.outer(b, b) + np.diag(W_STD**2)
    return total


def exact_gradient():
    """∇θ of the exact expected return, by central differences of the closed form."""
    return central_differences(exact_expected_return, ENVS[2].theta0(), h=1e-5)


UNBIASED_RUNS = {  # name → (estimator, keywords)
    "pathwise": (pathwise.pathwise_gradient, {}),
    "score": (pathwise.rollout_score_function_gradient, {}),
    "score_baseline": (pathwise.rollout_score_function_gradient, {"baseline": -1.5}),
    "truncated": (pathwise.pathwise_gradient, {"truncation": 1}),
}


@functools.cache
def _per_sample_gradients():
    """Per-trajectory gradients ``[n, 3]`` of each estimator, from one compiled program."""
    env = ENVS[2]

    def run(key):
        k1, k2 = jax.random.split(key)
        eps = jax.random.normal(k1, (UNBIASED_N, UNBIASED_H, 1))
        w = jax.random.normal(k2, (UNBIASED_N, UNBIASED_H, 2)) * W_STD
        params, x0 = env.params(), jnp.asarray(X0)
        out = {}
        for name, (estimator, kw) in UNBIASED_RUNS.items():
            tree = jax.vmap(
                lambda e, ww, f=estimator, kw=kw: f(
                    env.policy, env.step, params, x0, e, ww, gamma=GAMMA, **kw
                )[0]
            )(eps, w)
            out[name] = jnp.concatenate([tree["gain"], tree["log_std"][:, None]], axis=1)
        return out

    with jax.enable_x64(True):
        return jax.device_get(jax.jit(run)(jax.random.PRNGKey(0)))


@pytest.mark.parametrize("estimator", ["pathwise", "score", "score_baseline"])
def test_estimators_are_unbiased_for_the_exact_linear_gaussian_gradient(estimator):
    # n = 4000 trajectories (fixed key 0) of H = 3 steps; the standard errors are about
    # 0.03–0.04 (pathwise) and 0.17–0.24 (score function) against a gradient of size
    # 1.2–2.8, and each component must lie within 3 of them of the exact value.
    truth = exact_gradient()
    samples = _per_sample_gradients()[estimator]
    mean = samples.mean(axis=0)
    se = samples.std(axis=0, ddof=1) / np.sqrt(UNBIASED_N)
    assert np.all(se < 0.2 * np.abs(truth)), (se, truth)  # the test has power
    assert np.all(np.abs(mean - truth) < 3 * se), (mean, truth, se)


def test_the_unbiasedness_check_detects_the_bias_of_truncation():
    truth = exact_gradient()
    samples = _per_sample_gradients()["truncated"]
    se = samples.std(axis=0, ddof=1) / np.sqrt(UNBIASED_N)
    assert np.all(np.abs(samples.mean(axis=0) - truth) > 10 * se)


def test_mixtures_with_inverse_variance_alpha_are_unbiased_and_less_variable():
    samples = _per_sample_gradients()
    pw, sf = samples["pathwise"], samples["score"]
    half = UNBIASED_N // 2
    truth = exact_gradient()
    # independent estimates: pathwise from one half of the trajectories, score function
    # from the other; α* then minimizes the variance of the mixture
    alpha = float(alpha_of(pw[:half], sf[half:]))
    mixed = np.asarray(mixture(pw[:half], sf[half:], alpha=alpha))
    se = mixed.std(axis=0, ddof=1) / np.sqrt(half)
    assert 0.5 < alpha < 1.0
    assert np.all(np.abs(mixed.mean(axis=0) - truth) < 3 * se), (mixed.mean(0), truth, se)
    assert np.sum(mixed.var(axis=0)) < np.sum(pw[:half].var(axis=0))
    # paired estimates (the same trajectories): α from the first half, judged on the other
    paired = float(alpha_of(pw[:half], sf[:half], paired=True))
    mixed = np.asarray(mixture(pw[half:], sf[half:], alpha=paired))
    se = mixed.std(axis=0, ddof=1) / np.sqrt(half)
    assert np.all(np.abs(mixed.mean(axis=0) - truth) < 3 * se), (mixed.mean(0), truth, se)
    assert np.sum(mixed.var(axis=0)) <= np.sum(pw[half:].var(axis=0)) * (1 + 1e-5)
    assert np.sum(mixed.var(axis=0)) < np.sum(sf[half:].var(axis=0))


# ---------------------------------------------------------- deterministic policy gradient

D_STATE, D_ACTION, NB = 3, 2, 5


def _dpg_data(seed=0):
    rng = np.random.default_rng(seed)
    W = rng.normal(size=(D_ACTION, D_STATE))
    states = rng.normal(size=(NB, D_STATE))
    K = rng.normal(size=(D_ACTION, D_STATE))
    M = np.diag([1.0, 0.5])
    return W, states, K, M


def test_dpg_loss_gradient_is_the_mean_of_jacobian_times_action_gradient():
    # μ_W(s) = W s, Q(s, a) = −(a − Ks)ᵀM(a − Ks): ∇ₐQ = −2M(a − Ks); ∂μₐ/∂W_ij = δₐᵢ sⱼ,
    # so −∇_W L = mean_b ∇ₐQ(s_b, μ(s_b)) s_bᵀ.
    W, states, K, M = _dpg_data()
    mask = np.array([True, True, False, True, True])

    def dq_da(a):
        return -2 * (a - states @ K.T) @ M

    def loss(W, mask):
        actions = states @ W.T
        return pathwise.deterministic_policy_gradient_loss(actions, dq_da(actions), mask=mask)

    @jax.jit
    def everything(W):
        return -jax.grad(loss)(W, None), -jax.grad(loss)(W, mask), loss(W, None)

    with jax.enable_x64(True):
        unmasked, masked, value = everything(jnp.asarray(W))
    a = states @ W.T
    for got, keep in [(unmasked, np.ones(NB, bool)), (masked, mask)]:
        want = np.mean([np.outer(dq_da(a)[i], states[i]) for i in range(NB) if keep[i]], axis=0)
        np.testing.assert_allclose(got, want, rtol=1e-12)
    a = states @ W.T
    np.testing.assert_allclose(value, -np.mean(np.sum(dq_da(a) * a, axis=1)), rtol=1e-12)


def _linear_mean(params, s):
    return params["W"] @ s


def _tanh_mean(params, s):
    return jnp.tanh(params["W"] @ s + params["c"])


def _numpy_jacobians(kind, params, states):
    """[NB, P, A] by hand; ravel order of {"W", "c"}: W row-major, then c."""
    W = np.asarray(params["W"])
    out = []
    for s in states:
        if kind == "linear":
            slope = np.ones(D_ACTION)
        else:
            slope = 1 - np.tanh(W @ s + np.asarray(params["c"])) ** 2
        dW = np.zeros((D_ACTION, D_STATE, D_ACTION))  # [i, j, a] = ∂μₐ/∂W_ij
        for a in range(D_ACTION):
            dW[a, :, a] = slope[a] * s
        rows = [dW.reshape(D_ACTION * D_STATE, D_ACTION)]
        if kind == "tanh":
            rows.append(np.diag(slope))  # ∂μₐ/∂c_i = δₐᵢ slope_a
        out.append(np.concatenate(rows, axis=0))
    return np.array(out)


@pytest.mark.parametrize("kind", ["linear", "tanh"])
def test_jacobians_features_and_compatible_gradient_against_numpy(kind):
    W, states, _, _ = _dpg_data(1)
    rng = np.random.default_rng(2)
    params = {"W": W} if kind == "linear" else {"W": W, "c": rng.normal(size=D_ACTION)}
    mean_fn = _linear_mean if kind == "linear" else _tanh_mean
    actions = rng.normal(size=(NB, D_ACTION))
    P = W.size + (0 if kind == "linear" else D_ACTION)
    weights = rng.normal(size=P)
    mask = np.array([True, False, True, True, True])

    def everything(params, states, actions, weights, mask):
        jac = pathwise.deterministic_policy_jacobians(mean_fn, params, states)
        means = jax.vmap(lambda s: mean_fn(params, s))(states)
        features = pathwise.compatible_deterministic_features(jac, actions, means)
        gradient = pathwise.compatible_deterministic_gradient(jac, weights, mask=mask)

        def autodiff(s):  # jax.jacobian of μ for one state, flattened the same way
            leaves = jax.tree_util.tree_leaves(jax.jacobian(mean_fn)(params, s))
            return jnp.concatenate([v.reshape(D_ACTION, -1) for v in leaves], axis=1).T

        # Silver et al.: with ∇ₐQ^w = Jᵀw, the DPG loss gives the same gradient
        flat_params, unravel = ravel_pytree(params)
        loss_gradient = -jax.grad(
            lambda f: pathwise.deterministic_policy_gradient_loss(
                jax.vmap(lambda s: mean_fn(unravel(f), s))(states),
                jnp.einsum("bpa,p->ba", jac, weights),
                mask=mask,
            )
        )(flat_params)
        return jac, means, features, gradient, jax.vmap(autodiff)(states), loss_gradient

    with jax.enable_x64(True):
        jac, means, features, gradient, autodiff, loss_gradient = jax.jit(everything)(
            params, states, actions, weights, mask
        )
    want_jac = _numpy_jacobians(kind, params, states)
    np.testing.assert_allclose(jac, want_jac, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(autodiff, want_jac, rtol=1e-12, atol=1e-14)
    mu = np.asarray(means)
    want_features = np.array([want_jac[i] @ (actions[i] - mu[i]) for i in range(NB)])
    if kind == "linear":  # φ for W_ij is (a − μ)_i s_j: an outer product
        np.testing.assert_allclose(
            want_features,
            [np.outer(actions[i] - mu[i], states[i]).ravel() for i in range(NB)],
            rtol=1e-12,
        )
    np.testing.assert_allclose(features, want_features, rtol=1e-12, atol=1e-14)
    want_gradient = np.mean(
        [want_jac[i] @ want_jac[i].T @ weights for i in range(NB) if mask[i]], axis=0
    )
    np.testing.assert_allclose(gradient, want_gradient, rtol=1e-12)
    np.testing.assert_allclose(loss_gradient, want_gradient, rtol=1e-12)


# ------------------------------------------------------------------------------ mixtures


def _sample_trees(seed, n_pw=50, n_sf=70, scale_pw=0.5, scale_sf=2.0, shift=0.0):
    rng = np.random.default_rng(seed)
    pw = {"a": rng.normal(size=(n_pw, 3)) * scale_pw, "b": rng.normal(size=(n_pw, 2, 2)) * scale_pw}
    sf = {
        "a": rng.normal(size=(n_sf, 3)) * scale_sf + shift,
        "b": rng.normal(size=(n_sf, 2, 2)) * scale_sf,
    }
    return pw, sf


def _numpy_traces(tree):
    """tr of the covariance of the mean: Σ over entries of np.cov / n."""
    total = 0.0
    for leaf in tree.values():
        n = leaf.shape[0]
        flat_leaf = leaf.reshape(n, -1)
        total += np.trace(np.atleast_2d(np.cov(flat_leaf, rowvar=False))) / n
    return total


def test_alpha_mixture_matches_numpy():
    pw, sf = _sample_trees(0, n_sf=50)
    got = pathwise.alpha_mixture(pw, sf, alpha=0.3)
    for k in pw:
        np.testing.assert_allclose(got[k], 0.3 * pw[k] + 0.7 * sf[k], rtol=1e-6, atol=1e-6)
    traced = jax.jit(pathwise.alpha_mixture)(pw, sf, alpha=jnp.float32(0.25))
    np.testing.assert_allclose(traced["a"], 0.25 * pw["a"] + 0.75 * sf["a"], rtol=1e-6, atol=1e-6)


def test_inverse_variance_alpha_matches_numpy_covariances_and_minimizes_the_variance():
    pw, sf = _sample_trees(1)
    trace_pw, trace_sf = _numpy_traces(pw), _numpy_traces(sf)
    with jax.enable_x64(True):
        alpha = float(alpha_of(pw, sf))
    np.testing.assert_allclose(alpha, trace_sf / (trace_pw + trace_sf), rtol=1e-12)
    # the variance of the mixture of the two (independent) means over a grid of α,
    # from numpy's sample variances of each estimator
    grid = np.linspace(0.0, 1.0, 1001)
    mixture_variance = [
        sum(
            np.sum(np.var(a * pw[k], axis=0, ddof=1)) / pw[k].shape[0]
            + np.sum(np.var((1 - a) * sf[k], axis=0, ddof=1)) / sf[k].shape[0]
            for k in pw
        )
        for a in grid
    ]
    assert abs(grid[int(np.argmin(mixture_variance))] - alpha) <= 1e-3
    # and with known variances it approaches σ_sf² / (σ_pw² + σ_sf²) = 16/17 (n, m ≈ 10⁴)
    big_pw, big_sf = _sample_trees(2, n_pw=10_000, n_sf=10_000)
    assert abs(float(alpha_of(big_pw, big_sf)) - 16 / 17) < 0.01


def test_paired_alpha_minimizes_the_sample_variance_of_the_paired_mixture():
    # correlated pairs (sf = pw + noise): the paired α is the grid minimizer of numpy's
    # sample variance of the mixture samples α pwᵢ + (1 − α) sfᵢ; the unpaired one is not
    pw, _ = _sample_trees(5, n_pw=60, n_sf=60, scale_pw=1.0)
    rng = np.random.default_rng(6)
    sf = {k: v + 0.7 * rng.normal(size=v.shape) for k, v in pw.items()}
    with jax.enable_x64(True):
        alpha = float(alpha_of(pw, sf, paired=True))
        unpaired = float(alpha_of(pw, sf))
    grid = np.linspace(0.0, 1.0, 1001)
    variance = [
        sum(np.sum(np.var(a * pw[k] + (1 - a) * sf[k], axis=0, ddof=1)) for k in pw) for a in grid
    ]
    best = grid[int(np.argmin(variance))]
    assert abs(best - alpha) <= 1e-3
    assert best > 0.9 and abs(best - unpaired) > 0.3


def _numpy_suh_alpha(pw, sf, max_bias, confidence):
    """Suh et al.'s bias-constrained α: ε = c·sqrt(tr Σ_sf); α* if ε + α*B ≤ γ, else
    (γ − ε)/B, and 0 when ε > γ."""
    trace_pw, trace_sf = _numpy_traces(pw), _numpy_traces(sf)
    alpha = trace_sf / (trace_pw + trace_sf)
    eps = confidence * np.sqrt(trace_sf)
    gap = np.sqrt(sum(np.sum((pw[k].mean(0) - sf[k].mean(0)) ** 2) for k in pw))
    if eps > max_bias:
        return 0.0
    return alpha if eps + alpha * gap <= max_bias else (max_bias - eps) / gap


@pytest.mark.parametrize(
    "shift, max_bias, regime",
    [(0.0, 10.0, "unconstrained"), (3.0, 2.0, "at_constraint"), (3.0, 0.1, "too_noisy")],
)
def test_max_bias_shrinks_alpha_as_suh_et_al(shift, max_bias, regime):
    pw, sf = _sample_trees(3, shift=shift)
    with jax.enable_x64(True):
        got = float(alpha_of(pw, sf, max_bias=max_bias))  # a traced γ
        free = float(alpha_of(pw, sf))
    want = _numpy_suh_alpha(pw, sf, max_bias, 2.0)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-15)
    if regime == "unconstrained":
        assert got == pytest.approx(free)
    elif regime == "at_constraint":
        assert 0.0 < got < free
    else:
        assert got == 0.0


def test_alpha_is_finite_for_degenerate_samples():
    zeros = {"a": np.zeros((4, 3), np.float32)}
    assert float(alpha_of(zeros, zeros)) == 0.5
    assert float(alpha_of(zeros, zeros, paired=True)) == 0.5
    assert float(alpha_of(zeros, zeros, max_bias=0.0)) == 0.5


# ---------------------------------------------------------------------------- bad inputs

ENV = ENVS[2]
X0_, EPS_, W_ = inputs(2)
P_ = ENV.params()


def _rollout_call(
    fn="reparameterized_rollout",
    policy=ENV.policy,
    step=ENV.step,
    params=P_,
    state=X0_,
    noise=EPS_,
    env_inputs=W_,
    **kw,
):
    if fn == "reparameterized_rollout":
        return pathwise.reparameterized_rollout(
            policy, step, params, state, noise, env_inputs, **kw
        )
    if fn == "pathwise_gradient":
        return pathwise.pathwise_gradient(
            policy, step, params, state, noise, env_inputs, gamma=kw.pop("gamma", 0.9), **kw
        )
    return pathwise.rollout_score_function_gradient(
        policy, step, params, state, noise, env_inputs, gamma=kw.pop("gamma", 0.9), **kw
    )


def _bad_std_shape(params, x):
    return (x @ params["gain"])[..., None], jnp.ones((2,))


def _negative_std(params, x):
    return (x @ params["gain"])[..., None], -jnp.exp(params["log_std"])


def _mean_only(params, x):
    return (x @ params["gain"])[..., None]


def _shrinking_step(x, u, w):
    return x[..., :1], -jnp.sum(x**2, -1)


def _bad_reward_step(x, u, w):
    return x, jnp.zeros(())


def _tuple_state_step(x, u, w):
    return (x,), jnp.zeros(x.shape[:-1])


_SCORE = "rollout_score_function_gradient"
ROLLOUT_ERRORS = [
    # (function, keyword overrides, argument named, a shape check: also under jit)
    ("reparameterized_rollout", dict(noise=EPS_[:, :, 0]), "action_noise", True),
    ("reparameterized_rollout", dict(noise=EPS_[0]), "action_noise", True),
    ("reparameterized_rollout", dict(noise=np.ones((H, B, 2))), "action_noise", True),
    ("reparameterized_rollout", dict(noise=np.ones((H, B + 1, 1))), "action_noise", True),
    ("reparameterized_rollout", dict(noise=np.ones((H, B, 1), int)), "action_noise", True),
    ("reparameterized_rollout", dict(env_inputs=W_[:-1]), "env_inputs", True),
    ("reparameterized_rollout", dict(truncation=0), "truncation", False),
    ("reparameterized_rollout", dict(truncation=H + 1), "truncation", False),
    ("reparameterized_rollout", dict(truncation=1.5), "truncation", False),
    ("reparameterized_rollout", dict(dynamics_gradient="no"), "dynamics_gradient", False),
    ("reparameterized_rollout", dict(pathwise=1), "pathwise", False),
    ("reparameterized_rollout", dict(policy=_bad_std_shape), "policy", True),
    ("reparameterized_rollout", dict(policy=_negative_std), "policy", False),
    ("reparameterized_rollout", dict(policy=_mean_only), "policy", True),
    ("reparameterized_rollout", dict(policy=None), "policy", False),
    ("reparameterized_rollout", dict(policy=lambda x: x), "policy", False),
    ("reparameterized_rollout", dict(step=None), "step", False),
    ("reparameterized_rollout", dict(step=lambda x, u: (x, u)), "step", False),
    ("pathwise_gradient", dict(policy="policy"), "policy", False),
    ("pathwise_gradient", dict(step=lambda x, u: (x, u)), "step", False),
    (_SCORE, dict(step=None), "step", False),
    (_SCORE, dict(policy=lambda p, x, e, extra: x), "policy", False),
    ("reparameterized_rollout", dict(step=_shrinking_step), "step", True),
    ("reparameterized_rollout", dict(step=_bad_reward_step), "step", True),
    ("reparameterized_rollout", dict(step=_tuple_state_step), "step", True),
    (
        "reparameterized_rollout",
        dict(params={"gain": np.ones(2, int), "log_std": 0.0}),
        "params",
        True,
    ),
    ("pathwise_gradient", dict(gamma=1.5), "gamma", False),
    ("pathwise_gradient", dict(gamma=np.ones(3) * 0.9), "gamma", True),
    ("pathwise_gradient", dict(noise=EPS_[0]), "action_noise", True),
    ("pathwise_gradient", dict(truncation=H + 1), "truncation", False),
    (_SCORE, dict(baseline=np.ones((H,))), "baseline", True),
    (_SCORE, dict(gamma=-0.1), "gamma", False),
    (_SCORE, dict(policy=_negative_std), "policy", False),
]


@pytest.mark.parametrize(
    "fn, overrides, argument, _shape",
    ROLLOUT_ERRORS,
    ids=[f"{f.split('.')[-1]}-{a}-{i}" for i, (f, _, a, _s) in enumerate(ROLLOUT_ERRORS)],
)
def test_bad_rollout_input_names_function_and_argument(fn, overrides, argument, _shape):
    error = assert_input_error(
        lambda: _rollout_call(fn, **overrides), InputError, f"`{argument}`", fn
    )
    assert error.argument == argument


@pytest.mark.parametrize(
    "fn, overrides, argument",
    [
        (f, o, a)
        for f, o, a, shape in ROLLOUT_ERRORS
        if shape
        and ("noise" in o or "env_inputs" in o or "params" in o or "policy" in o or "step" in o)
    ],
)
def test_shape_errors_are_raised_under_jit_too(fn, overrides, argument):
    arrays = {k: v for k, v in overrides.items() if k in ("noise", "env_inputs", "params")}
    statics = {k: v for k, v in overrides.items() if k not in arrays}
    jitted = jax.jit(lambda arrays: _rollout_call(fn, **arrays, **statics))
    assert_input_error(lambda: jitted(arrays), InputError, f"`{argument}`", fn)


_R = np.ones((H, B), np.float32)
_JAC = np.ones((NB, 4, D_ACTION), np.float32)
_ACT = np.ones((NB, D_ACTION), np.float32)
_TREE = {"a": np.ones((5, 3), np.float32)}
OTHER_ERRORS = [
    (
        lambda: pathwise.pathwise_objective(np.ones((H, B), int), gamma=0.9),
        "pathwise_objective",
        "rewards",
    ),
    (lambda: pathwise.pathwise_objective(np.ones(()), gamma=0.9), "pathwise_objective", "rewards"),
    (lambda: pathwise.pathwise_objective(_R, gamma=-0.1), "pathwise_objective", "gamma"),
    (
        lambda: pathwise.score_function_objective(_R[:-1], _R, gamma=0.9),
        "score_function_objective",
        "log_probs",
    ),
    (
        lambda: pathwise.score_function_objective(_R, _R, gamma=0.9, baseline=_R[0]),
        "score_function_objective",
        "baseline",
    ),
    (
        lambda: pathwise.deterministic_policy_gradient_loss(_ACT, _ACT[:, :1]),
        "deterministic_policy_gradient_loss",
        "action_value_grads",
    ),
    (
        lambda: pathwise.deterministic_policy_gradient_loss(_ACT, _ACT, mask=np.ones(NB + 1, bool)),
        "deterministic_policy_gradient_loss",
        "mask",
    ),
    (
        lambda: pathwise.deterministic_policy_gradient_loss(_ACT, _ACT, mask=np.full(NB, 0.5)),
        "deterministic_policy_gradient_loss",
        "mask",
    ),
    (
        lambda: pathwise.deterministic_policy_gradient_loss(np.ones(()), np.ones(())),
        "deterministic_policy_gradient_loss",
        "actions",
    ),
    (
        lambda: pathwise.compatible_deterministic_features(_JAC[:, :, :1], _ACT, _ACT),
        "compatible_deterministic_features",
        "policy_jacobians",
    ),
    (
        lambda: pathwise.compatible_deterministic_features(_JAC[:-1], _ACT, _ACT),
        "compatible_deterministic_features",
        "policy_jacobians",
    ),
    (
        lambda: pathwise.compatible_deterministic_features(_JAC, _ACT, _ACT[:-1]),
        "compatible_deterministic_features",
        "mean_actions",
    ),
    (
        lambda: pathwise.compatible_deterministic_gradient(_JAC, np.ones(5)),
        "compatible_deterministic_gradient",
        "weights",
    ),
    (
        lambda: pathwise.compatible_deterministic_gradient(_JAC, np.ones(4), mask=np.ones(2, bool)),
        "compatible_deterministic_gradient",
        "mask",
    ),
    (  # 0/1 numbers are refused like any number array: masks are boolean
        lambda: pathwise.compatible_deterministic_gradient(
            _JAC, np.ones(4), mask=np.ones(NB, np.float32)
        ),
        "compatible_deterministic_gradient",
        "mask",
    ),
    (
        lambda: pathwise.compatible_deterministic_gradient(_JAC[0, 0], np.ones(4)),
        "compatible_deterministic_gradient",
        "policy_jacobians",
    ),
    (
        lambda: pathwise.deterministic_policy_jacobians(
            lambda p, s: jnp.outer(s, s), {"W": _ACT}, _ACT
        ),
        "deterministic_policy_jacobians",
        "mean_fn",
    ),
    (
        lambda: pathwise.deterministic_policy_jacobians(None, {"W": _ACT}, _ACT),
        "deterministic_policy_jacobians",
        "mean_fn",
    ),
    (
        lambda: pathwise.deterministic_policy_jacobians(lambda s: s, {"W": _ACT}, _ACT),
        "deterministic_policy_jacobians",
        "mean_fn",
    ),
    (
        lambda: pathwise.deterministic_policy_jacobians(
            _linear_mean, {"W": _ACT}, _ACT, batch_ndim=-1
        ),
        "deterministic_policy_jacobians",
        "batch_ndim",
    ),
    (
        lambda: pathwise.deterministic_policy_jacobians(
            _linear_mean, {"W": _ACT}, {"x": _ACT, "y": _R}
        ),
        "deterministic_policy_jacobians",
        "states",
    ),
    (
        lambda: pathwise.alpha_mixture(_TREE, {"b": _TREE["a"]}, alpha=0.5),
        "alpha_mixture",
        "score",
    ),
    (
        lambda: pathwise.alpha_mixture(_TREE, {"a": _TREE["a"][:-1]}, alpha=0.5),
        "alpha_mixture",
        "score",
    ),
    (lambda: pathwise.alpha_mixture(_TREE, _TREE, alpha=1.5), "alpha_mixture", "alpha"),
    (lambda: pathwise.alpha_mixture(_TREE, _TREE, alpha=np.ones(2)), "alpha_mixture", "alpha"),
    (
        lambda: pathwise.inverse_variance_alpha(_TREE, [_TREE["a"]]),
        "inverse_variance_alpha",
        "score_samples",
    ),
    (
        lambda: pathwise.inverse_variance_alpha(_TREE, {"a": np.ones((5, 2))}),
        "inverse_variance_alpha",
        "score_samples",
    ),
    (
        lambda: pathwise.inverse_variance_alpha({"a": np.ones((1, 3))}, _TREE),
        "inverse_variance_alpha",
        "pathwise_samples",
    ),
    (
        lambda: pathwise.inverse_variance_alpha(
            {"a": np.ones((5, 3)), "b": np.ones((4, 3))},
            {"a": np.ones((5, 3)), "b": np.ones((5, 3))},
        ),
        "inverse_variance_alpha",
        "pathwise_samples",
    ),
    (
        lambda: pathwise.inverse_variance_alpha(_TREE, _TREE, max_bias=-1.0),
        "inverse_variance_alpha",
        "max_bias",
    ),
    (
        lambda: pathwise.inverse_variance_alpha(_TREE, _TREE, max_bias=1.0, confidence=-1.0),
        "inverse_variance_alpha",
        "confidence",
    ),
]


@pytest.mark.parametrize(
    "call, fn, argument",
    OTHER_ERRORS,
    ids=[f"{f}-{a}-{i}" for i, (_, f, a) in enumerate(OTHER_ERRORS)],
)
def test_bad_input_names_function_and_argument(call, fn, argument):
    error = assert_input_error(call, InputError, f"`{argument}`", fn)
    assert error.argument == argument


def test_jit_shape_errors_of_the_array_functions():
    assert_input_error(
        lambda: jax.jit(pathwise.compatible_deterministic_features)(_JAC[:-1], _ACT, _ACT),
        InputError,
        "`policy_jacobians`",
        "compatible_deterministic_features",
    )
    assert_input_error(
        lambda: jax.jit(pathwise.deterministic_policy_gradient_loss)(_ACT, _ACT[:, :1]),
        InputError,
        "`action_value_grads`",
        "deterministic_policy_gradient_loss",
    )
    assert_input_error(
        lambda: jax.jit(pathwise.inverse_variance_alpha)(_TREE, {"a": np.ones((5, 2))}),
        InputError,
        "`score_samples`",
        "inverse_variance_alpha",
    )
    assert_input_error(
        lambda: jax.jit(pathwise.score_function_objective)(_R[:-1], _R, gamma=0.9),
        InputError,
        "`log_probs`",
        "score_function_objective",
    )


def test_inverse_variance_alpha_for_more_samples_than_int32_can_square():
    """(n − 1) n overflows int32 from n = 46 342; α must still be the numpy value."""
    n = 50_000
    rng = np.random.default_rng(0)
    first_order = rng.normal(0.0, 1.0, (n, 2))
    score = rng.normal(0.0, 3.0, (n, 2))
    trace_pw = np.trace(np.cov(first_order, rowvar=False)) / n
    trace_sf = np.trace(np.cov(score, rowvar=False)) / n
    alpha = pathwise.inverse_variance_alpha(
        jnp.asarray(first_order, jnp.float32), jnp.asarray(score, jnp.float32)
    )
    np.testing.assert_allclose(alpha, trace_sf / (trace_pw + trace_sf), rtol=1e-4)


def test_a_callable_that_cannot_be_called_so_is_named_before_anything_runs():
    calls = []

    def policy(params, state, extra):  # one argument too many
        calls.append("policy")
        return ENV.policy(params, state)

    error = assert_input_error(
        lambda: _rollout_call("reparameterized_rollout", policy=policy),
        InputError,
        r"`policy` must be callable as policy\(params, state\), got a callable of "
        r"signature \(params, state, extra\)",
        "reparameterized_rollout",
    )
    assert error.argument == "policy" and not calls
    assert_input_error(
        lambda: _rollout_call("pathwise_gradient", step=3),
        InputError,
        r"`step` must be callable as step\(state, action, env_input\), got 3",
        "pathwise_gradient",
    )
    assert_input_error(
        lambda: pathwise.deterministic_policy_jacobians("mu", {"W": _ACT}, _ACT),
        InputError,
        r"`mean_fn` must be callable as mean_fn\(params, state\), got 'mu'",
        "deterministic_policy_jacobians",
    )


def test_callables_with_defaults_varargs_or_jit_are_accepted():
    def policy(params, state, scale=1.0):
        mean, std = ENV.policy(params, state)
        return scale * mean, std

    def step(*args):
        return ENV.step(*args)

    want = _rollout_call("reparameterized_rollout")
    for p, f in [(policy, ENV.step), (ENV.policy, step), (jax.jit(ENV.policy), jax.jit(ENV.step))]:
        got = _rollout_call("reparameterized_rollout", policy=p, step=f)
        np.testing.assert_allclose(got.rewards, want.rewards, rtol=1e-6)
    scaled = functools.partial(lambda scale, p, s: scale * _linear_mean(p, s), 2.0)
    np.testing.assert_allclose(
        pathwise.deterministic_policy_jacobians(scaled, {"W": _ACT}, _ACT),
        2.0 * pathwise.deterministic_policy_jacobians(_linear_mean, {"W": _ACT}, _ACT),
        rtol=1e-6,
    )


def test_the_rollout_lists_its_arrays_in_transition_order():
    assert pathwise.Rollout._fields == ("actions", "log_probs", "rewards", "final_state")


SIGNATURES = [  # (function, positional parameters, keyword-only parameters without default)
    (
        pathwise.reparameterized_rollout,
        ["policy", "step", "params", "state", "action_noise", "env_inputs"],
        [],
    ),
    (
        pathwise.pathwise_gradient,
        ["policy", "step", "params", "state", "action_noise", "env_inputs"],
        ["gamma"],
    ),
    (
        pathwise.rollout_score_function_gradient,
        ["policy", "step", "params", "state", "action_noise", "env_inputs"],
        ["gamma"],
    ),
    (pathwise.pathwise_objective, ["rewards"], ["gamma"]),
    (pathwise.score_function_objective, ["log_probs", "rewards"], ["gamma"]),
    (pathwise.deterministic_policy_gradient_loss, ["actions", "action_value_grads"], []),
    (pathwise.deterministic_policy_jacobians, ["mean_fn", "params", "states"], []),
    (
        pathwise.compatible_deterministic_features,
        ["policy_jacobians", "actions", "mean_actions"],
        [],
    ),
    (pathwise.compatible_deterministic_gradient, ["policy_jacobians", "weights"], []),
    (pathwise.alpha_mixture, ["pathwise", "score"], ["alpha"]),
    (pathwise.inverse_variance_alpha, ["pathwise_samples", "score_samples"], []),
]


@pytest.mark.parametrize(
    "function, positional, required", SIGNATURES, ids=[f.__name__ for f, *_ in SIGNATURES]
)
def test_arrays_are_positional_and_gamma_and_every_option_keyword_only(
    function, positional, required
):
    parameters = inspect.signature(function).parameters.values()
    assert [p.name for p in parameters if p.kind == p.POSITIONAL_OR_KEYWORD] == positional
    keyword_only = [p for p in parameters if p.kind == p.KEYWORD_ONLY]
    assert len(keyword_only) == len(parameters) - len(positional)
    assert [p.name for p in keyword_only if p.default is p.empty] == required


def test_gamma_is_required_and_discount_is_no_longer_a_keyword():
    with pytest.raises(TypeError, match="gamma"):
        pathwise.pathwise_objective(_R)
    with pytest.raises(TypeError, match="discount"):
        pathwise.pathwise_objective(_R, discount=0.9)
    with pytest.raises(TypeError, match="gamma"):
        pathwise.pathwise_gradient(ENV.policy, ENV.step, P_, X0_, EPS_, W_)
    with pytest.raises(TypeError, match="gamma"):
        pathwise.rollout_score_function_gradient(ENV.policy, ENV.step, P_, X0_, EPS_, W_)
