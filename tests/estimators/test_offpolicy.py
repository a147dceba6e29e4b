"""offpolicy.py against numpy loops, exact enumeration of small problems, and its properties.

Statistical tests sample from a fixed numpy seed and allow 4 standard errors, so they are
deterministic and can still fail.
"""

import functools
import inspect
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pgjax import InputError
from pgjax.estimators import offpolicy
from tests.conftest import tolerance
from tests.estimators import assert_input_error

# Shared jitted functions: one compilation per shape and static flag.
_STATIC = ("log", "max_log_ratio", "differentiate_ratios")
per_decision_ratios = jax.jit(offpolicy.per_decision_ratios, static_argnames=_STATIC)
trajectory_ratios = jax.jit(offpolicy.trajectory_ratios, static_argnames=_STATIC)
importance_ratios = jax.jit(offpolicy.importance_ratios, static_argnames=_STATIC)
truncated_ratios = jax.jit(offpolicy.truncated_ratios)
per_decision_returns = jax.jit(offpolicy.per_decision_returns)
self_normalized_weights = jax.jit(offpolicy.self_normalized_weights, static_argnames="axis")
weighted_importance_sampling = jax.jit(
    offpolicy.weighted_importance_sampling, static_argnames="axis"
)


def _within(estimate, samples, truth, k=4.0):
    """|estimate − truth| ≤ k standard errors of the mean of `samples` (per component)."""
    samples = np.asarray(samples, np.float64)
    se = samples.std(axis=0, ddof=1) / np.sqrt(samples.shape[0])
    np.testing.assert_array_less(np.abs(np.asarray(estimate) - truth), k * se + 1e-12)


# ------------------------------------------------------------------- numpy references


def _segments(done):
    """Inclusive (start, end) of each episode in a 1-D done column; the last may be cut."""
    out, start = [], 0
    for t, d in enumerate(done):
        if d or t == len(done) - 1:
            out.append((start, t))
            start = t + 1
    return out


def _reference_ratios(log_probs, behavior, terminated, truncated):
    """(per-decision Π_{k=t₀}^{t} ρₖ, trajectory Π_{k∈τ} ρₖ) by an explicit episode loop."""
    rho = np.exp(np.asarray(log_probs, np.float64) - np.asarray(behavior, np.float64))
    done = np.asarray(terminated, bool) | np.asarray(truncated, bool)
    per_decision, trajectory = np.zeros_like(rho), np.zeros_like(rho)
    for index in np.ndindex(*rho.shape[1:]):
        column = (slice(None),) + index
        for start, end in _segments(done[column]):
            for t in range(start, end + 1):
                per_decision[(t,) + index] = np.prod(rho[(slice(start, t + 1),) + index])
            trajectory[(slice(start, end + 1),) + index] = np.prod(
                rho[(slice(start, end + 1),) + index]
            )
    return per_decision, trajectory


def _episode_batch(shape, dtype, seed=0):
    """Random log-probs and flags with several episodes back to back in each column."""
    rng = np.random.default_rng(seed)
    log_probs = np.log(rng.uniform(0.05, 1.0, shape)).astype(dtype)
    behavior = np.log(rng.uniform(0.05, 1.0, shape)).astype(dtype)
    terminated = rng.uniform(size=shape) < 0.25
    truncated = (rng.uniform(size=shape) < 0.2) & ~terminated
    return log_probs, behavior, terminated, truncated


# ------------------------------------------------------------------------ ratio tests


@pytest.mark.parametrize("shape", [(6, 3), (7, 2, 2)], ids=["TxB", "TxBxB"])
def test_cumulative_ratios_restart_at_episode_boundaries(shape, float_dtype):
    lp, lb, term, trunc = _episode_batch(shape, float_dtype)
    want_pd, want_traj = _reference_ratios(lp, lb, term, trunc)
    tol = tolerance(float_dtype)
    got_pd = per_decision_ratios(lp, lb, terminated=term, truncated=trunc)
    got_traj = trajectory_ratios(lp, lb, terminated=term, truncated=trunc)
    assert got_pd.dtype == float_dtype and got_traj.dtype == float_dtype
    np.testing.assert_allclose(got_pd, want_pd, **tol)
    np.testing.assert_allclose(got_traj, want_traj, **tol)
    np.testing.assert_allclose(
        per_decision_ratios(lp, lb, terminated=term, truncated=trunc, log=True),
        np.log(want_pd),
        **tol,
    )
    np.testing.assert_allclose(
        trajectory_ratios(lp, lb, terminated=term, truncated=trunc, log=True),
        np.log(want_traj),
        **tol,
    )
    np.testing.assert_allclose(importance_ratios(lp, lb), np.exp(lp - lb.astype(np.float64)), **tol)


def test_two_episodes_back_to_back_and_vmap():
    # Column 0: two 3-step episodes (terminated at t = 2); column 1: a truncation at t = 1
    # then a termination at t = 4; column 2: one episode running through the whole batch.
    lp, lb, _, _ = _episode_batch((6, 3), np.float32, seed=1)
    term = np.zeros((6, 3), bool)
    trunc = np.zeros((6, 3), bool)
    term[2, 0] = term[5, 0] = term[4, 1] = True
    trunc[1, 1] = True
    want_pd, want_traj = _reference_ratios(lp, lb, term, trunc)
    # the second episode of column 0 starts afresh at t = 3
    np.testing.assert_allclose(want_pd[3, 0], np.exp(lp[3, 0] - lb[3, 0]), rtol=1e-6)
    np.testing.assert_allclose(
        per_decision_ratios(lp, lb, terminated=term, truncated=trunc), want_pd, rtol=1e-5
    )
    np.testing.assert_allclose(
        trajectory_ratios(lp, lb, terminated=term, truncated=trunc), want_traj, rtol=1e-5
    )

    def per_column(lp, lb, term, trunc):
        return offpolicy.per_decision_ratios(lp, lb, terminated=term, truncated=trunc)

    one_column = jax.vmap(per_column, in_axes=1, out_axes=1)
    np.testing.assert_allclose(one_column(lp, lb, term, trunc), want_pd, rtol=1e-5)
    eager = offpolicy.trajectory_ratios(lp, lb, terminated=term, truncated=trunc)
    np.testing.assert_allclose(eager, want_traj, rtol=1e-5)


def test_truncated_ratios_match_numpy():
    lp, lb, _, _ = _episode_batch((5, 4), np.float32, seed=2)
    rho = np.exp(lp.astype(np.float64) - lb)
    got = truncated_ratios(lp, lb, rho_bar=1.5, c_bar=0.9)
    np.testing.assert_allclose(got.rhos, np.minimum(1.5, rho), rtol=1e-5)
    np.testing.assert_allclose(got.cs, np.minimum(0.9, rho), rtol=1e-5)
    untruncated = truncated_ratios(lp, lb, rho_bar=jnp.inf, c_bar=1.0)
    np.testing.assert_allclose(untruncated.rhos, rho, rtol=1e-5)


def test_weighted_importance_sampling_matches_numpy(float_dtype):
    rng = np.random.default_rng(3)
    log_w = rng.normal(size=(5, 4)).astype(float_dtype)
    values = rng.normal(size=(5, 4)).astype(float_dtype)
    mask = rng.uniform(size=(5, 4)) < 0.8
    w = np.exp(log_w.astype(np.float64))
    tol = tolerance(float_dtype)
    np.testing.assert_allclose(
        weighted_importance_sampling(log_w, values), np.sum(w * values) / np.sum(w), **tol
    )
    wm = np.where(mask, w, 0.0)
    np.testing.assert_allclose(
        weighted_importance_sampling(log_w, values, mask=mask),
        np.sum(wm * values) / np.sum(wm),
        **tol,
    )
    # per-decision weighting: normalize over the batch at each step
    np.testing.assert_allclose(
        weighted_importance_sampling(log_w, values, axis=1),
        np.sum(w * values, axis=1) / np.sum(w, axis=1),
        **tol,
    )
    np.testing.assert_allclose(
        self_normalized_weights(log_w, axis=0), w / w.sum(axis=0, keepdims=True), **tol
    )


def test_extreme_log_prob_gaps_stay_finite():
    gap = np.array([[1e4, -1e4, 0.0], [-1e4, 1e4, 3.0], [1e4, 1e4, -1e4]], np.float32)
    lp, lb = gap, np.zeros_like(gap)
    term = np.array([[0, 1, 0], [1, 0, 0], [0, 0, 1]], bool)
    trunc = np.zeros_like(term)
    rewards = np.ones_like(gap)
    flags = dict(terminated=term, truncated=trunc)
    outputs = [
        importance_ratios(lp, lb),
        importance_ratios(lp, lb, log=True),
        per_decision_ratios(lp, lb, **flags),
        trajectory_ratios(lp, lb, **flags),
        *truncated_ratios(lp, lb, rho_bar=1.0, c_bar=1.0),
        per_decision_returns(lp, lb, rewards, **flags, gamma=0.99),
        self_normalized_weights(trajectory_ratios(lp, lb, **flags, log=True)),
    ]
    for out in outputs:
        assert np.all(np.isfinite(out)), out
    clipped = truncated_ratios(lp, lb, rho_bar=1.0, c_bar=1.0).rhos
    np.testing.assert_allclose(clipped[0, :2], [1, 0], atol=1e-18)
    # softmax of log weights is exact: two equal weights share everything
    exact = self_normalized_weights(jnp.array([1e4, 1e4, -1e4]))
    np.testing.assert_allclose(exact, [0.5, 0.5, 0.0])
    assert np.all(np.isfinite(importance_ratios(jnp.array([-jnp.inf, jnp.inf]), jnp.zeros(2))))

    for weighting in ("per_decision", "trajectory"):
        loss = functools.partial(
            offpolicy.off_policy_pg_loss,
            behavior_log_probs=lb,
            rewards=rewards,
            terminated=term,
            truncated=trunc,
            gamma=0.99,
            weighting=weighting,
        )
        value, grad = jax.jit(jax.value_and_grad(loss))(jnp.asarray(lp))
        assert np.isfinite(value) and np.all(np.isfinite(grad))


def test_ratios_carry_no_gradient_unless_asked():
    lp, lb, term, trunc = _episode_batch((4, 2), np.float32, seed=4)

    def total(lp, differentiate):
        return jnp.sum(
            offpolicy.per_decision_ratios(
                lp, lb, terminated=term, truncated=trunc, differentiate_ratios=differentiate
            )
        )

    np.testing.assert_array_equal(jax.grad(total)(jnp.asarray(lp), False), 0.0)
    # d/d log πₜ Σ_s ρ_{t₀:s} = Σ_{s ≥ t in t's episode} ρ_{t₀:s}
    pd, _ = _reference_ratios(lp, lb, term, trunc)
    done = term | trunc
    want = np.zeros_like(pd)
    for b in range(2):
        for start, end in _segments(done[:, b]):
            for t in range(start, end + 1):
                want[t, b] = pd[t : end + 1, b].sum()
    np.testing.assert_allclose(jax.grad(total)(jnp.asarray(lp), True), want, rtol=1e-5)
    # the default is the stopped one
    default = jax.grad(
        lambda lp: jnp.sum(offpolicy.per_decision_ratios(lp, lb, terminated=term, truncated=trunc))
    )
    np.testing.assert_array_equal(default(jnp.asarray(lp)), 0.0)


def test_differentiate_ratios_lets_the_per_step_ratio_gradients_through():
    lp, lb, _, _ = _episode_batch((5, 3), np.float32, seed=9)
    rho = np.exp(lp.astype(np.float64) - lb)

    def total(fn, differentiate):
        return jax.grad(lambda x: jnp.sum(fn(x, differentiate)))(jnp.asarray(lp))

    def plain(x, differentiate):
        return offpolicy.importance_ratios(x, lb, differentiate_ratios=differentiate)

    def truncated(x, differentiate):  # ρ̄ = ∞: d min(ρ̄, ρ)/d log π = ρ; c̄ = 0.5 where ρ < 0.5
        out = offpolicy.truncated_ratios(
            x, lb, rho_bar=jnp.inf, c_bar=0.5, differentiate_ratios=differentiate
        )
        return out.rhos + out.cs

    np.testing.assert_allclose(total(plain, True), rho, rtol=1e-5)
    np.testing.assert_allclose(total(truncated, True), rho + np.where(rho < 0.5, rho, 0), rtol=1e-5)
    for fn in (plain, truncated):
        np.testing.assert_array_equal(total(fn, False), 0.0)
    np.testing.assert_array_equal(
        jax.grad(lambda x: jnp.sum(offpolicy.importance_ratios(x, lb)))(jnp.asarray(lp)), 0.0
    )


def test_differentiate_targets_lets_the_reward_gradients_through():
    # Ĝ is linear in the rewards: ∂ Σₜ Ĝₜ / ∂rₖ = ρ_{t₀:k} Σ_{t=t₀}^{k} γ^{k−t}.
    lp, lb, term, trunc = _episode_batch((6, 2), np.float32, seed=10)
    rewards = np.random.default_rng(11).normal(size=lp.shape).astype(np.float32)
    pd, _ = _reference_ratios(lp, lb, term, trunc)
    want = np.zeros_like(pd)
    for b in range(2):
        for start, end in _segments((term | trunc)[:, b]):
            for k in range(start, end + 1):
                want[k, b] = pd[k, b] * sum(0.9 ** (k - t) for t in range(start, k + 1))

    def grad(**kw):
        def total(r):
            returns = offpolicy.per_decision_returns(
                lp, lb, r, terminated=term, truncated=trunc, gamma=0.9, **kw
            )
            return jnp.sum(returns)

        return jax.grad(total)(jnp.asarray(rewards))

    np.testing.assert_allclose(grad(differentiate_targets=True), want, rtol=1e-5)
    np.testing.assert_array_equal(grad(differentiate_targets=False), 0.0)
    np.testing.assert_array_equal(grad(), 0.0)  # the default stops them


# ---------------------------------------------------- unbiasedness: a bandit


def test_bandit_importance_sampling_is_unbiased():
    theta = np.array([0.8, 0.1, -0.9])
    pi = np.exp(theta) / np.exp(theta).sum()
    mu = np.array([0.2, 0.3, 0.5])
    mean_reward = np.array([1.0, -0.5, 2.0])
    n = 20000
    rng = np.random.default_rng(5)
    actions = rng.choice(3, size=n, p=mu)
    rewards = mean_reward[actions] + rng.normal(size=n)
    rho = pi[actions] / mu[actions]

    # value: E_μ[ρ r] = Σ_a π(a) r̄(a)
    ratios = np.asarray(importance_ratios(np.log(pi[actions]), np.log(mu[actions])))
    np.testing.assert_allclose(ratios, rho, rtol=1e-5)
    _within(np.mean(ratios * rewards), ratios * rewards, pi @ mean_reward)

    # gradient of the surrogate: one-step episodes as [T = 1, N]
    one = np.ones((1, n), bool)

    def loss(theta):
        log_probs = jax.nn.log_softmax(theta)[actions][None]
        return offpolicy.off_policy_pg_loss(
            log_probs,
            np.log(mu[actions])[None],
            rewards[None].astype(np.float32),
            terminated=one,
            truncated=~one,
            gamma=1.0,
        )

    grad = -np.asarray(jax.jit(jax.grad(loss))(jnp.asarray(theta, jnp.float32)))
    per_sample = (rho * rewards)[:, None] * (np.eye(3)[actions] - pi)
    np.testing.assert_allclose(grad, per_sample.mean(axis=0), rtol=1e-4, atol=1e-5)
    exact = (pi * mean_reward) @ (np.eye(3) - pi)  # Σ_a π(a) r̄(a) ∇log π(a)
    _within(grad, per_sample, exact)

    # weighted IS is the numpy self-normalized formula
    wis = weighted_importance_sampling(np.log(rho).astype(np.float32), rewards.astype(np.float32))
    np.testing.assert_allclose(wis, np.sum(rho * rewards) / np.sum(rho), rtol=1e-4)


# ------------------------------------------- unbiasedness: a short episodic MDP

# Two states, two actions, the action taken is the next state; start in state 0.
HORIZON, GAMMA = 3, 0.9
REWARD = np.array([[1.0, 0.0], [-1.0, 2.0]])  # r(s, a)
THETA = np.array([[0.5, -0.5], [-1.0, 0.3]])  # softmax logits of πθ(a|s)
MU = np.array([[0.5, 0.5], [0.7, 0.3]])  # behavior μ(a|s)


def _softmax(theta):
    e = np.exp(theta - theta.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def _exact_episodic():
    """J = E_π[Σ γᵗ rₜ] and E_π[Σₜ Gₜ ∇θ log πθ(aₜ|sₜ)] by enumerating all 2³ trajectories."""
    pi = _softmax(THETA)
    value, grad = 0.0, np.zeros_like(THETA)
    for actions in itertools.product(range(2), repeat=HORIZON):
        states = (0,) + actions[:-1]
        prob = np.prod([pi[s, a] for s, a in zip(states, actions, strict=False)])
        rewards = [REWARD[s, a] for s, a in zip(states, actions, strict=False)]
        value += prob * sum(GAMMA**t * r for t, r in enumerate(rewards))
        for t, (s, a) in enumerate(zip(states, actions, strict=False)):
            to_go = sum(GAMMA ** (k - t) * rewards[k] for k in range(t, HORIZON))
            score = np.zeros_like(THETA)
            score[s] = np.eye(2)[a] - pi[s]
            grad += prob * to_go * score
    return value, grad


def _behavior_batch(columns, seed=6):
    """Two episodes back to back per column: [T = 6, columns] arrays sampled from μ."""
    rng = np.random.default_rng(seed)
    states = np.zeros((2 * HORIZON, columns), int)
    actions = np.zeros((2 * HORIZON, columns), int)
    for t in range(2 * HORIZON):
        s = np.zeros(columns, int) if t % HORIZON == 0 else actions[t - 1]
        states[t] = s
        actions[t] = (rng.uniform(size=columns) < MU[s, 1]).astype(int)
    terminated = np.zeros(states.shape, bool)
    terminated[HORIZON - 1] = terminated[2 * HORIZON - 1] = True
    return states, actions, terminated


@functools.partial(jax.jit, static_argnames="weighting")
def _column_gradients(theta, states, actions, behavior, rewards, terminated, weighting):
    """Per column −T·∇L: the sum over its two episodes of Ĝₜ∇log πθ(aₜ|sₜ)."""

    def column(states, actions, behavior, rewards, terminated):
        def loss(theta):
            log_probs = jax.nn.log_softmax(theta)[states, actions]
            return offpolicy.off_policy_pg_loss(
                log_probs,
                behavior,
                rewards,
                terminated=terminated,
                truncated=jnp.zeros_like(terminated),
                gamma=GAMMA,
                weighting=weighting,
            )

        return -states.shape[0] * jax.grad(loss)(theta)

    return jax.vmap(column, in_axes=1)(states, actions, behavior, rewards, terminated)


def test_episodic_importance_sampling_is_unbiased():
    exact_value, exact_grad = _exact_episodic()
    states, actions, terminated = _behavior_batch(4000)
    pi = _softmax(THETA)
    log_probs = np.log(pi[states, actions]).astype(np.float32)
    behavior = np.log(MU[states, actions]).astype(np.float32)
    rewards = REWARD[states, actions].astype(np.float32)
    truncated = np.zeros_like(terminated)
    starts = [0, HORIZON]

    # value estimates from the episode starts: trajectory IS and per-decision IS
    discount = GAMMA ** (np.arange(2 * HORIZON) % HORIZON)
    episode_return = np.stack(
        [(discount[:, None] * rewards)[s : s + HORIZON].sum(axis=0) for s in starts]
    )
    flags = dict(terminated=terminated, truncated=truncated)
    weights = np.asarray(trajectory_ratios(log_probs, behavior, **flags))[starts]
    samples = (weights * episode_return).reshape(-1)
    _within(samples.mean(), samples, exact_value)
    pdis = np.asarray(per_decision_returns(log_probs, behavior, rewards, **flags, gamma=GAMMA))[
        starts
    ].reshape(-1)
    _within(pdis.mean(), pdis, exact_value)
    assert pdis.std() < samples.std()  # per-decision weighting reduces the variance here

    # policy gradient: per-column estimates cover two episodes
    means = {}
    for weighting in ("per_decision", "trajectory"):
        per_column = np.asarray(
            _column_gradients(
                jnp.asarray(THETA, jnp.float32),
                states,
                actions,
                behavior,
                rewards,
                terminated,
                weighting,
            )
        ).reshape(-1, THETA.size)
        means[weighting] = per_column.mean(axis=0)
        _within(means[weighting] / 2, per_column / 2, exact_grad.reshape(-1))

    # one call on the whole [T, B] batch is the mean of the per-column ones
    def batched(theta):
        lp = jax.nn.log_softmax(theta)[states, actions]
        return offpolicy.off_policy_pg_loss(lp, behavior, rewards, **flags, gamma=GAMMA)

    grad = -2 * HORIZON * jax.jit(jax.grad(batched))(jnp.asarray(THETA, jnp.float32))
    np.testing.assert_allclose(
        np.asarray(grad).reshape(-1), means["per_decision"], rtol=1e-4, atol=1e-5
    )


def test_per_decision_returns_match_numpy_and_bootstrap(float_dtype):
    lp, lb, term, trunc = _episode_batch((7, 3), float_dtype, seed=7)
    rng = np.random.default_rng(8)
    rewards = rng.normal(size=lp.shape).astype(float_dtype)
    next_values = rng.normal(size=lp.shape).astype(float_dtype)
    gamma = rng.uniform(0.5, 1.0, size=lp.shape).astype(float_dtype)
    pd, _ = _reference_ratios(lp, lb, term, trunc)
    want = np.zeros_like(pd)
    done = term | trunc
    for b in range(3):
        for start, end in _segments(done[:, b]):
            for t in range(start, end + 1):
                total, discount = 0.0, 1.0
                for k in range(t, end + 1):
                    total += discount * pd[k, b] * rewards[k, b]
                    discount *= gamma[k, b]
                if not term[end, b]:  # cut by truncation or the batch's end: bootstrap
                    total += discount * pd[end, b] * next_values[end, b]
                want[t, b] = total
    got = per_decision_returns(
        lp, lb, rewards, next_values, terminated=term, truncated=trunc, gamma=gamma
    )
    np.testing.assert_allclose(got, want, **tolerance(float_dtype))


# -------------------------------------------------------------------- bad input


_LP = np.zeros((4, 2), np.float32)
_FLAGS = np.zeros((4, 2), bool)
_KW = dict(terminated=_FLAGS, truncated=_FLAGS, gamma=0.9)

BAD_INPUTS = {
    "int log_probs": (
        lambda: offpolicy.importance_ratios(np.zeros((4, 2), int), _LP),
        TypeError,
        "`log_probs`",
    ),
    "behavior shape": (
        lambda: offpolicy.importance_ratios(_LP, _LP[:3]),
        InputError,
        "`behavior_log_probs`",
    ),
    "scalar log_probs": (
        lambda: offpolicy.per_decision_ratios(0.0, 0.0, terminated=False, truncated=False),
        ValueError,
        "`log_probs`",
    ),
    "terminated shape": (
        lambda: offpolicy.trajectory_ratios(_LP, _LP, terminated=_FLAGS[:, :1], truncated=_FLAGS),
        InputError,
        "`terminated`",
    ),
    "truncated dtype": (
        lambda: offpolicy.per_decision_ratios(
            _LP, _LP, terminated=_FLAGS, truncated=_FLAGS.astype(np.complex64)
        ),
        TypeError,
        "`truncated`",
    ),
    "rho_bar": (
        lambda: offpolicy.truncated_ratios(_LP, _LP, rho_bar=-1.0),
        ValueError,
        "`rho_bar`",
    ),
    "c_bar": (lambda: offpolicy.truncated_ratios(_LP, _LP, c_bar=0.0), ValueError, "`c_bar`"),
    "max_log_ratio": (
        lambda: offpolicy.importance_ratios(_LP, _LP, max_log_ratio=0.0),
        ValueError,
        "`max_log_ratio`",
    ),
    "weighting": (
        lambda: offpolicy.off_policy_pg_loss(_LP, _LP, _LP, **_KW, weighting="x"),
        ValueError,
        "`weighting`",
    ),
    "loss log_probs shape": (
        lambda: offpolicy.off_policy_pg_loss(_LP[:2], _LP, _LP, **_KW),
        InputError,
        "`log_probs`",
    ),
    "gamma": (
        lambda: offpolicy.per_decision_returns(
            _LP, _LP, _LP, terminated=_FLAGS, truncated=_FLAGS, gamma=1.5
        ),
        ValueError,
        "`gamma`",
    ),
    "int rewards": (
        lambda: offpolicy.per_decision_returns(_LP, _LP, _FLAGS.astype(int), **_KW),
        TypeError,
        "`rewards`",
    ),
    "axis": (lambda: offpolicy.self_normalized_weights(_LP, axis=2), ValueError, "`axis`"),
    "mask": (
        lambda: offpolicy.self_normalized_weights(_LP, mask=_FLAGS[:1]),
        InputError,
        "`mask`",
    ),
    "values": (
        lambda: offpolicy.weighted_importance_sampling(_LP, _LP[:, :1]),
        InputError,
        "`values`",
    ),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_names_the_argument(case):
    call, error, message = BAD_INPUTS[case]
    assert_input_error(call, error, message)


# ------------------------------------------------------------ the calling convention


def _layout(fn):
    """The signature as text without annotations or default values: `a, b=, *, c, d=`."""
    parts, star = [], False
    for p in inspect.signature(fn).parameters.values():
        if p.kind is p.KEYWORD_ONLY and not star:
            parts.append("*")
            star = True
        parts.append(p.name + ("=" if p.default is not p.empty else ""))
    return ", ".join(parts)


SIGNATURES = {
    "importance_ratios": (
        "log_probs, behavior_log_probs, *, log=, max_log_ratio=, differentiate_ratios="
    ),
    "per_decision_ratios": (
        "log_probs, behavior_log_probs, *, terminated, truncated, log=, max_log_ratio=, "
        "differentiate_ratios="
    ),
    "trajectory_ratios": (
        "log_probs, behavior_log_probs, *, terminated, truncated, log=, max_log_ratio=, "
        "differentiate_ratios="
    ),
    "truncated_ratios": (
        "log_probs, behavior_log_probs, *, rho_bar=, c_bar=, max_log_ratio=, differentiate_ratios="
    ),
    "per_decision_returns": (
        "log_probs, behavior_log_probs, rewards, next_values=, *, terminated, truncated, "
        "gamma, max_log_ratio=, differentiate_targets="
    ),
    "off_policy_pg_loss": (
        "log_probs, behavior_log_probs, rewards, next_values=, *, terminated, truncated, "
        "gamma, weighting=, mask=, max_log_ratio="
    ),
    "self_normalized_weights": "log_weights, *, mask=, axis=",
    "weighted_importance_sampling": "log_weights, values, *, mask=, axis=",
}


def test_signatures_follow_the_calling_convention():
    public = {name for name in offpolicy.__all__ if not inspect.isclass(getattr(offpolicy, name))}
    assert public == set(SIGNATURES)
    for name, layout in SIGNATURES.items():
        assert _layout(getattr(offpolicy, name)) == layout, name


def test_flags_and_gamma_cannot_be_passed_by_position_or_left_out():
    with pytest.raises(TypeError, match="positional"):
        offpolicy.per_decision_ratios(_LP, _LP, _FLAGS, _FLAGS)
    with pytest.raises(TypeError, match="truncated"):
        offpolicy.trajectory_ratios(_LP, _LP, terminated=_FLAGS)
    with pytest.raises(TypeError, match="gamma"):
        offpolicy.per_decision_returns(_LP, _LP, _LP, terminated=_FLAGS, truncated=None)
    with pytest.raises(TypeError, match="positional"):
        offpolicy.off_policy_pg_loss(_LP, _LP, _LP, None, _FLAGS, _FLAGS, 0.9)
