"""critics.py against numpy loops, linear-algebra solves, and exact tabular truth.

The TD fixed point, the natural gradient and the TRPO closed form are computed in numpy
from their definitions; float64 cases switch x64 on inside the test only.
"""

import functools
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pgjax import InputError
from pgjax.estimators import critics
from tests import reference
from tests.conftest import tolerance
from tests.estimators import assert_input_error

# Shared jitted functions: one compilation per shape and static argument.
_UPDATE_STATIC = ("reduction",)
mc_update = jax.jit(critics.linear_mc_update, static_argnames=_UPDATE_STATIC)
td0_update = jax.jit(critics.linear_td0_update, static_argnames=_UPDATE_STATIC)
n_step_update = jax.jit(critics.linear_n_step_update, static_argnames=("n",) + _UPDATE_STATIC)
critic_update = jax.jit(critics.linear_critic_update, static_argnames=_UPDATE_STATIC)
natural_gradient = jax.jit(critics.natural_gradient, static_argnames=("solver", "max_iters"))
fit_compatible_critic = jax.jit(critics.fit_compatible_critic)


# ---------------------------------------------------------------- linear critics


def _critic_batch(dtype, shape=(6, 2), d=3, seed=0):
    rng = np.random.default_rng(seed)
    features = rng.normal(size=shape + (d,)).astype(dtype)
    next_features = rng.normal(size=shape + (d,)).astype(dtype)
    rewards = rng.normal(size=shape).astype(dtype)
    terminated = rng.uniform(size=shape) < 0.2
    truncated = (rng.uniform(size=shape) < 0.2) & ~terminated
    gamma = rng.uniform(0.6, 1.0, size=shape).astype(dtype)
    mask = rng.uniform(size=shape) < 0.8
    params = rng.normal(size=d).astype(dtype)
    return params, features, next_features, rewards, terminated, truncated, gamma, mask


def _numpy_update(params, features, targets, step_size, mask, reduction):
    """κ + α Σ_{valid t,b} (target − ψᵀκ)ψ, divided by the count for "mean"; one loop."""
    kappa = np.asarray(params, np.float64)
    total, count = np.zeros_like(kappa), 0
    for index in np.ndindex(*targets.shape):
        if mask[index]:
            psi = np.asarray(features[index], np.float64)
            total += (targets[index] - psi @ kappa) * psi
            count += 1
    if reduction == "mean":
        total /= max(count, 1)
    return kappa + step_size * total


@pytest.mark.parametrize("kind", ["mc", "mc_bootstrap", "td0", "n_step_2", "n_step_long", "given"])
@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_linear_critic_updates_match_numpy_loop(kind, reduction, float_dtype):
    params, psi, next_psi, r, term, trunc, gamma, mask = _critic_batch(float_dtype, seed=2)
    assert term.any() and trunc.any()  # both kinds of episode end are exercised
    alpha = 0.1
    v_next = np.asarray(next_psi, np.float64) @ np.asarray(params, np.float64)
    v = np.asarray(psi, np.float64) @ np.asarray(params, np.float64)
    kw = dict(
        terminated=term,
        truncated=trunc,
        gamma=gamma,
        step_size=alpha,
        mask=mask,
        reduction=reduction,
    )
    if kind == "mc":
        targets = reference.discounted_returns(r, terminated=term, truncated=trunc, gamma=gamma)
        got = mc_update(params, r, psi, **kw)
    elif kind == "mc_bootstrap":
        targets = reference.discounted_returns(
            r, v_next, terminated=term, truncated=trunc, gamma=gamma
        )
        got = mc_update(params, r, psi, next_psi, **kw)
    elif kind == "td0":  # a truncated step bootstraps like any other: `trunc` changes nothing
        targets = r + gamma * np.where(term, 0.0, v_next)
        got = td0_update(params, r, psi, next_psi, **kw)
    elif kind.startswith("n_step"):
        n = 2 if kind == "n_step_2" else 10
        targets = reference.n_step_returns(
            r, v_next, terminated=term, truncated=trunc, gamma=gamma, n=n
        )
        got = n_step_update(params, r, psi, next_psi, n=n, **kw)
    else:
        targets = v + np.asarray(r, np.float64)
        got = critic_update(
            params,
            psi,
            targets.astype(float_dtype),
            step_size=alpha,
            mask=mask,
            reduction=reduction,
        )
    want = _numpy_update(params, psi, targets, alpha, mask, reduction)
    assert got.dtype == float_dtype
    np.testing.assert_allclose(got, want, **tolerance(float_dtype))


def test_sum_reduction_adds_up_over_columns_under_vmap():
    params, psi, next_psi, r, term, trunc, gamma, _mask = _critic_batch(np.float32)
    kw = dict(n=2, step_size=0.1, reduction="sum")
    batched = n_step_update(
        params, r, psi, next_psi, terminated=term, truncated=trunc, gamma=gamma, **kw
    )

    def column(r, psi, next_psi, term, trunc, gamma):
        return critics.linear_n_step_update(
            params, r, psi, next_psi, terminated=term, truncated=trunc, gamma=gamma, **kw
        )

    per_column = jax.jit(jax.vmap(column, in_axes=1))(r, psi, next_psi, term, trunc, gamma)
    np.testing.assert_allclose(
        batched - params, np.sum(per_column - params, axis=0), rtol=1e-5, atol=1e-6
    )


def test_sarsa_update_of_a_q_critic_matches_numpy_loop():
    # Q_w(s, a) = φ(s, a)ᵀw with one-hot φ over 3 states × 2 actions; QAC's critic step.
    rng = np.random.default_rng(1)
    s, a = rng.integers(3, size=(5, 4)), rng.integers(2, size=(5, 4))
    s2, a2 = rng.integers(3, size=(5, 4)), rng.integers(2, size=(5, 4))
    phi = np.eye(6, dtype=np.float32)
    r = rng.normal(size=(5, 4)).astype(np.float32)
    term = rng.uniform(size=(5, 4)) < 0.3
    w = rng.normal(size=6).astype(np.float32)
    got = td0_update(
        w,
        r,
        phi[2 * s + a],
        phi[2 * s2 + a2],
        terminated=term,
        truncated=None,
        gamma=0.9,
        step_size=0.5,
    )
    want = w.astype(np.float64)
    delta_sum = np.zeros(6)
    for index in np.ndindex(5, 4):
        q = w[2 * s[index] + a[index]]
        q_next = 0.0 if term[index] else w[2 * s2[index] + a2[index]]
        delta_sum[2 * s[index] + a[index]] += r[index] + 0.9 * q_next - q
    want = want + 0.5 * delta_sum / 20
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


@jax.jit
def _run_td0(kappa, psi, next_psi, rewards):
    def sweep(_, kappa):
        return critics.linear_td0_update(
            kappa,
            rewards,
            psi,
            next_psi,
            terminated=jnp.zeros(rewards.shape, bool),
            truncated=None,
            gamma=0.9,
            step_size=0.5,
        )

    return jax.lax.fori_loop(0, 3000, sweep, kappa)


def test_td0_converges_to_the_td_fixed_point():
    # A 3-state chain whose transition counts are a circulation: the 9 transitions below
    # occur in exactly the stationary proportions d(s)P(s'|s) (d uniform, P = C/3), so
    # the "mean" update is the expected TD(0) update.
    counts = np.array([[0, 2, 1], [1, 1, 1], [2, 0, 1]])
    transitions = [(s, s2) for s in range(3) for s2 in range(3) for _ in range(counts[s, s2])]
    states, successors = map(np.array, zip(*transitions, strict=False))
    features = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    reward = np.array([1.0, 0.0, -2.0])  # r(s)
    gamma = 0.9
    d, P = np.full(3, 1 / 3), counts / 3
    D = np.diag(d)
    A = features.T @ D @ (features - gamma * P @ features)
    b = features.T @ D @ reward
    fixed_point = np.linalg.solve(A, b)
    # not the least-squares projection of the true V: the test can tell them apart
    v_true = np.linalg.solve(np.eye(3) - gamma * P, reward)
    projection = np.linalg.solve(features.T @ D @ features, features.T @ D @ v_true)
    assert np.max(np.abs(projection - fixed_point)) > 1e-2
    with jax.enable_x64(True):
        kappa = _run_td0(jnp.zeros(2), features[states], features[successors], reward[states])
        np.testing.assert_allclose(kappa, fixed_point, rtol=1e-9, atol=1e-9)


# -------------------------------------------------------- Fisher, CG, natural gradient


def _pytree_scores(n_samples=40, seed=2):
    rng = np.random.default_rng(seed)
    scores = {"a": rng.normal(size=(n_samples, 2, 2)), "b": rng.normal(size=(n_samples, 3))}
    flat = np.concatenate([scores["a"].reshape(n_samples, 4), scores["b"]], axis=1)
    weights = rng.uniform(0.1, 1.0, size=n_samples)
    grad = {"a": rng.normal(size=(2, 2)), "b": rng.normal(size=3)}
    flat_grad = np.concatenate([grad["a"].reshape(-1), grad["b"]])
    return scores, flat, weights, grad, flat_grad


def _flat(tree):
    return np.concatenate([np.asarray(tree["a"]).reshape(-1), np.asarray(tree["b"])])


def test_fisher_and_cg_natural_gradient_match_a_dense_solve():
    scores, G, weights, grad, g = _pytree_scores()
    p = weights / weights.sum()
    fisher = (G * p[:, None]).T @ G
    damping = 1e-2
    want = np.linalg.solve(fisher + damping * np.eye(7), g)
    with jax.enable_x64(True):
        np.testing.assert_allclose(
            critics.fisher_matrix(scores, weights=weights), fisher, rtol=1e-12
        )
        fv = critics.fisher_vector_product(scores, grad, weights=weights)
        np.testing.assert_allclose(_flat(fv), fisher @ g, rtol=1e-12)
        np.testing.assert_allclose(critics.compatible_features(scores), G, rtol=0, atol=0)
        for solver in ("cg", "dense"):
            got = natural_gradient(
                grad, scores, damping=damping, weights=weights, solver=solver, max_iters=7
            )
            np.testing.assert_allclose(_flat(got), want, rtol=1e-8, atol=1e-10)
        # generic operator: the same product as a callable
        fvp = functools.partial(critics.fisher_vector_product, scores, weights=weights)
        got = critics.natural_gradient(grad, fvp=fvp, damping=damping, max_iters=7)
        np.testing.assert_allclose(_flat(got), want, rtol=1e-8, atol=1e-10)
        # the plain CG solver on a dense SPD matrix, stopping early by tolerance
        result = critics.conjugate_gradient(
            lambda v: (fisher + damping * np.eye(7)) @ v, g, max_iters=50, tol=1e-12
        )
        np.testing.assert_allclose(result.x, want, rtol=1e-8, atol=1e-10)
        assert int(result.iterations) <= 8 and float(result.residual_norm) < 1e-10


def _contextual_bandit():
    """Softmax over features φ(s, a)ᵀθ; 3 states, 3 actions, 4 features; exact quantities."""
    rng = np.random.default_rng(3)
    phi = rng.normal(size=(3, 3, 4))
    theta = rng.normal(size=4)
    d = np.array([0.5, 0.3, 0.2])
    reward = rng.normal(size=(3, 3))  # R(s, a) = Q^π(s, a) in a one-step MDP

    def policy(theta):
        logits = phi @ theta
        e = np.exp(logits - logits.max(axis=1, keepdims=True))
        return e / e.sum(axis=1, keepdims=True)

    pi = policy(theta)
    scores = phi - np.einsum("sb,sbk->sk", pi, phi)[:, None, :]  # φ(s,a) − E_π φ(s,·)
    weight = d[:, None] * pi
    grad_j = np.einsum("sa,sak->k", weight * reward, scores)
    fisher = np.einsum("sa,sak,sal->kl", weight, scores, scores)

    # the policy-gradient theorem against central finite differences of J(θ)
    def objective(theta):
        return np.sum(d[:, None] * policy(theta) * reward)

    eps = 1e-6
    fd = np.array(
        [(objective(theta + eps * e) - objective(theta - eps * e)) / (2 * eps) for e in np.eye(4)]
    )
    np.testing.assert_allclose(grad_j, fd, rtol=1e-6, atol=1e-9)
    return phi, theta, d, pi, reward, scores, weight, grad_j, fisher


def test_compatible_critic_fitted_to_true_q_is_the_natural_gradient():
    _phi, _theta, _d, _pi, reward, scores, weight, grad_j, fisher = _contextual_bandit()
    natural = np.linalg.solve(fisher, grad_j)
    with jax.enable_x64(True):
        w = fit_compatible_critic(scores, reward, weights=weight)
        np.testing.assert_allclose(w, natural, rtol=1e-5, atol=1e-5)
        for solver in ("dense", "cg"):
            got = natural_gradient(grad_j, scores, weights=weight, solver=solver, max_iters=4)
            np.testing.assert_allclose(got, natural, rtol=1e-5, atol=1e-5)
        # the ridge is the damping: (F + λI)⁻¹∇J
        w_ridge = fit_compatible_critic(scores, reward, weights=weight, ridge=0.1)
        np.testing.assert_allclose(
            w_ridge, np.linalg.solve(fisher + 0.1 * np.eye(4), grad_j), rtol=1e-8
        )


def test_hessian_of_the_kl_is_the_fisher_matrix():
    phi, theta, d, pi, _reward, _scores, _weight, _grad_j, fisher = _contextual_bandit()
    v = np.linspace(-1.0, 1.0, 4)
    with jax.enable_x64(True):
        phi_j, pi_old = jnp.asarray(phi), jnp.asarray(pi)

        def kl(theta):  # E_{s∼d} KL(π_old(·|s) ‖ πθ(·|s))
            log_pi = jax.nn.log_softmax(phi_j @ theta, axis=1)
            return jnp.sum(d[:, None] * pi_old * (jnp.log(pi_old) - log_pi))

        fvp = critics.hessian_vector_product(kl, jnp.asarray(theta))
        np.testing.assert_allclose(fvp(jnp.asarray(v)), fisher @ v, rtol=1e-10, atol=1e-12)


def test_singular_fisher_and_zero_gradient_stay_finite():
    # tabular softmax: scores sum to zero over actions, so F is singular
    rng = np.random.default_rng(4)
    pi = rng.dirichlet(np.ones(3), size=2)  # [2 states, 3 actions]
    scores = np.zeros((2, 3, 2, 3))
    for s in range(2):
        for a in range(3):
            scores[s, a, s] = np.eye(3)[a] - pi[s]
    weights = 0.5 * pi
    grad = rng.normal(size=(2, 3))
    with jax.enable_x64(True):
        got = natural_gradient(grad, scores, weights=weights, damping=1e-3, max_iters=10)
        assert np.all(np.isfinite(got))
        zero = critics.natural_gradient(np.zeros((2, 3)), scores, weights=weights)
        np.testing.assert_array_equal(zero, 0.0)
        w = critics.fit_compatible_critic(scores, rng.normal(size=(2, 3)), weights=weights)
        assert np.all(np.isfinite(w))


# -------------------------------------------------------------------------------- TRPO

_F = np.array([[2.0, 0.5, 0.0], [0.5, 1.0, 0.2], [0.0, 0.2, 0.5]])
_G = np.array([0.3, -0.4, 0.8])
_THETA0 = {"w": np.array([0.1, -0.2]), "b": np.array([0.5])}


def _d(params):
    return jnp.concatenate([params["b"], params["w"]]) - jnp.array([0.5, 0.1, -0.2])


def _quadratic(curvature):
    """L(θ) = gᵀΔ − ½ c ΔᵀΔ with Δ = θ − θ₀ in ravel order (b, w)."""

    def surrogate(params):
        d = _d(params)
        return jnp.dot(_G, d) - 0.5 * curvature * jnp.dot(d, d)

    return surrogate


def _kl(scale):
    return lambda params: 0.5 * scale * _d(params) @ (_F @ _d(params))


def _fvp(v):
    flat = _F @ jnp.concatenate([v["b"], v["w"]])
    return {"b": flat[:1], "w": flat[1:]}


def _trpo(surrogate_fn, kl_fn, **kw):
    step = functools.partial(critics.trpo_step, surrogate_fn, kl_fn, **kw)
    return jax.jit(step)


def _closed_form(delta, damping):
    step = np.linalg.solve(_F + damping * np.eye(3), _G)
    beta = np.sqrt(2 * delta / (step @ (_F + damping * np.eye(3)) @ step))
    return beta * step


def test_trpo_full_step_matches_the_closed_form():
    delta, damping = 0.01, 1e-3
    with jax.enable_x64(True):
        step = _trpo(_quadratic(0.1), _kl(1.0), max_kl=delta, damping=damping)
        new, info = step(_THETA0)
        full = _closed_form(delta, damping)
        got = np.asarray(_d(new))
        np.testing.assert_allclose(got, full, rtol=1e-8)
        assert float(info.step_fraction) == 1.0 and int(info.backtracks) == 0
        assert float(info.kl) <= delta
        np.testing.assert_allclose(info.kl, 0.5 * full @ _F @ full, rtol=1e-10)
        np.testing.assert_allclose(info.improvement, _G @ full - 0.05 * full @ full, rtol=1e-10)
        np.testing.assert_allclose(info.expected_improvement, _G @ full, rtol=1e-10)


def test_trpo_backtracks_when_the_full_step_breaks_the_constraint():
    delta, damping = 0.01, 1e-3
    with jax.enable_x64(True):
        # the true KL is 3x its quadratic model: the full step has KL ≈ 3δ, half of it 0.75δ
        step = _trpo(_quadratic(0.1), _kl(3.0), max_kl=delta, damping=damping, fvp=_fvp)
        new, info = step(_THETA0)
        full = _closed_form(delta, damping)
        np.testing.assert_allclose(np.asarray(_d(new)), 0.5 * full, rtol=1e-8)
        assert float(info.step_fraction) == 0.5 and int(info.backtracks) == 1
        assert float(info.kl) <= delta
        # no candidate improves a sharply curved surrogate: the parameters stay put
        stuck = _trpo(_quadratic(1e3), _kl(1.0), max_kl=delta, line_search_steps=3)
        new, info = stuck(_THETA0)
        np.testing.assert_array_equal(new["w"], _THETA0["w"])
        np.testing.assert_array_equal(new["b"], _THETA0["b"])
        assert float(info.step_fraction) == 0.0 and int(info.backtracks) == 3
        # zero gradient: β = 0, a finite no-op
        flat = _trpo(lambda p: jnp.sum(0.0 * p["w"]), _kl(1.0), max_kl=delta)
        new, info = flat(_THETA0)
        assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves((new, info)))
        np.testing.assert_array_equal(new["w"], _THETA0["w"])


# ---------------------------------------------------------------------------- bad input

_P = np.zeros(3, np.float32)
_PSI = np.zeros((4, 2, 3), np.float32)
_R = np.zeros((4, 2), np.float32)
_FLAGS = np.zeros((4, 2), bool)
_KW = dict(terminated=_FLAGS, truncated=None, gamma=0.9, step_size=0.1)
_SCORES = np.zeros((5, 3), np.float32)

BAD_INPUTS = {
    "params rank": (
        lambda: critics.linear_td0_update(_P[None], _R, _PSI, _PSI, **_KW),
        ValueError,
        "`params`",
    ),
    "features dim": (
        lambda: critics.linear_mc_update(_P[:2], _R, _PSI, **_KW),
        ValueError,
        "`features`",
    ),
    "next_features shape": (
        lambda: critics.linear_td0_update(_P, _R, _PSI, _PSI[:2], **_KW),
        InputError,
        "`next_features`",
    ),
    "rewards shape": (
        lambda: critics.linear_td0_update(_P, _R[:3], _PSI, _PSI, **_KW),
        InputError,
        "`rewards`",
    ),
    "int rewards": (
        lambda: critics.linear_td0_update(_P, _FLAGS.astype(int), _PSI, _PSI, **_KW),
        TypeError,
        "`rewards`",
    ),
    "step_size": (
        lambda: critics.linear_td0_update(_P, _R, _PSI, _PSI, **{**_KW, "step_size": -0.1}),
        ValueError,
        "`step_size`",
    ),
    "reduction": (
        lambda: critics.linear_critic_update(_P, _PSI, _R, step_size=0.1, reduction="max"),
        ValueError,
        "`reduction`",
    ),
    "targets shape": (
        lambda: critics.linear_critic_update(_P, _PSI, _R[:, :1], step_size=0.1),
        InputError,
        "`targets`",
    ),
    "n": (
        lambda: critics.linear_n_step_update(_P, _R, _PSI, _PSI, **_KW, n=0),
        ValueError,
        "`n`",
    ),
    "gamma": (
        lambda: critics.linear_mc_update(_P, _R, _PSI, **{**_KW, "gamma": 1.2}),
        ValueError,
        "`gamma`",
    ),
    "terminated shape": (
        lambda: critics.linear_mc_update(_P, _R, _PSI, **{**_KW, "terminated": _FLAGS[:1]}),
        InputError,
        "`terminated`",
    ),
    "int scores": (lambda: critics.fisher_matrix(np.zeros((5, 3), int)), TypeError, "`scores`"),
    "grad structure": (
        lambda: critics.natural_gradient({"a": _P}, {"b": _SCORES}),
        ValueError,
        "`grad`",
    ),
    "grad shape": (lambda: critics.natural_gradient(_P[:2], _SCORES), ValueError, "`grad`"),
    "neither scores nor fvp": (lambda: critics.natural_gradient(_P), TypeError, "`scores`"),
    "solver": (lambda: critics.natural_gradient(_P, _SCORES, solver="lu"), ValueError, "`solver`"),
    "damping": (
        lambda: critics.natural_gradient(_P, _SCORES, damping=-1.0),
        ValueError,
        "`damping`",
    ),
    "weights shape": (
        lambda: critics.fisher_matrix(_SCORES, weights=np.ones(4)),
        ValueError,
        "`weights`",
    ),
    "targets": (
        lambda: critics.fit_compatible_critic(_SCORES, np.zeros(4, np.float32)),
        ValueError,
        "`targets`",
    ),
    "ridge": (
        lambda: critics.fit_compatible_critic(_SCORES, np.zeros(5, np.float32), ridge=-1.0),
        ValueError,
        "`ridge`",
    ),
    "max_iters": (
        lambda: critics.conjugate_gradient(lambda v: v, _P, max_iters=0),
        ValueError,
        "`max_iters`",
    ),
    "max_kl": (
        lambda: critics.trpo_step(_quadratic(0.1), _kl(1.0), _THETA0, max_kl=0.0),
        ValueError,
        "`max_kl`",
    ),
    "backtrack_ratio": (
        lambda: critics.trpo_step(
            _quadratic(0.1), _kl(1.0), _THETA0, max_kl=0.01, backtrack_ratio=1.5
        ),
        ValueError,
        "`backtrack_ratio`",
    ),
    "td0 truncated shape": (
        lambda: critics.linear_td0_update(_P, _R, _PSI, _PSI, **{**_KW, "truncated": _FLAGS[:1]}),
        InputError,
        "`truncated`",
    ),
    "td0 truncated dtype": (
        lambda: critics.linear_td0_update(
            _P, _R, _PSI, _PSI, **{**_KW, "truncated": _FLAGS.astype(np.float32)}
        ),
        InputError,
        "`truncated` must be a boolean array",
    ),
    "matvec": (
        lambda: critics.conjugate_gradient(_P, _P),
        InputError,
        r"`matvec` must be callable as matvec\(v\)",
    ),
    "matvec arity": (
        lambda: critics.conjugate_gradient(lambda u, v: v, _P),
        InputError,
        r"`matvec` must be callable as matvec\(v\), got a callable of signature",
    ),
    "hessian fn": (
        lambda: critics.hessian_vector_product(_THETA0, _quadratic(0.1)),
        InputError,
        r"`fn` must be callable as fn\(params\)",
    ),
    "fvp": (
        lambda: critics.natural_gradient(_P, fvp=np.eye(3)),
        InputError,
        r"`fvp` must be callable as fvp\(v\)",
    ),
    "surrogate_fn": (
        lambda: critics.trpo_step(_THETA0, _kl(1.0), _THETA0, max_kl=0.01),
        InputError,
        r"`surrogate_fn` must be callable as surrogate_fn\(params\)",
    ),
    "kl_fn": (
        lambda: critics.trpo_step(_quadratic(0.1), None, _THETA0, max_kl=0.01),
        InputError,
        r"`kl_fn` must be callable as kl_fn\(params\), got None",
    ),
    "kl_fn arity": (
        lambda: critics.trpo_step(_quadratic(0.1), lambda: 0.0, _THETA0, max_kl=0.01),
        InputError,
        r"`kl_fn` must be callable as kl_fn\(params\)",
    ),
    "trpo fvp": (
        lambda: critics.trpo_step(_quadratic(0.1), _kl(1.0), _THETA0, max_kl=0.01, fvp=_F),
        InputError,
        r"`fvp` must be callable as fvp\(v\)",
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


_OPTIONS = "step_size, mask=, reduction="
SIGNATURES = {
    "linear_critic_update": f"params, features, targets, *, {_OPTIONS}",
    "linear_mc_update": (
        f"params, rewards, features, next_features=, *, terminated, truncated, gamma, {_OPTIONS}"
    ),
    "linear_td0_update": (
        f"params, rewards, features, next_features, *, terminated, truncated, gamma, {_OPTIONS}"
    ),
    "linear_n_step_update": (
        f"params, rewards, features, next_features, *, terminated, truncated, gamma, n, {_OPTIONS}"
    ),
    "compatible_features": "scores, *, sample_ndim=",
    "fit_compatible_critic": "scores, targets, *, weights=, ridge=",
    "fisher_matrix": "scores, *, sample_ndim=, weights=",
    "fisher_vector_product": "scores, v, *, weights=",
    "conjugate_gradient": "matvec, b, *, max_iters=, tol=",
    "hessian_vector_product": "fn, params",
    "natural_gradient": ("grad, scores=, *, fvp=, damping=, weights=, solver=, max_iters=, tol="),
    "trpo_step": (
        "surrogate_fn, kl_fn, params, *, max_kl, fvp=, damping=, cg_iters=, backtrack_ratio=, "
        "line_search_steps="
    ),
}


def test_signatures_follow_the_calling_convention():
    public = {name for name in critics.__all__ if not inspect.isclass(getattr(critics, name))}
    assert public == set(SIGNATURES)
    for name, layout in SIGNATURES.items():
        assert _layout(getattr(critics, name)) == layout, name


def test_flags_and_gamma_cannot_be_passed_by_position_or_left_out():
    with pytest.raises(TypeError, match="positional"):
        critics.linear_td0_update(_P, _R, _PSI, _PSI, _FLAGS, None, 0.9, step_size=0.1)
    with pytest.raises(TypeError, match="truncated"):
        critics.linear_td0_update(_P, _R, _PSI, _PSI, terminated=_FLAGS, gamma=0.9, step_size=0.1)
    with pytest.raises(TypeError, match="'n'"):
        critics.linear_n_step_update(_P, _R, _PSI, _PSI, **_KW)


def test_a_truncated_step_leaves_the_td0_target_unchanged():
    params, psi, next_psi, r, term, trunc, gamma, mask = _critic_batch(np.float32, seed=2)
    assert trunc.any()
    kw = dict(terminated=term, gamma=gamma, step_size=0.1, mask=mask)
    np.testing.assert_array_equal(
        td0_update(params, r, psi, next_psi, truncated=trunc, **kw),
        td0_update(params, r, psi, next_psi, truncated=None, **kw),
    )
