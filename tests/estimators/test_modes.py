"""Every public estimator in all three modes: the same answer, or the same error, eagerly,
under ``jax.jit`` and under ``jax.vmap`` (issue 28, item 2; ``docs/design.md``, "Array
conventions").

EXAMPLES holds one small call of every public function of :mod:`pgjax.estimators`: its
array arguments (drawn from a seeded numpy generator; PRNG keys among them), with every
static option — Python ints such as ``n`` or ``num_samples``, strings, bools and the
callables — closed over. Under ``jit`` the array arguments are traced; under ``vmap``
the call is mapped over a leading axis of two draws, and each row must be the eager
call on that row. Each example also has a bad call refused by a static property (a
shape, a dtype, a number array passed as a flag or mask, a non-callable, a static
option): its :class:`pgjax.InputError` must read the same in every mode.

The modes are chex's variants. An answer is the eager call's (the reference, computed
once) under ``with_jit``, of the call and of the vmapped call; an error is the same under
``without_jit`` and ``with_jit``, of the call and of the vmapped call, so that vmap runs
both eagerly and jitted.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl.testing import parameterized
from jax.flatten_util import ravel_pytree

import pgjax
import pgjax.estimators as estimators
from pgjax.estimators import CEMState, ESPopulation

# One set of small shapes for everything: each distinct shape is a compilation.
T, B, D, A, N = 4, 2, 3, 3, 6  # time, batch, features/parameters, actions, samples
H, S = T, A  # rollout horizon, state (= action) size of the differentiable system

# Tolerances of a float32 comparison between modes. The answers are equal up to float32
# rounding: jit fuses elementwise work and may reorder sums (and XLA's fused exp/log may
# round differently from the eager kernels), a vmapped call computes a batched version
# of the same ops. A handful of ulps of float32 (eps ≈ 1.2e-7) per operation through a
# chain of a few dozen operations stays within rtol 1e-5; atol 1e-6 covers results that
# are near zero by cancellation (advantages, centered sums).
TOLERANCE = dict(rtol=1e-5, atol=1e-6)


class Example(NamedTuple):
    """One call of a public estimator in the three modes."""

    call: Callable  # call(*arrays): the estimator with its static options closed over
    draw: Callable  # draw(rng) -> the array arguments of `call` (pytrees, keys allowed)
    bad: Callable  # bad(rng) -> the array arguments of a call refused statically
    argument: str  # the argument that the refusal names
    bad_call: Callable | None = None  # the refused call, when it is not `call`


# --------------------------------------------------------------------------- draws


def _normal(rng, *shape):
    return rng.normal(size=shape).astype(np.float32)


def _flags(rng, shape=(T, B), p=0.3):
    return rng.random(shape) < p


def _unit(rng, low=0.5, high=0.99, shape=()):
    return np.asarray(rng.uniform(low, high, size=shape), np.float32)


def _key(rng):
    return jax.random.key(int(rng.integers(2**31)))


def _actions(rng, shape=(T, B), size=A):
    return rng.integers(0, size, size=shape).astype(np.int32)


def _with(draw: Callable, index: int, change: Callable) -> Callable:
    """The draw with its argument `index` changed (the bad call of an example)."""

    def bad(rng):
        args = list(draw(rng))
        args[index] = change(args[index])
        return tuple(args)

    return bad


def _as_float(x):  # a number array where booleans (flags, masks) are wanted
    return np.asarray(x, np.float32)


def _as_int(x):  # an integer array where floats are wanted, or a 0/1 flag
    return np.asarray(x).astype(np.int32)


def _discount(x):  # an rlax-style discount (0.99, 0 at a terminal) passed as a flag
    return np.where(x, 0.0, 0.99).astype(np.float32)


def _short(x):  # one step (or entry) too few along the first axis: a wrong shape
    return np.asarray(x)[:-1]


def _narrow(x):  # one entry too few along the last axis
    return np.asarray(x)[..., :-1]


def _pair(x):  # a scalar option passed as a shape-(2,) array
    return np.stack([x, x])


# The per-step draws of the returns and advantages: r, V, V', terminated, truncated, γ.
def _steps(rng):
    return (
        _normal(rng, T, B),
        _normal(rng, T, B),
        _normal(rng, T, B),
        _flags(rng),
        _flags(rng),
        _unit(rng),
    )


def _steps_per_step_gamma(rng):
    r, v, nv, term, trunc, _ = _steps(rng)
    return r, v, nv, term, trunc, _unit(rng, shape=(T, B))


def _log_probs(rng):  # log π, log μ (or log π_old)
    return _normal(rng, T, B) - 1.0, _normal(rng, T, B) - 1.0


def _score_tree(rng, sample=(N,)):  # per-sample scores of a two-leaf parameter pytree
    return {"w": _normal(rng, *sample, D), "b": _normal(rng, *sample)}


def _spd(rng, n=D):  # a symmetric positive-definite matrix
    m = _normal(rng, n, n)
    return (m @ m.T + n * np.eye(n)).astype(np.float32)


# ------------------------------------------------------------------ the callables
# Closed over by every example that takes them: each is one Python object, so its
# compilations are shared between the modes.


def _quadratic(key, params):  # objective(key, params) of the derivative-free estimators
    x = params["x"]
    return -jnp.sum(jnp.square(x - 1.0)) + 0.1 * jax.random.normal(key, (), x.dtype)


def _policy(params, state):  # policy(params, state) -> (mean, std) of a Gaussian
    return state @ params["w"], jnp.exp(params["log_std"])


def _step(state, action, env_input):  # (next_state, reward) of a differentiable system
    reward = -jnp.sum(jnp.square(state), axis=-1) - 0.1 * jnp.sum(jnp.square(action), axis=-1)
    return 0.9 * state + 0.1 * action, reward


def _rollout_args(rng):  # params, s₀ [B, S], ε [H, B, S]
    params = {"w": 0.3 * _normal(rng, S, S), "log_std": _unit(rng, -1.5, -0.5, (S,))}
    return params, _normal(rng, B, S), _normal(rng, H, B, S)


def _mean_fn(params, state):  # μθ(s) [A] of one state [S]
    return jnp.tanh(state @ params["w"]) + params["b"]


def _sample_fn(params, key):  # one sample x ~ N(μ, I)
    return params["mu"] + jax.random.normal(key, params["mu"].shape, params["mu"].dtype)


def _log_prob_fn(params, x):  # log N(x; μ, I) up to a constant
    return -0.5 * jnp.sum(jnp.square(x - params["mu"]))


def _f(x):  # the black-box f of the score-function estimator
    return jnp.sum(jnp.sin(x))


def _fourth_power(params):  # a scalar function of a pytree with a nonconstant Hessian
    return jnp.sum(params["x"] ** 4) / 4 + jnp.sum(params["x"]) ** 2


_UNRAVEL_D = ravel_pytree({"x": jnp.zeros(D)})[1]  # the ES populations' parameter pytree


def _trpo(g, m, params):
    # L(θ') = gᵀθ' − ¼‖θ'‖², KL(θ, θ') = ½(θ' − θ)ᵀ M (θ' − θ): both smooth, M ≻ 0, and
    # the damped full step stays inside the trust region (accepted with no backtrack).
    def surrogate(p):
        return jnp.vdot(g, p) - 0.25 * jnp.vdot(p, p)

    def kl(p):
        d = p - jax.lax.stop_gradient(params)
        return 0.5 * d @ m @ d

    return pgjax.trpo_step(surrogate, kl, params, max_kl=0.01, damping=0.1, cg_iters=D)


# ------------------------------------------------------------------------ EXAMPLES
# name → Example. Each `call` takes exactly the arrays of `draw` in their order; the
# `bad` draw changes one of them (or `bad_call` changes a static option) so that the
# call is refused by something known at trace time.


def _r3(rng, steps=_steps):  # r, V', terminated, truncated, γ
    r, _, nv, term, trunc, g = steps(rng)
    return r, nv, term, trunc, g


def _r1(rng):  # r, terminated, truncated, γ
    r, _, _, term, trunc, g = _steps(rng)
    return r, term, trunc, g


def _flags_gamma(rng, steps=_steps):  # terminated, truncated, γ
    return steps(rng)[3:]


def _ratios(rng):
    return _log_probs(rng) + (_flags(rng), _flags(rng))


def _examples() -> dict[str, Example]:
    ex = {}

    # ---- returns
    ex["td_errors"] = Example(
        lambda r, v, nv, term, trunc, g: pgjax.td_errors(
            r, v, nv, terminated=term, truncated=trunc, gamma=g
        ),
        _steps,
        _with(_steps, 3, _discount),
        "terminated",
    )
    ex["discounted_returns"] = Example(
        lambda r, nv, term, trunc, g: pgjax.discounted_returns(
            r, nv, terminated=term, truncated=trunc, gamma=g
        ),
        lambda rng: _r3(rng, _steps_per_step_gamma),
        _with(_r3, 3, _as_int),
        "truncated",
    )
    ex["episode_returns"] = Example(
        lambda r, term, trunc, g: pgjax.episode_returns(
            r, None, terminated=term, truncated=trunc, gamma=g
        ),
        _r1,
        _with(_r1, 0, _as_int),
        "rewards",
    )
    ex["discount_weights"] = Example(
        lambda term, trunc, g: pgjax.discount_weights(terminated=term, truncated=trunc, gamma=g),
        lambda rng: _flags_gamma(rng, _steps_per_step_gamma),
        _with(_flags_gamma, 0, _as_float),
        "terminated",
    )
    ex["lambda_returns"] = Example(
        lambda r, nv, term, trunc, g, lam: pgjax.lambda_returns(
            r, nv, terminated=term, truncated=trunc, gamma=g, lambda_=lam
        ),
        lambda rng: _r3(rng) + (_unit(rng, 0.0, 1.0),),
        _with(lambda rng: _r3(rng) + (_unit(rng, 0.0, 1.0),), 5, _pair),
        "lambda_",
    )
    ex["n_step_returns"] = Example(
        lambda r, nv, term, trunc, g: pgjax.n_step_returns(
            r, nv, terminated=term, truncated=trunc, gamma=g, n=2
        ),
        _r3,
        _with(_r3, 1, _short),
        "next_values",
    )

    # ---- advantages
    ex["gae"] = Example(
        lambda r, v, nv, term, trunc, g: pgjax.gae(
            r, v, nv, terminated=term, truncated=trunc, gamma=g, lambda_=0.9
        ),
        _steps,
        # gymnax's info["discount"]: 1 where the episode goes on, 0 at a terminal
        _with(_steps, 3, lambda x: np.where(x, 0.0, 1.0).astype(np.float32)),
        "terminated",
    )
    ex["n_step_advantages"] = Example(
        lambda r, v, nv, term, trunc, g: pgjax.n_step_advantages(
            r, v, nv, terminated=term, truncated=trunc, gamma=g, n=3
        ),
        _steps_per_step_gamma,
        _with(_steps, 1, _as_int),
        "values",
    )

    def _returns_mask(rng):
        return (_normal(rng, T, B), ~_flags(rng))

    ex["mean_baseline"] = Example(
        lambda g, m: pgjax.mean_baseline(g, mask=m),
        _returns_mask,
        _with(_returns_mask, 1, _as_float),
        "mask",
    )
    ex["leave_one_out_mean_baseline"] = Example(
        lambda g, m: pgjax.leave_one_out_mean_baseline(g, mask=m),
        _returns_mask,
        _with(_returns_mask, 1, _as_int),
        "mask",
    )

    def _bandit(rng):
        return (_score_tree(rng), _normal(rng, N), ~_flags(rng, (N,)))

    ex["optimal_baseline"] = Example(
        lambda s, g, m: pgjax.optimal_baseline(s, g, mask=m, per_component=True),
        _bandit,
        _with(_bandit, 0, lambda s: {"w": s["w"][:-1], "b": s["b"]}),
        "scores",
    )
    ex["leave_one_out_optimal_baseline"] = Example(
        lambda s, g, m: pgjax.leave_one_out_optimal_baseline(s, g, mask=m),
        _bandit,
        _with(_bandit, 2, _as_float),
        "mask",
    )

    def _rtg(rng):
        return (  # per-step scores, returns, mask, weights
            _score_tree(rng, (T, B)),
            _normal(rng, T, B),
            ~_flags(rng),
            _unit(rng, 0.3, 1.0, (T, B)),
        )

    ex["reward_to_go_optimal_baseline"] = Example(
        lambda s, g, m, w: pgjax.reward_to_go_optimal_baseline(s, g, mask=m, weights=w),
        _rtg,
        _with(_rtg, 3, _short),
        "weights",
    )
    ex["leave_one_out_reward_to_go_optimal_baseline"] = Example(
        lambda s, g, m, w: pgjax.leave_one_out_reward_to_go_optimal_baseline(
            s, g, mask=m, weights=w
        ),
        _rtg,
        _with(_rtg, 2, _as_int),
        "mask",
    )
    ex["normalize_advantages"] = Example(
        lambda adv, m: pgjax.normalize_advantages(adv, mask=m),
        _returns_mask,
        _with(_returns_mask, 1, _as_float),
        "mask",
    )

    # ---- distributions
    def _logits(rng):
        return (3.0 * _normal(rng, T, B, A), _actions(rng))

    ex["categorical_log_prob"] = Example(
        pgjax.categorical_log_prob, _logits, _with(_logits, 1, _as_float), "actions"
    )
    ex["categorical_entropy"] = Example(
        pgjax.categorical_entropy,
        lambda rng: (3.0 * _normal(rng, T, B, A),),
        lambda rng: (_actions(rng, (T, B, A)),),
        "logits",
    )

    def _gaussian(rng):
        return (_normal(rng, B, A), _normal(rng, A) - 1.0, _normal(rng, B, A))

    ex["gaussian_log_prob"] = Example(
        pgjax.gaussian_log_prob, _gaussian, _with(_gaussian, 1, _narrow), "log_std"
    )
    ex["gaussian_entropy"] = Example(
        pgjax.gaussian_entropy,
        lambda rng: (_normal(rng, B, A),),
        lambda rng: (_normal(rng),),  # a scalar: no action axis
        "log_std",
    )

    # ---- groups (token-last: completions [B, T], a group of N rewards per row)
    def _group(rng):
        return (_normal(rng, B, N), _unit(rng, 0.0, 0.1))

    ex["group_advantages"] = Example(
        lambda r, eps: pgjax.group_advantages(
            r, baseline="leave_one_out", scale="group_std", std="sample", epsilon=eps
        ),
        _group,
        _with(_group, 0, _as_int),
        "rewards",
    )

    def _sequences(rng):
        return (_normal(rng, B, T) - 1.0, _normal(rng, B), ~_flags(rng, (B, T)))

    ex["sequence_policy_gradient_loss"] = Example(
        lambda lp, adv, m: pgjax.sequence_policy_gradient_loss(
            lp, adv, mask=m, aggregation="sequence_mean"
        ),
        _sequences,
        _with(_sequences, 1, _short),
        "advantages",
    )

    def _clipped_sequences(rng):
        lp, adv, m = _sequences(rng)
        return (lp, _normal(rng, B, T) - 1.0, adv, m, _unit(rng, 0.1, 0.3))

    ex["clipped_sequence_loss"] = Example(
        lambda lp, old, adv, m, eps: pgjax.clipped_sequence_loss(
            lp, old, adv, mask=m, aggregation="token_mean", epsilon_low=eps, dual_clip=3.0
        ),
        _clipped_sequences,
        _with(_clipped_sequences, 4, _pair),
        "epsilon_low",
    )
    ex["aggregate_tokens"] = Example(
        lambda x, m: pgjax.aggregate_tokens(x, mask=m, aggregation="constant", max_length=2 * T),
        lambda rng: _sequences(rng)[::2],
        lambda rng: (_sequences(rng)[0], _flags(rng, (B, T - 1))),
        "mask",
    )
    ex["kl_estimate"] = Example(
        lambda lp, ref: pgjax.kl_estimate(lp, ref, estimator="k3"),
        _log_probs,
        _with(_log_probs, 1, _narrow),
        "ref_log_probs",
    )
    ex["categorical_kl"] = Example(
        pgjax.categorical_kl,
        lambda rng: (3.0 * _normal(rng, B, T, A), 3.0 * _normal(rng, B, T, A)),
        lambda rng: (3.0 * _normal(rng, B, T, A), 3.0 * _normal(rng, B, T, A - 1)),
        "ref_logits",
    )

    # ---- losses
    def _kl(rng):
        return _log_probs(rng) + (~_flags(rng),)

    ex["approx_kl"] = Example(
        lambda lp, old, m: pgjax.approx_kl(lp, old, mask=m), _kl, _with(_kl, 2, _as_float), "mask"
    )

    def _clip(rng):
        return _kl(rng) + (_unit(rng, 0.1, 0.3),)

    ex["clip_fraction"] = Example(
        lambda lp, old, m, eps: pgjax.clip_fraction(lp, old, mask=m, clip_epsilon=eps),
        _clip,
        _with(_clip, 3, _pair),
        "clip_epsilon",
    )
    ex["entropy_bonus_loss"] = Example(
        lambda h, m: pgjax.entropy_bonus_loss(h, mask=m),
        _returns_mask,
        _with(_returns_mask, 1, _as_int),
        "mask",
    )
    ex["masked_mean"] = Example(
        lambda x, m: pgjax.masked_mean(x, mask=m),
        _returns_mask,
        _with(_returns_mask, 1, _as_float),
        "mask",
    )

    def _pg(rng):
        return (_log_probs(rng)[0], _normal(rng, T, B))

    ex["per_step_policy_gradient_loss"] = Example(
        pgjax.per_step_policy_gradient_loss, _pg, _with(_pg, 1, _short), "weights"
    )

    def _ppo(rng):
        return _log_probs(rng) + (_normal(rng, T, B), _unit(rng, 0.0, 0.5))

    ex["per_step_ppo_clip_loss"] = Example(
        lambda lp, old, adv, beta: pgjax.per_step_ppo_clip_loss(
            lp, old, adv, clip_epsilon=0.2, dual_clip=3.0, kl_coef=beta
        ),
        _ppo,
        _with(_ppo, 2, _as_int),
        "advantages",
    )

    def _pg_mask(rng):
        return _pg(rng) + (~_flags(rng),)

    ex["policy_gradient_loss"] = Example(
        lambda lp, w, m: pgjax.policy_gradient_loss(lp, w, mask=m),
        _pg_mask,
        _with(_pg_mask, 2, _as_float),
        "mask",
    )

    def _ppo_mask(rng):
        return _log_probs(rng) + (
            _normal(rng, T, B),
            ~_flags(rng),
            _unit(rng, 0.1, 0.3),
        )

    ex["ppo_clip_loss"] = Example(
        lambda lp, old, adv, m, eps: pgjax.ppo_clip_loss(lp, old, adv, mask=m, clip_epsilon=eps),
        _ppo_mask,
        _with(_ppo_mask, 1, _short),
        "old_log_probs",
    )

    def _value(rng):
        return (  # V, targets, mask, V_old, ε
            _normal(rng, T, B),
            _normal(rng, T, B),
            ~_flags(rng),
            _normal(rng, T, B),
            _unit(rng, 0.1, 0.5),
        )

    ex["value_loss"] = Example(
        lambda v, y, m, old, eps: pgjax.value_loss(v, y, mask=m, old_values=old, clip_epsilon=eps),
        _value,
        _with(_value, 2, _as_int),
        "mask",
    )

    # ---- off-policy
    ex["importance_ratios"] = Example(
        lambda lp, mu: pgjax.importance_ratios(lp, mu, max_log_ratio=1.0),
        _log_probs,
        _with(_log_probs, 1, _narrow),
        "behavior_log_probs",
    )
    ex["per_decision_ratios"] = Example(
        lambda lp, mu, term, trunc: pgjax.per_decision_ratios(
            lp, mu, terminated=term, truncated=trunc, log=True
        ),
        _ratios,
        _with(_ratios, 3, _as_float),
        "truncated",
    )
    ex["trajectory_ratios"] = Example(
        lambda lp, mu, term, trunc: pgjax.trajectory_ratios(
            lp, mu, terminated=term, truncated=trunc
        ),
        _ratios,
        _with(_ratios, 2, _as_int),
        "terminated",
    )

    def _truncated(rng):
        return _log_probs(rng) + (_unit(rng, 0.8, 1.2), _unit(rng, 0.5, 1.0))

    ex["truncated_ratios"] = Example(
        lambda lp, mu, rho, c: pgjax.truncated_ratios(lp, mu, rho_bar=rho, c_bar=c),
        _truncated,
        _with(_truncated, 2, _pair),
        "rho_bar",
    )
    ex["self_normalized_weights"] = Example(
        lambda w, m: pgjax.self_normalized_weights(w, mask=m, axis=1),
        _returns_mask,
        _with(_returns_mask, 1, _as_float),
        "mask",
    )

    def _wis(rng):
        return (_normal(rng, T, B), _normal(rng, T, B), ~_flags(rng))

    ex["weighted_importance_sampling"] = Example(
        lambda w, f, m: pgjax.weighted_importance_sampling(w, f, mask=m, axis=0),
        _wis,
        _with(_wis, 1, _short),
        "values",
    )

    def _off(rng):
        return _log_probs(rng) + _r3(rng)  # log π, log μ, r, V', flags, γ

    ex["per_decision_returns"] = Example(
        lambda lp, mu, r, nv, term, trunc, g: pgjax.per_decision_returns(
            lp, mu, r, nv, terminated=term, truncated=trunc, gamma=g
        ),
        _off,
        _with(_off, 4, _discount),
        "terminated",
    )

    def _off_mask(rng):
        return _off(rng) + (~_flags(rng),)

    ex["off_policy_pg_loss"] = Example(
        lambda lp, mu, r, nv, term, trunc, g, m: pgjax.off_policy_pg_loss(
            lp, mu, r, nv, terminated=term, truncated=trunc, gamma=g, weighting="trajectory", mask=m
        ),
        _off_mask,
        _with(_off_mask, 7, _as_float),
        "mask",
    )

    # ---- off-policy traces
    def _vt(rng):  # log π, log μ, r, V, V', flags, γ, λ, ρ̄, c̄
        return (
            _log_probs(rng)
            + _steps(rng)
            + (
                _unit(rng, 0.5, 1.0),
                _unit(rng, 0.8, 2.0),
                _unit(rng, 0.5, 1.2),
            )
        )

    ex["vtrace"] = Example(
        lambda lp, mu, r, v, nv, term, trunc, g, lam, rho, c: pgjax.vtrace(
            lp,
            mu,
            r,
            v,
            nv,
            terminated=term,
            truncated=trunc,
            gamma=g,
            lambda_=lam,
            rho_bar=rho,
            c_bar=c,
        ),
        _vt,
        _with(_vt, 0, _short),
        "log_probs",
    )

    def _leaky(rng):  # … and α, ρ̄_pg
        return _vt(rng) + (_unit(rng, 0.3, 1.0), _unit(rng, 0.5, 1.5))

    ex["vtrace_advantages"] = Example(
        lambda lp, mu, r, v, nv, term, trunc, g, lam, rho, c, alpha, pg: pgjax.vtrace_advantages(
            lp,
            mu,
            r,
            v,
            nv,
            terminated=term,
            truncated=trunc,
            gamma=g,
            lambda_=lam,
            rho_bar=rho,
            c_bar=c,
            alpha=alpha,
            pg_rho_bar=pg,
        ),
        _leaky,
        _with(_leaky, 6, _as_float),
        "truncated",
    )
    ex["importance_corrected_td_errors"] = Example(
        lambda lp, mu, r, v, nv, term, trunc, g, lam, *_: pgjax.importance_corrected_td_errors(
            lp, mu, r, v, nv, terminated=term, truncated=trunc, gamma=g, lambda_=lam
        ),
        _vt,
        _with(_vt, 3, _as_int),
        "values",
    )

    def _probs(rng):  # π(·|xₜ₊₁), [T, B, A]
        logits = _normal(rng, T, B, A)
        return (np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)).astype(np.float32)

    def _q(rng):  # log π, log μ, r, Q(xₜ, aₜ), Q(xₜ₊₁, ·), π(·|xₜ₊₁), flags, γ, λ, c̄
        r, q, _, term, trunc, g = _steps(rng)
        return (
            _log_probs(rng)
            + (r, q, _normal(rng, T, B, A), _probs(rng), term, trunc, g)
            + (
                _unit(rng, 0.5, 1.0),
                _unit(rng, 0.5, 1.5),
            )
        )

    ex["retrace"] = Example(
        lambda lp, mu, r, q, qn, pn, term, trunc, g, lam, c: pgjax.retrace(
            lp,
            mu,
            r,
            q,
            qn,
            pn,
            terminated=term,
            truncated=trunc,
            gamma=g,
            lambda_=lam,
            c_bar=c,
        ),
        _q,
        _with(_q, 5, _narrow),
        "next_policy_probs",
    )

    def _continuous(rng):  # log π, log μ, r, Q(xₜ, aₜ), V', flags, γ, λ, c̄
        return _vt(rng)[:9] + (_unit(rng, 0.5, 1.5),)

    ex["retrace_continuous"] = Example(
        lambda lp, mu, r, q, nv, term, trunc, g, lam, c: pgjax.retrace_continuous(
            lp, mu, r, q, nv, terminated=term, truncated=trunc, gamma=g, lambda_=lam, c_bar=c
        ),
        _continuous,
        _with(_continuous, 4, _short),
        "next_values",
    )
    ex["tree_backup"] = Example(
        lambda lp, _, r, q, qn, pn, term, trunc, g, lam, *rest: pgjax.tree_backup(
            lp, r, q, qn, pn, terminated=term, truncated=trunc, gamma=g, lambda_=lam
        ),
        _q,
        _with(_q, 3, _as_int),
        "q_values",
    )
    ex["q_lambda"] = Example(
        lambda _, __, r, q, qn, pn, term, trunc, g, lam, *rest: pgjax.q_lambda(
            r, q, qn, pn, terminated=term, truncated=trunc, gamma=g, lambda_=lam
        ),
        _q,
        _with(_q, 4, lambda x: np.asarray(x)[..., 0]),
        "next_action_values",
    )

    # ---- critics
    def _critic(rng):
        return (  # κ, ψ, targets, α, mask
            _normal(rng, D),
            _normal(rng, T, B, D),
            _normal(rng, T, B),
            _unit(rng, 0.05, 0.2),
            ~_flags(rng),
        )

    ex["linear_critic_update"] = Example(
        lambda k, psi, y, alpha, m: pgjax.linear_critic_update(
            k, psi, y, step_size=alpha, mask=m, reduction="sum"
        ),
        _critic,
        _with(_critic, 1, _narrow),
        "features",
    )

    def _td(rng):
        return (  # κ, r, ψ, ψ', flags, γ, mask
            _normal(rng, D),
            _normal(rng, T, B),
            _normal(rng, T, B, D),
            _normal(rng, T, B, D),
            _flags(rng),
            _flags(rng),
            _unit(rng),
            ~_flags(rng),
        )

    ex["linear_mc_update"] = Example(
        lambda k, r, psi, npsi, term, trunc, g, m: pgjax.linear_mc_update(
            k, r, psi, npsi, terminated=term, truncated=trunc, gamma=g, step_size=0.1, mask=m
        ),
        _td,
        _with(_td, 4, _as_float),
        "terminated",
    )
    ex["linear_td0_update"] = Example(
        lambda k, r, psi, npsi, term, trunc, g, m: pgjax.linear_td0_update(
            k, r, psi, npsi, terminated=term, truncated=trunc, gamma=g, step_size=0.1, mask=m
        ),
        _td,
        _with(_td, 7, _as_int),
        "mask",
    )
    ex["linear_n_step_update"] = Example(
        lambda k, r, psi, npsi, term, trunc, g, m: pgjax.linear_n_step_update(
            k, r, psi, npsi, terminated=term, truncated=trunc, gamma=g, n=2, step_size=0.1, mask=m
        ),
        _td,
        _with(_td, 3, _short),
        "next_features",
    )
    ex["compatible_features"] = Example(
        lambda s: pgjax.compatible_features(s, sample_ndim=2),
        lambda rng: (_score_tree(rng, (T, B)),),
        lambda rng: ({"w": _actions(rng, (T, B, D)), "b": _actions(rng)},),
        "scores",
    )

    def _fisher(rng):
        return (_score_tree(rng), _unit(rng, 0.1, 1.0, (N,)))

    ex["fisher_matrix"] = Example(
        lambda s, w: pgjax.fisher_matrix(s, weights=w),
        _fisher,
        _with(_fisher, 1, _short),
        "weights",
    )

    def _fvp(rng):
        return _fisher(rng) + ({"w": _normal(rng, D), "b": _normal(rng)},)

    ex["fisher_vector_product"] = Example(
        lambda s, w, v: pgjax.fisher_vector_product(s, v, weights=w),
        _fvp,
        _with(_fvp, 2, lambda v: {"w": v["w"][:-1], "b": v["b"]}),
        "scores",
    )

    def _fit(rng):
        return (_normal(rng, N, D), _normal(rng, N), _unit(rng, 0.1, 1.0, (N,)))

    ex["fit_compatible_critic"] = Example(
        lambda s, y, w: pgjax.fit_compatible_critic(s, y, weights=w, ridge=0.1),
        _fit,
        _with(_fit, 1, _short),
        "targets",
    )

    def _cg(rng):
        return (_spd(rng), {"x": _normal(rng, D)})

    # max_iters < D: CG stops on its count, never on a residual that rounding sets
    ex["conjugate_gradient"] = Example(
        lambda a, b: pgjax.conjugate_gradient(
            lambda v: {"x": a @ v["x"]}, b, max_iters=D - 1, tol=0.0
        ),
        _cg,
        _with(_cg, 1, lambda b: {"x": _as_int(b["x"])}),
        "b",
    )

    def _hvp(rng):
        return ({"x": _normal(rng, D)}, {"x": _normal(rng, D)})

    ex["hessian_vector_product"] = Example(
        lambda p, v: pgjax.hessian_vector_product(_fourth_power, p)(v),
        _hvp,
        _hvp,
        "fn",
        bad_call=lambda p, v: pgjax.hessian_vector_product(_fourth_power(p), p)(v),
    )

    def _natural(rng):
        return (  # g, scores, weights
            {"w": _normal(rng, D), "b": _normal(rng)},
            _score_tree(rng),
            _unit(rng, 0.1, 1.0, (N,)),
        )

    ex["natural_gradient"] = Example(
        lambda g, s, w: pgjax.natural_gradient(g, s, damping=0.1, weights=w, max_iters=2),
        _natural,
        _with(_natural, 2, _as_int),
        "weights",
    )

    def _trpo_args(rng):
        return (_normal(rng, D), _spd(rng), _normal(rng, D))

    ex["trpo_step"] = Example(_trpo, _trpo_args, _with(_trpo_args, 2, _as_int), "params")

    # ---- derivative-free
    def _x(rng):
        return (_key(rng), {"x": _normal(rng, D)})

    _int_x = _with(_x, 1, lambda p: {"x": _as_int(p["x"])})
    ex["es_population"] = Example(
        lambda key, p: tuple(pgjax.es_population(key, p, sigma=0.1, num_samples=N)[:2]),
        _x,
        _int_x,
        "params",
    )
    ex["es_evaluation_keys"] = Example(
        lambda key: pgjax.es_evaluation_keys(
            key, num_samples=N, antithetic=True, common_random_numbers=True
        ),
        lambda rng: (_key(rng),),
        lambda rng: (_key(rng),),
        "num_samples",
        bad_call=lambda key: pgjax.es_evaluation_keys(
            key, num_samples=3, antithetic=True, common_random_numbers=True
        ),
    )
    ex["es_gradient"] = Example(
        lambda key, p: pgjax.es_gradient(
            key, _quadratic, p, sigma=0.1, num_samples=N, fitness_shaping="centered_ranks"
        ),
        _x,
        _int_x,
        "params",
    )

    def _fitness(rng):
        return (_normal(rng, N, D), _normal(rng, N, D), _normal(rng, N))

    ex["es_gradient_from_fitness"] = Example(
        lambda noise, points, fit: pgjax.es_gradient_from_fitness(
            ESPopulation(noise, points, _UNRAVEL_D), fit, sigma=0.1, fitness_shaping="mean"
        ),
        _fitness,
        _with(_fitness, 2, _short),
        "fitness",
    )

    def _cem(rng):
        return _x(rng) + (_unit(rng, 0.2, 1.0),)  # key, μ, σ

    _cem_bad = _with(_cem, 2, lambda s: {"x": np.full(D + 1, s)})
    ex["cem_population"] = Example(
        lambda key, m, s: pgjax.cem_population(key, m, s, num_samples=N)[0],
        _cem,
        _cem_bad,
        "std",
    )

    def _refit(rng):
        return (  # old (μ, σ), points, fitness, smoothing
            CEMState(_normal(rng, D), _unit(rng, 0.2, 1.0, (D,))),
            _normal(rng, N, D),
            _normal(rng, N),
            _unit(rng, 0.0, 0.5),
        )

    ex["cem_refit"] = Example(
        lambda old, x, fit, a: pgjax.cem_refit(
            old, x, fit, elite_fraction=0.5, smoothing=a, noise_floor=0.05
        ),
        _refit,
        _with(_refit, 2, _short),
        "points",
    )
    ex["cem_update"] = Example(
        lambda key, m, s: pgjax.cem_update(
            key, _quadratic, m, s, num_samples=N, elite_fraction=0.5
        ),
        _cem,
        _cem_bad,
        "std",
    )
    ex["centered_ranks"] = Example(
        pgjax.centered_ranks,
        lambda rng: (_normal(rng, N),),
        lambda rng: (_normal(rng, 2, N),),
        "values",
    )

    def _fd(rng):
        return _x(rng) + (_unit(rng, 0.3, 0.6),)  # key, θ, ε

    # ε well above float32's rounding: a difference quotient divides rounding by ε
    ex["finite_difference_gradient"] = Example(
        lambda key, p, eps: pgjax.finite_difference_gradient(key, _quadratic, p, epsilon=eps),
        _fd,
        _with(_fd, 1, lambda p: {"x": _as_int(p["x"])}),
        "params",
    )
    ex["spsa_gradient"] = Example(
        lambda key, p, eps: pgjax.spsa_gradient(
            key, _quadratic, p, epsilon=eps, num_directions=2, common_random_numbers=False
        ),
        _fd,
        _with(_fd, 2, _pair),
        "epsilon",
    )

    # ---- pathwise
    _rollout_bad = _with(_rollout_args, 2, _narrow)  # ε with one action dimension too few
    ex["reparameterized_rollout"] = Example(
        lambda p, s0, eps: pgjax.reparameterized_rollout(_policy, _step, p, s0, eps, truncation=2),
        _rollout_args,
        _rollout_bad,
        "action_noise",
    )

    def _gamma_rollout(rng):
        return _rollout_args(rng) + (_unit(rng),)

    ex["pathwise_gradient"] = Example(
        lambda p, s0, eps, g: pgjax.pathwise_gradient(_policy, _step, p, s0, eps, gamma=g),
        _gamma_rollout,
        _with(_gamma_rollout, 3, _pair),
        "gamma",
    )

    def _sf_rollout(rng):
        return _gamma_rollout(rng) + (_normal(rng, H, B),)

    ex["rollout_score_function_gradient"] = Example(
        lambda p, s0, eps, g, b: pgjax.rollout_score_function_gradient(
            _policy, _step, p, s0, eps, gamma=g, baseline=b
        ),
        _sf_rollout,
        _with(_sf_rollout, 4, _short),
        "baseline",
    )

    def _objective(rng):
        return (_normal(rng, H, B), _unit(rng))

    ex["pathwise_objective"] = Example(
        lambda r, g: pgjax.pathwise_objective(r, gamma=g),
        _objective,
        _with(_objective, 0, _as_int),
        "rewards",
    )

    def _sf_objective(rng):
        return (_normal(rng, H, B),) + _objective(rng) + (_normal(rng),)

    ex["score_function_objective"] = Example(
        lambda lp, r, g, b: pgjax.score_function_objective(lp, r, gamma=g, baseline=b),
        _sf_objective,
        _with(_sf_objective, 0, _short),
        "log_probs",
    )

    def _dpg(rng):
        return (_normal(rng, B, A), _normal(rng, B, A), ~_flags(rng, (B,)))

    ex["deterministic_policy_gradient_loss"] = Example(
        lambda a, dq, m: pgjax.deterministic_policy_gradient_loss(a, dq, mask=m),
        _dpg,
        _with(_dpg, 2, _as_int),
        "mask",
    )

    def _jac(rng):
        return (_normal(rng, B, D, A), _normal(rng, B, A), _normal(rng, B, A))

    ex["compatible_deterministic_features"] = Example(
        pgjax.compatible_deterministic_features, _jac, _with(_jac, 2, _narrow), "mean_actions"
    )

    def _jac_w(rng):
        return (_normal(rng, B, D, A), _normal(rng, D), ~_flags(rng, (B,)))

    ex["compatible_deterministic_gradient"] = Example(
        lambda jac, w, m: pgjax.compatible_deterministic_gradient(jac, w, mask=m),
        _jac_w,
        _with(_jac_w, 2, _as_float),
        "mask",
    )

    def _mean_args(rng):
        return ({"w": _normal(rng, S, A), "b": _normal(rng, A)}, _normal(rng, B, S))

    ex["deterministic_policy_jacobians"] = Example(
        lambda p, states: pgjax.deterministic_policy_jacobians(_mean_fn, p, states),
        _mean_args,
        _with(_mean_args, 0, lambda p: {"w": _as_int(p["w"]), "b": _as_int(p["b"])}),
        "params",
    )

    def _mix(rng):
        return (_score_tree(rng, ()), _score_tree(rng, ()), _unit(rng, 0.0, 1.0))

    ex["alpha_mixture"] = Example(
        lambda pw, sf, a: pgjax.alpha_mixture(pw, sf, alpha=a),
        _mix,
        _with(_mix, 1, lambda s: {"w": s["w"][:-1], "b": s["b"]}),
        "score",
    )

    def _ivw(rng):
        return (_score_tree(rng), _score_tree(rng), _unit(rng, 2.0, 3.0))

    ex["inverse_variance_alpha"] = Example(
        lambda pw, sf, gap: pgjax.inverse_variance_alpha(pw, sf, max_bias=gap, paired=True),
        _ivw,
        _with(_ivw, 1, lambda s: {"w": s["w"][:-1], "b": s["b"][:-1]}),
        "score_samples",
    )

    # ---- scores
    def _softmax(rng):
        return (_normal(rng, D), _normal(rng, B, A, D), _actions(rng, (B,)))

    ex["softmax_linear_score"] = Example(
        pgjax.softmax_linear_score, _softmax, _with(_softmax, 2, _as_float), "actions"
    )

    def _glin(rng):
        return (  # θ [D, K], log σ [K], φ [B, D], a [B, K]
            _normal(rng, D, A),
            _normal(rng, A) - 1.0,
            _normal(rng, B, D),
            _normal(rng, B, A),
        )

    ex["gaussian_linear_score"] = Example(
        pgjax.gaussian_linear_score, _glin, _with(_glin, 1, _narrow), "log_std"
    )

    def _per_sample(rng):
        return ({"mu": _normal(rng, A)}, _normal(rng, N, A), _normal(rng, N))

    ex["per_sample_scores"] = Example(
        lambda p, x, w: pgjax.per_sample_scores(
            lambda params, x, w: w * _log_prob_fn(params, x), p, x, w
        ),
        _per_sample,
        _with(_per_sample, 2, _short),
        "samples",
    )

    def _sf(rng):
        return (_key(rng), {"mu": _normal(rng, A)})

    ex["score_function_gradient"] = Example(
        lambda key, p: pgjax.score_function_gradient(
            key, _f, _sample_fn, _log_prob_fn, p, num_samples=N, baseline="leave_one_out"
        ),
        _sf,
        lambda rng: _sf(rng) + (_normal(rng, 2),),
        "baseline",
        bad_call=lambda key, p, b: pgjax.score_function_gradient(
            key, _f, _sample_fn, _log_prob_fn, p, num_samples=N, baseline=b
        ),
    )
    return ex


EXAMPLES = _examples()

PUBLIC_FUNCTIONS = sorted(
    name for name in estimators.__all__ if inspect.isfunction(getattr(estimators, name))
)
_NAMED = [(name, name) for name in sorted(EXAMPLES)]


# ------------------------------------------------------------------------- helpers


def _draws(draw: Callable) -> list[tuple]:
    """Two draws of the arguments (seeds 0 and 1): the rows of the vmapped call."""
    return [draw(np.random.default_rng(seed)) for seed in (0, 1)]


def _stack(rows: list[tuple]) -> tuple:
    """The rows stacked along a new leading axis, leaf by leaf (PRNG keys too)."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *rows)


def _row(tree, i: int):
    return jax.tree.map(lambda x: x[i], tree)


def _numbers(x) -> np.ndarray:
    if jnp.issubdtype(jnp.result_type(x), jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return np.asarray(x)


def _assert_same(got, expected, what: str) -> None:
    """Equal pytrees: the same structure, floats to TOLERANCE, everything else exactly."""
    got_leaves, got_tree = jax.tree.flatten(got)
    expected_leaves, expected_tree = jax.tree.flatten(expected)
    assert got_tree == expected_tree, f"{what}: {got_tree} != {expected_tree}"
    for g, e in zip(got_leaves, expected_leaves, strict=True):
        g, e = _numbers(g), _numbers(e)
        assert (g.shape, g.dtype) == (e.shape, e.dtype), f"{what}: {g.dtype}{g.shape}"
        if np.issubdtype(e.dtype, np.floating):
            np.testing.assert_allclose(g, e, err_msg=what, **TOLERANCE)
        else:
            np.testing.assert_array_equal(g, e, err_msg=what)


def _differ(first, second) -> bool:
    return any(
        not np.array_equal(_numbers(a), _numbers(b))
        for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(second), strict=True)
    )


def _message(call: Callable) -> str:
    with pytest.raises(pgjax.InputError) as info:
        call()
    return str(info.value)


# --------------------------------------------------------------------------- tests


def test_every_public_function_has_an_example():
    missing = sorted(set(PUBLIC_FUNCTIONS) - set(EXAMPLES))
    unknown = sorted(set(EXAMPLES) - set(PUBLIC_FUNCTIONS))
    assert not missing, (
        f"add an Example (a call, its array arguments, and a bad call) to EXAMPLES in "
        f"tests/estimators/test_modes.py for: {', '.join(missing)}"
    )
    assert not unknown, f"EXAMPLES names what pgjax.estimators does not export: {unknown}"


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_the_refused_argument_is_one_the_function_takes(name):
    parameters = inspect.signature(getattr(estimators, name)).parameters
    assert EXAMPLES[name].argument in parameters, list(parameters)


@functools.cache
def _eager(name: str) -> tuple[list[tuple], list]:
    """The two rows of an example and the eager answer on each (the reference of every
    mode, computed once for the file)."""
    example = EXAMPLES[name]
    rows = _draws(example.draw)
    return rows, [example.call(*row) for row in rows]


class SameAnswer(chex.TestCase):
    """The eager answer on a row is the jitted call's, and each vmapped row's.

    The vmapped call runs jitted here (chex's ``with_jit`` variant applied to
    ``jax.vmap(call)``): its trace, the batching rules and the checks that see batched
    tracers, is the one of an eager vmap, which SameError runs, at a third of the cost.
    """

    @chex.variants(with_jit=True)
    @parameterized.named_parameters(*_NAMED)
    def test_same_answer_as_the_eager_call(self, name):
        example = EXAMPLES[name]
        rows, eager = _eager(name)
        # two different rows, so that a vmap mixing them up could not pass
        assert _differ(eager[0], eager[1]), f"{name}: both draws give one answer"
        _assert_same(self.variant(example.call)(*rows[0]), eager[0], f"{name}, jit")
        batched = self.variant(jax.vmap(example.call))(*_stack(rows))
        for i, expected in enumerate(eager):
            _assert_same(_row(batched, i), expected, f"{name}, vmapped row {i}")


class SameError(chex.TestCase):
    """A call refused by a static property is refused with one message in every mode:
    eagerly and jitted (chex's variants), each also vmapped.

    Under vmap both rows are bad in the same way; the function sees one row at a time,
    so its message speaks of one row's shapes and equals the eager call's on one row.
    """

    @chex.variants(with_jit=True, without_jit=True)
    @parameterized.named_parameters(*_NAMED)
    def test_same_error_as_the_eager_call(self, name):
        example = EXAMPLES[name]
        call = example.bad_call or example.call
        rows = _draws(example.bad)
        expected = _message(lambda: call(*rows[0]))
        assert "\n" not in expected and f"`{example.argument}`" in expected, expected
        assert _message(lambda: self.variant(call)(*rows[0])) == expected
        assert _message(lambda: self.variant(jax.vmap(call))(*_stack(rows))) == expected


# ------------------------------------------------------ regressions found by this file


@pytest.mark.parametrize("mode", ["eager", "jit", "vmap"])
def test_an_array_passed_for_a_static_int_is_described_alike_in_every_mode(mode):
    # The message printed the value eagerly ("Array(2, dtype=int32)"), the tracer under
    # jit ("JitTracer(int32[])") and "a BatchTracer" under vmap; now its dtype and shape.
    r = np.zeros((T, B), np.float32)

    def call(n):
        return pgjax.n_step_returns(r, r, terminated=None, truncated=None, gamma=0.9, n=n)

    n = jnp.asarray(2)
    run = {"eager": call, "jit": jax.jit(call), "vmap": lambda n: jax.vmap(call)(jnp.stack([n, n]))}
    assert _message(lambda: run[mode](n)) == (
        "pgjax.n_step_returns: `n` must be a Python int (static), got an int32[] array"
    )


def _mixture(alpha):
    return pgjax.alpha_mixture(jnp.ones(D), jnp.zeros(D), alpha=alpha)


def _refit(smoothing):
    old = CEMState(jnp.zeros(D), jnp.ones(D))
    points = jnp.arange(N * D, dtype=jnp.float32).reshape(N, D)
    return pgjax.cem_refit(old, points, jnp.arange(N, dtype=jnp.float32), smoothing=smoothing)


def _trpo_ratio(ratio):
    g = jnp.arange(1.0, D + 1)
    new, _ = pgjax.trpo_step(
        lambda p: jnp.vdot(g, p), lambda p: 0.5 * jnp.vdot(p, p), jnp.zeros(D),
        max_kl=0.01, backtrack_ratio=ratio,
    )  # fmt: skip
    return new


# A value rule checked when the value is concrete (an error eagerly) must, on a traced
# value, make the outputs NaN (docs/design.md, "Array conventions"): these three gave a
# finite, silently wrong answer instead (α = 1.5 extrapolated the mixture; smoothing ≥ 1
# refitted away from the elite; η ≥ 1, or η ≤ 0, still took a step, since η⁰ = 1).
TRACED_RULES = {
    "alpha_mixture": (_mixture, "alpha", 0.25, [1.5, -0.5]),
    "cem_refit": (_refit, "smoothing", 0.5, [1.0, 1.5]),
    "trpo_step": (_trpo_ratio, "backtrack_ratio", 0.5, [1.0, 1.5, 0.0]),
}


@pytest.mark.parametrize("name", sorted(TRACED_RULES))
def test_a_traced_value_outside_its_rule_gives_nan_not_a_number(name):
    call, argument, legal, illegal = TRACED_RULES[name]
    expected = call(legal)
    _assert_same(jax.jit(call)(np.float32(legal)), expected, f"{name}, legal")
    for value in illegal:
        assert f"`{argument}`" in _message(lambda value=value: call(value))  # eagerly
        traced = jax.jit(call)(np.float32(value))
        assert all(np.isnan(leaf).all() for leaf in jax.tree.leaves(traced)), (value, traced)
        both = jax.vmap(call)(np.array([legal, value], np.float32))
        _assert_same(_row(both, 0), expected, f"{name}, vmapped legal row")
        assert all(np.isnan(leaf).all() for leaf in jax.tree.leaves(_row(both, 1))), value
