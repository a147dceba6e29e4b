"""Returns, TD errors and discount weights over time-major batches with truncation.

Every function here takes per-step arrays shaped ``[T, *batch]`` (axis 0 is time, any
trailing batch shape) where step ``t`` is the transition (sₜ, aₜ, rₜ, sₜ₊₁):

- ``rewards[t]`` = rₜ, the reward for aₜ taken in sₜ;
- ``values[t]`` = V(sₜ) and ``next_values[t]`` = V(sₜ₊₁) of the *true* successor (after a
  gymnax auto-reset, the value of ``info["final_observation"]``, not of the reset state);
- ``terminated[t]``: sₜ₊₁ is terminal, so its value is 0 and nothing is bootstrapped;
- ``truncated[t]``: a time limit cut the episode at sₜ₊₁, which is not terminal, so the
  return is completed with V(sₜ₊₁).

Either flag ends the episode: no credit crosses an episode boundary inside a batch. The
last step of the batch is cut like a truncation (bootstrapped from ``next_values[T-1]``
unless it terminated). γ and λ are scalars or per-step arrays in [0, 1].

Flags are boolean arrays. ``None`` means no step is flagged: ``truncated=None`` for an
environment without time limits (or data that does not record them), ``terminated=None``
for a continuing task. A number array (float or int 0/1, an rlax-style per-step discount
such as 0.99, gymnax's ``info["discount"]``, which is 1 where the episode goes on) is a
:class:`pgjax.InputError` naming the function and the flag in every mode, eagerly,
under ``jit`` and under ``vmap``: its dtype is known at trace time where its values are
not. Pass ``x.astype(bool)`` for a 0/1 array; to translate rlax's discounts, pass
``terminated=(discount == 0)`` and ``gamma`` = the non-zero discount. ``terminated``,
``truncated`` and ``gamma`` are keyword-only and required (no default), so two flags
cannot be swapped by position and "no time limits" is said in so many words.

A γ or λ outside [0, 1] is an error whenever its value is concrete; a traced one (an
argument of a jitted function, such as an annealed γ) makes the outputs it enters NaN.

All of them reduce to one linear recurrence yₜ = aₜ + cₜ·yₜ₊₁ (run backwards for
returns and advantages, forwards for per-episode quantities) evaluated by a plain
``lax.scan`` over time that carries the whole batch, so that every step is one
vectorized update of the batch row with all its per-step terms fused into it; a vmap
of per-trajectory scans and an associative scan were the alternatives considered (how
they compared: ``benchmarks/README.md``, section ``estimators.py``).

References: Sutton & Barto (2018), *Reinforcement Learning: An Introduction*, ch. 6, 7,
12 and 13.3 (REINFORCE's γᵗ factor); Williams (1992); Schulman et al. (2016), GAE;
Pardo et al. (2018), "Time Limits in Reinforcement Learning" (bootstrapping at
truncation).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike, DTypeLike

from pgjax.estimators import checks
from pgjax.estimators._core import (
    Episodes,
    episode_starts,
    episodes,
    require,
    scan_over_time,
    stop,
)

__all__ = [
    "discount_weights",
    "discounted_returns",
    "episode_returns",
    "lambda_returns",
    "n_step_returns",
    "td_errors",
]


def td_errors(
    rewards: ArrayLike,
    values: ArrayLike,
    next_values: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    differentiate_targets: bool = False,
) -> jax.Array:
    """One-step TD errors δₜ = rₜ + γₜ(1 − terminatedₜ)·V(sₜ₊₁) − V(sₜ).

    Truncation does not change δₜ: `next_values` already holds the true successor's
    value, which is exactly what a truncated step bootstraps from. `truncated` is taken
    (and checked) all the same, so that every estimator is called with the same flags.

    Args:
      rewards, values, next_values: ``[T, *batch]`` floats (rₜ, V(sₜ), V(sₜ₊₁)).
      terminated: ``[T, *batch]`` booleans; a terminal sₜ₊₁ is worth 0. None means no
        step terminated.
      truncated: ``[T, *batch]`` booleans or None; checked like `terminated`, and
        without effect on δ.
      gamma: scalar or ``[T, *batch]`` discount in [0, 1].
      differentiate_targets: let gradients flow through the target rₜ + γV(sₜ₊₁). By
        default it carries none, so that δ's gradient is −∇V(sₜ) as in semi-gradient
        TD(0) (Sutton & Barto, 9.3).

    Returns:
      δ, ``[T, *batch]``.
    """
    fn = "td_errors"
    ep, (values, next_values) = episodes(
        fn,
        rewards,
        terminated,
        truncated,
        gamma,
        ("values", values),
        ("next_values", next_values),
    )
    require(values, fn, "values")
    require(next_values, fn, "next_values")
    return _td_errors(ep, values, next_values, stop_targets=not differentiate_targets)


@functools.partial(jax.jit, static_argnames="stop_targets")  # an eager call: one program
def _td_errors(
    ep: Episodes, values: jax.Array, next_values: jax.Array, stop_targets: bool
) -> jax.Array:
    return stop(ep.rewards + ep.continuing * next_values, stop_targets) - values


def discounted_returns(
    rewards: ArrayLike,
    next_values: ArrayLike | None = None,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    differentiate_targets: bool = False,
) -> jax.Array:
    """Reward-to-go Gₜ = Σₖ (Πᵢ₌ₜᵏ⁻¹ γᵢ) rₖ over the rest of step t's episode.

    Recursively Gₜ = rₜ + γₜ(1 − terminatedₜ)·Gₜ₊₁, except where the episode is cut
    (``truncated[t]``, or t = T − 1): there Gₜ₊₁ is replaced by V(sₜ₊₁) =
    ``next_values[t]`` when `next_values` is given, and by 0 when it is not: the plain
    Monte-Carlo reward-to-go Gₜ = Σ_{t'≥t} r_{t'} of the UCLA course notes, Week 5
    "Policy Optimization I: Policy Gradient and Actor-Critic" ("Reduce Variance of Policy
    Gradient using Causality").

    Args:
      rewards: ``[T, *batch]`` floats.
      next_values: optional ``[T, *batch]`` values of the true successor states, used
        only at truncations and at the batch's last step.
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged (``truncated=None``: no time limits).
      gamma: scalar or ``[T, *batch]`` in [0, 1].
      differentiate_targets: let gradients flow into the returns (through `rewards`,
        `next_values` and `gamma`); by default they are under ``stop_gradient``.

    Returns:
      G, ``[T, *batch]``.
    """
    ep, (next_values,) = episodes(
        "discounted_returns", rewards, terminated, truncated, gamma, ("next_values", next_values)
    )
    return _returns_to_go(ep, next_values, None, stop_targets=not differentiate_targets)


@functools.partial(jax.jit, static_argnames="stop_targets")
def _returns_to_go(
    ep: Episodes, next_values: jax.Array | None, lambda_: jax.Array | None, stop_targets: bool
) -> jax.Array:
    return stop(_cut_returns(ep, next_values, lambda_), stop_targets)


def _cut_returns(
    ep: Episodes, next_values: jax.Array | None, lambda_: jax.Array | None
) -> jax.Array:
    """Gₜ = rₜ + γₜ(1−termₜ)[(1−λₜ)V'ₜ + λₜ·(truncₜ ? V'ₜ : Gₜ₊₁)], G_T = V'_{T−1}.

    λ = 1 when `lambda_` is None; V' = 0 (no bootstrap) when `next_values` is None.
    """
    if next_values is None:
        init = jnp.zeros(ep.rewards.shape[1:], ep.rewards.dtype)
        next_values = jnp.zeros((), ep.rewards.dtype)
    else:
        init = next_values[-1]
    inputs = dict(
        r=ep.rewards, term=ep.terminated, trunc=ep.truncated, gamma=ep.gamma, v=next_values
    )
    if lambda_ is None:
        return scan_over_time(_reward_to_go, init, reverse=True, **inputs)
    return scan_over_time(_lambda_return, init, reverse=True, lam=lambda_, **inputs)


def _reward_to_go(g_next, r, term, trunc, gamma, v):
    return r + jnp.where(term, jnp.zeros((), r.dtype), gamma) * jnp.where(trunc, v, g_next)


def _lambda_return(g_next, r, term, trunc, gamma, v, lam):
    follow = jnp.where(trunc, v, g_next)
    return r + jnp.where(term, jnp.zeros((), r.dtype), gamma) * (v + lam * (follow - v))


def episode_returns(
    rewards: ArrayLike,
    next_values: ArrayLike | None = None,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    differentiate_targets: bool = False,
) -> jax.Array:
    """The whole-episode return R(τ) given to every step of its episode.

    R(τ) = Σₖ (Πᵢ₌ₜ₀ᵏ⁻¹ γᵢ) rₖ summed from the episode's first step t₀ — the
    "no causality" REINFORCE weight ∇log p(τ)·R(τ) of the UCLA course notes, Week 5
    ("Likelihood Ratio Policy Gradient"), and of the course handout "Reinforcement
    Learning: Theories & Applications", Lecture 5 "Policy Gradient" ("Direct policy
    differentiation"), which also credits each action with rewards received before it.
    With γ = 1 it is the plain episode sum.
    An episode already running when the batch starts is counted from step 0; its end
    is bootstrapped exactly as in :func:`discounted_returns`.

    Args and shapes as :func:`discounted_returns`. Returns ``[T, *batch]``.
    """
    ep, (next_values,) = episodes(
        "episode_returns", rewards, terminated, truncated, gamma, ("next_values", next_values)
    )
    return _episode_returns(ep, next_values, stop_targets=not differentiate_targets)


@functools.partial(jax.jit, static_argnames="stop_targets")
def _episode_returns(ep: Episodes, next_values: jax.Array | None, stop_targets: bool) -> jax.Array:
    to_go = _cut_returns(ep, next_values, lambda_=None)
    fill = scan_over_time(
        _carry_forward,
        jnp.zeros(to_go.shape[1:], to_go.dtype),
        reverse=False,
        start=episode_starts(ep.terminated | ep.truncated),
        g=to_go,
    )
    return stop(fill, stop_targets)


def _carry_forward(e_before, start, g):
    return jnp.where(start, g, e_before)


def discount_weights(
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    dtype: DTypeLike | None = None,
) -> jax.Array:
    """γᵗ counted from each episode's start: wₜ = Πᵢ₌ₜ₀ᵗ⁻¹ γᵢ (w = 1 at t₀).

    The factor of Sutton & Barto's episodic REINFORCE update θ ← θ + α γᵗ Gₜ ∇ln π(Aₜ|Sₜ)
    (section 13.3) that makes the estimate unbiased for the discounted start-state
    objective J₁. An episode already running when the batch starts is counted from 0.

    Args:
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged (``truncated=None``: no time limits). They set the shape of the
        result, so at most one of them may be None.
      gamma: scalar or ``[T, *batch]`` in [0, 1].
      dtype: floating dtype of the result; defaults to gamma's if it is a float array,
        else JAX's default float.

    Returns:
      w, ``[T, *batch]``.
    """
    fn = "discount_weights"
    if terminated is None and truncated is None:
        raise checks.error(
            fn,
            "terminated",
            "and `truncated` cannot both be None: one of them gives the shape [T, *batch]",
        )
    shaped_arg = "truncated" if terminated is None else "terminated"
    shaped = truncated if terminated is None else terminated
    shaped = checks.as_array(shaped, fn, shaped_arg)
    if shaped.ndim < 1:
        raise checks.error(
            fn,
            shaped_arg,
            f"must be time-major [T, *batch] (at least 1 axis), got shape {shaped.shape}",
        )
    if dtype is None:
        gamma_dtype = jnp.asarray(gamma).dtype
        floating = jnp.issubdtype(gamma_dtype, jnp.floating)
        dtype = gamma_dtype if floating else jnp.result_type(float)
    template = jax.ShapeDtypeStruct(shaped.shape, dtype)
    term = checks.flag_array(terminated, template, fn, "terminated", like_arg=shaped_arg)
    trunc = checks.flag_array(truncated, template, fn, "truncated", like_arg=shaped_arg)
    gamma = checks.unit_interval(gamma, template, fn, "gamma", like_arg=shaped_arg)
    return _discount_weights(term, trunc, gamma)


@jax.jit
def _discount_weights(term: jax.Array, trunc: jax.Array, gamma: jax.Array) -> jax.Array:
    if gamma.ndim:  # wₜ multiplies in γₜ₋₁: shift per-step discounts down one step
        gamma = jnp.concatenate([jnp.ones_like(gamma[:1]), gamma[:-1]], axis=0)
    return scan_over_time(
        _restart_or_discount,
        jnp.zeros(term.shape[1:], gamma.dtype),
        reverse=False,
        start=episode_starts(term | trunc),
        gamma_before=gamma,
    )


def _restart_or_discount(w_before, start, gamma_before):
    return jnp.where(start, jnp.ones((), w_before.dtype), gamma_before * w_before)


def n_step_returns(
    rewards: ArrayLike,
    next_values: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    n: int,
    differentiate_targets: bool = False,
) -> jax.Array:
    """n-step bootstrapped returns G⁽ⁿ⁾ₜ = Σₖ₌₀^{m−1} (Πᵢ<ₖ γₜ₊ᵢ) rₜ₊ₖ + (Πᵢ<ₘ γₜ₊ᵢ)·V(sₜ₊ₘ).

    m = n, or fewer steps where the episode is cut first: a termination inside the
    window bootstraps nothing, a truncation (or the batch's end) bootstraps from that
    step's `next_values`. n = 1 is the TD(0) target rₜ + γV(sₜ₊₁); n ≥ T is the
    bootstrapped Monte-Carlo return of :func:`discounted_returns`. Sutton & Barto, 7.1.

    Args:
      rewards, next_values: ``[T, *batch]`` floats (rₜ, V(sₜ₊₁)).
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged (``truncated=None``: no time limits).
      gamma: scalar or ``[T, *batch]`` in [0, 1].
      n: static Python int ≥ 1.
      differentiate_targets: let gradients flow into the targets; by default they are
        under ``stop_gradient``.

    Returns:
      G⁽ⁿ⁾, ``[T, *batch]``.
    """
    fn = "n_step_returns"
    n = checks.positive_int(n, fn, "n")
    ep, (next_values,) = episodes(
        fn, rewards, terminated, truncated, gamma, ("next_values", next_values)
    )
    require(next_values, fn, "next_values")
    return stop(_n_step(ep, next_values, n), not differentiate_targets)


@functools.partial(jax.jit, static_argnames="n")  # eager calls reuse the compiled loop
def _n_step(ep: Episodes, next_values: jax.Array, n: int) -> jax.Array:
    # G⁽ᵏ⁾ₜ = aₜ + cₜ·G⁽ᵏ⁻¹⁾ₜ₊₁ with G⁽¹⁾ = r + γ(1−term)V'; each pass widens the window
    # by one step, so n − 1 whole-array passes (capped at T − 1) give G⁽ⁿ⁾. Past the
    # batch's end the window is padded with V'_{T−1}, which bootstraps the last step.
    cont = ep.continuing
    one_step = ep.rewards + cont * next_values
    a = ep.rewards + cont * jnp.where(ep.truncated, next_values, 0.0)
    c = jnp.where(ep.truncated, 0.0, cont)

    def widen(_, g):
        shifted = jnp.concatenate([g[1:], next_values[-1:]], axis=0)
        return a + c * shifted

    passes = min(n, ep.rewards.shape[0]) - 1
    return jax.lax.fori_loop(0, passes, widen, one_step, unroll=min(passes, 4) or 1)


def lambda_returns(
    rewards: ArrayLike,
    next_values: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    lambda_: ArrayLike,
    differentiate_targets: bool = False,
) -> jax.Array:
    """λ-returns Gᵗ^λ = rₜ + γₜ(1 − terminatedₜ)[(1 − λₜ)V(sₜ₊₁) + λₜ Gᵗ₊₁^λ].

    The geometric (1 − λ)λⁿ⁻¹ mixture of n-step returns (Sutton & Barto, 12.1); where
    the episode is truncated (or the batch ends) Gₜ₊₁^λ is replaced by V(sₜ₊₁). λ = 0
    gives the TD(0) target, λ = 1 the bootstrapped Monte-Carlo return. With
    ``next_values[t] == values[t+1]`` inside episodes, Gᵗ^λ = GAE(γ, λ)ₜ + V(sₜ).

    Args:
      rewards, next_values: ``[T, *batch]`` floats (rₜ, V(sₜ₊₁)).
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged (``truncated=None``: no time limits).
      gamma, lambda_: scalars or ``[T, *batch]`` in [0, 1].
      differentiate_targets: let gradients flow into the targets; by default they are
        under ``stop_gradient``.

    Returns:
      G^λ, ``[T, *batch]``.
    """
    fn = "lambda_returns"
    ep, (next_values,) = episodes(
        fn, rewards, terminated, truncated, gamma, ("next_values", next_values)
    )
    require(next_values, fn, "next_values")
    lambda_ = checks.unit_interval(lambda_, ep.rewards, fn, "lambda_")
    return stop(_cut_returns(ep, next_values, lambda_), not differentiate_targets)
