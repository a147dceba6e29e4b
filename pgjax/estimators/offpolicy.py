"""Importance sampling: ratios, self-normalized weights and off-policy policy gradients.

The data were collected by a behavior policy μ; expectations and gradients are wanted
under the target policy πθ. Every function takes per-step log-probabilities of the
actions taken, ``log_probs[t] = log πθ(aₜ|sₜ)`` and ``behavior_log_probs[t] =
log μ(aₜ|sₜ)``, time-major ``[T, *batch]`` with the conventions of
:mod:`pgjax.estimators.returns`: step t is the transition (sₜ, aₜ, rₜ, sₜ₊₁), and either
``terminated[t]`` or ``truncated[t]`` ends an episode, so no product of ratios crosses
an episode boundary inside a batch. An episode already running when the batch starts is
counted from step 0; one cut by the batch's end is counted up to step T − 1.

Log space. ρₜ = πθ(aₜ|sₜ) / μ(aₜ|sₜ) is never formed as a quotient of probabilities: the
per-step log ratio log ρₜ = log πθ − log μ is clipped to [−L, L], products of ratios are
sums of log ratios, and each product is exponentiated once, capped again at e^L. L is
``max_log_ratio``; by default it is half the log of the dtype's largest number (≈ 44.4
in float32, ≈ 354.9 in float64), so that ρ and ρ² stay finite. The cap binds only where
a ratio exceeds ~10¹⁹ (float32), far beyond any usable importance weight, and it keeps
extreme log-prob gaps (±10⁴, ±inf) finite. NaN inputs stay NaN.

Gradients. Where ratios are weights they carry no gradient: every function returns them
under ``stop_gradient`` unless ``differentiate_ratios=True`` (wanted only when the ratio
is itself the surrogate, as in PPO's ρₜÂₜ, whose gradient ρₜ∇log πθ is the
importance-sampled policy gradient). The off-policy losses differentiate only through
the ``log πθ(aₜ|sₜ)`` factor.

Calling convention (``docs/design.md``): the arrays are positional in transition order
(``log_probs``, ``behavior_log_probs``, ``rewards``, ``next_values``); the episode flags,
γ, masks and every option are keyword-only, and ``terminated``, ``truncated`` and
``gamma`` have no default (``truncated=None`` says "no time limits" in so many words).

References: Precup, Sutton & Singh (2000), "Eligibility Traces for Off-Policy Policy
Evaluation" (per-decision importance sampling); Sutton & Barto (2018), 5.5 (ordinary and
weighted importance sampling) and 7.3 (per-decision ratios); the course handout
"Reinforcement Learning: Theories & Applications", Lecture 5 "Policy Gradient", sections
"Off-policy learning & importance sampling" and "Deriving the policy gradient with IS"
(∇J(θ') = E_{τ∼p_θ}[p_θ'(τ)/p_θ(τ)·∇log p_θ'(τ)·r(τ)]); Espeholt et al. (2018),
"IMPALA" (truncated ratios ρ̄, c̄ of V-trace); Degris, White & Sutton (2012),
"Off-Policy Actor-Critic".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike, DTypeLike

from pgjax.estimators import checks
from pgjax.estimators._core import episode_starts, episodes, scan_over_time, stop
from pgjax.estimators.losses import policy_gradient_loss
from pgjax.estimators.returns import discounted_returns

__all__ = [
    "TruncatedRatios",
    "importance_ratios",
    "off_policy_pg_loss",
    "per_decision_ratios",
    "per_decision_returns",
    "self_normalized_weights",
    "trajectory_ratios",
    "truncated_ratios",
    "weighted_importance_sampling",
]


def _max_log_ratio(max_log_ratio: ArrayLike | None, dtype: DTypeLike, fn: str) -> float | jax.Array:
    """L: the given bound, or ½·log(largest finite number of `dtype`)."""
    if max_log_ratio is None:
        return 0.5 * math.log(float(jnp.finfo(dtype).max))
    return checks.scalar_above(max_log_ratio, 0.0, fn, "max_log_ratio", dtype)


def _log_ratios(
    fn: str,
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    max_log_ratio: ArrayLike | None,
    *,
    min_rank: int,
) -> tuple[jax.Array, float | jax.Array]:
    """Checked, clipped log ρₜ = clip(log πθ − log μ, −L, L) and the bound L."""
    log_probs = checks.float_array(log_probs, fn, "log_probs", min_rank=min_rank)
    behavior_log_probs = checks.float_array(behavior_log_probs, fn, "behavior_log_probs")
    checks.same_shape(behavior_log_probs, log_probs, fn, "behavior_log_probs", "log_probs")
    dtype = jnp.result_type(log_probs, behavior_log_probs)
    bound = _max_log_ratio(max_log_ratio, dtype, fn)
    log_rho = log_probs.astype(dtype) - behavior_log_probs.astype(dtype)
    return jnp.clip(log_rho, -bound, bound), bound


def _exp_capped(log_ratio: jax.Array, bound: float | jax.Array) -> jax.Array:
    return jnp.exp(jnp.minimum(log_ratio, bound))


def _episode_flags(
    fn: str, terminated: ArrayLike | None, truncated: ArrayLike | None, like: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """(startₜ, endₜ): step t begins / closes its episode (the batch's edges included)."""
    term = checks.flag_array(terminated, like, fn, "terminated", like_arg="log_probs")
    trunc = checks.flag_array(truncated, like, fn, "truncated", like_arg="log_probs")
    done = term | trunc
    return episode_starts(done), done.at[-1].set(True)


def _restart_sum(total_before: jax.Array, flag: jax.Array, x: jax.Array) -> jax.Array:
    """xₜ where `flag` is set, else xₜ + the running total: the sum restarts there."""
    return jnp.where(flag, x, x + total_before)


def _latest_flagged(y_after: jax.Array, flag: jax.Array, x: jax.Array) -> jax.Array:
    """xₜ where `flag` is set, else the value carried from the neighboring step."""
    return jnp.where(flag, x, y_after)


def _cumulative(log_rho: jax.Array, starts: jax.Array) -> jax.Array:
    """Σ_{k=t₀}^{t} log ρₖ from each step's episode start t₀ (finite inputs: no NaN leak)."""
    zeros = jnp.zeros(log_rho.shape[1:], log_rho.dtype)
    return scan_over_time(_restart_sum, zeros, reverse=False, flag=starts, x=log_rho)


def importance_ratios(
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    *,
    log: bool = False,
    max_log_ratio: ArrayLike | None = None,
    differentiate_ratios: bool = False,
) -> jax.Array:
    """Per-step importance ratios ρₜ = πθ(aₜ|sₜ) / μ(aₜ|sₜ) = exp(log πθ − log μ).

    Args:
      log_probs: log πθ(aₜ|sₜ), floats of any shape (``[T, *batch]``, or ``[N]`` samples
        of a bandit).
      behavior_log_probs: log μ(aₜ|sₜ), the same shape.
      log: return log ρₜ (clipped to [−L, L]) instead of ρₜ.
      max_log_ratio: L, the clip on ``|log ρₜ|`` (see the module docstring); None for the
        dtype's default.
      differentiate_ratios: let gradients flow through the ratios (by default they are
        under ``stop_gradient``).

    Returns:
      ρ (or log ρ), shaped like `log_probs`.
    """
    log_rho, bound = _log_ratios(
        "importance_ratios", log_probs, behavior_log_probs, max_log_ratio, min_rank=0
    )
    out = log_rho if log else _exp_capped(log_rho, bound)
    return stop(out, not differentiate_ratios)


def per_decision_ratios(
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    log: bool = False,
    max_log_ratio: ArrayLike | None = None,
    differentiate_ratios: bool = False,
) -> jax.Array:
    """Per-decision cumulative ratios ρ_{t₀:t} = Π_{k=t₀}^{t} πθ(aₖ|sₖ) / μ(aₖ|sₖ).

    t₀ is the first step of step t's episode: the product restarts after every
    terminated or truncated step. ρ_{t₀:t} reweights anything that depends on the
    actions a_{t₀}, …, aₜ (such as the pair (sₜ, aₜ) or the reward rₜ) from μ to πθ
    (Precup et al. 2000; Sutton & Barto, 7.3).

    Args:
      log_probs, behavior_log_probs: ``[T, *batch]`` floats, log πθ(aₜ|sₜ), log μ(aₜ|sₜ).
      terminated, truncated: ``[T, *batch]`` boolean episode flags, either of which ends
        an episode; None means no step is flagged. Required keywords.
      log: return Σ_{k=t₀}^{t} log ρₖ (of the clipped per-step log ratios, not capped)
        instead; the form to pass to :func:`self_normalized_weights`.
      max_log_ratio: L, see the module docstring.
      differentiate_ratios: let gradients flow through the ratios (by default they are
        under ``stop_gradient``).

    Returns:
      ρ_{t₀:t} (or its log), ``[T, *batch]``.
    """
    fn = "per_decision_ratios"
    log_rho, bound = _log_ratios(fn, log_probs, behavior_log_probs, max_log_ratio, min_rank=1)
    starts, _ = _episode_flags(fn, terminated, truncated, log_rho)
    cumulative = _cumulative(log_rho, starts)
    out = cumulative if log else _exp_capped(cumulative, bound)
    return stop(out, not differentiate_ratios)


def trajectory_ratios(
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    log: bool = False,
    max_log_ratio: ArrayLike | None = None,
    differentiate_ratios: bool = False,
) -> jax.Array:
    """The whole-trajectory ratio p_θ(τ)/p_μ(τ) = Π_{k∈τ} πθ(aₖ|sₖ) / μ(aₖ|sₖ) per step.

    Start distribution and dynamics cancel, so the trajectory likelihood ratio is the
    product of the per-step ratios over the episode; every step of an episode gets its
    episode's product (the weight of the importance-sampled REINFORCE of the "Theories &
    Applications" handout, module docstring: E_μ[p_θ(τ)/p_μ(τ)·R(τ)] = E_πθ[R(τ)]).

    Args and shapes as :func:`per_decision_ratios`; with `log`, Σ_{k∈τ} log ρₖ.

    Returns:
      p_θ(τ)/p_μ(τ) of step t's episode (or its log), ``[T, *batch]``.
    """
    fn = "trajectory_ratios"
    log_rho, bound = _log_ratios(fn, log_probs, behavior_log_probs, max_log_ratio, min_rank=1)
    starts, ends = _episode_flags(fn, terminated, truncated, log_rho)
    cumulative = _cumulative(log_rho, starts)
    # Backwards from each episode's last step, whose cumulative sum is the total.
    total = scan_over_time(
        _latest_flagged,
        jnp.zeros(cumulative.shape[1:], cumulative.dtype),
        reverse=True,
        flag=ends,
        x=cumulative,
    )
    out = total if log else _exp_capped(total, bound)
    return stop(out, not differentiate_ratios)


class TruncatedRatios(NamedTuple):
    """V-trace's truncated importance weights (Espeholt et al. 2018, eq. 1)."""

    rhos: jax.Array  # ρₜ = min(ρ̄, πθ/μ): weights the TD error, sets the fixed point
    cs: jax.Array  # cₜ = min(c̄, πθ/μ): the trace, sets the contraction speed


def truncated_ratios(
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    *,
    rho_bar: ArrayLike = 1.0,
    c_bar: ArrayLike = 1.0,
    max_log_ratio: ArrayLike | None = None,
    differentiate_ratios: bool = False,
) -> TruncatedRatios:
    """Clipped ratios ρₜ = min(ρ̄, πθ(aₜ|sₜ)/μ(aₜ|sₜ)) and cₜ = min(c̄, πθ(aₜ|sₜ)/μ(aₜ|sₜ)).

    Computed as exp(min(log ρₜ, log ρ̄)), so they are finite for any log-prob gap. In
    V-trace ρ̄ ≥ c̄ is assumed; ρ̄ = ∞ (``jnp.inf``) leaves a ratio untruncated (up to the
    cap e^L of the module docstring).

    Args:
      log_probs, behavior_log_probs: floats of any (equal) shape.
      rho_bar, c_bar: truncation levels ρ̄, c̄ > 0.
      max_log_ratio: L, see the module docstring.
      differentiate_ratios: let gradients flow through the ratios (by default they are
        under ``stop_gradient``).

    Returns:
      :class:`TruncatedRatios` ``(rhos, cs)``, each shaped like `log_probs`.
    """
    fn = "truncated_ratios"
    log_rho, bound = _log_ratios(fn, log_probs, behavior_log_probs, max_log_ratio, min_rank=0)
    dtype = log_rho.dtype
    log_rho_bar = jnp.log(checks.scalar_above(rho_bar, 0.0, fn, "rho_bar", dtype))
    log_c_bar = jnp.log(checks.scalar_above(c_bar, 0.0, fn, "c_bar", dtype))
    rhos = _exp_capped(jnp.minimum(log_rho, log_rho_bar), bound)
    cs = _exp_capped(jnp.minimum(log_rho, log_c_bar), bound)
    enabled = not differentiate_ratios
    return TruncatedRatios(stop(rhos, enabled), stop(cs, enabled))


def _axes(axis: int | Sequence[int] | None, ndim: int, fn: str) -> tuple:
    if axis is None:
        return tuple(range(ndim))
    axes = (axis,) if isinstance(axis, int) else tuple(axis)
    for a in axes:
        if not -ndim <= a < ndim:
            raise checks.error(fn, "axis", f"{axis} is out of range for {ndim} axes")
    return tuple(sorted(a % ndim for a in axes))


def self_normalized_weights(
    log_weights: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    axis: int | Sequence[int] | None = None,
) -> jax.Array:
    """Self-normalized importance weights w̃ᵢ = wᵢ / Σⱼ wⱼ, from log wᵢ.

    The weights of weighted importance sampling (Sutton & Barto, eq. 5.6): biased for a
    finite sample but consistent, with far lower variance than the ordinary estimate
    when the weights are heavy-tailed. Computed as a softmax of the log weights, so no
    weight is exponentiated on its own and arbitrarily large log gaps are exact. For
    per-trajectory weighting pass one log p_θ(τ)/p_μ(τ) per episode; for per-decision
    weighting (Precup et al. 2000) pass ``per_decision_ratios(..., log=True)`` and
    normalize over the batch axes at each step, ``axis=tuple(range(1, ndim))``.

    Args:
      log_weights: finite floats of any shape, log wᵢ (e.g. ``log=True`` ratios).
      mask: optional boolean array of the same shape; False entries get weight 0.
      axis: the axis or axes summed over in Σⱼ wⱼ; None for all of them.

    Returns:
      w̃, shaped like `log_weights`, summing to 1 over `axis` (to 0 where no entry there
      is valid).
    """
    fn = "self_normalized_weights"
    log_weights = checks.float_array(log_weights, fn, "log_weights")
    mask = checks.optional_mask(mask, log_weights, fn)
    axes = _axes(axis, log_weights.ndim, fn)
    masked = jnp.where(mask, log_weights, -jnp.inf)
    peak = jnp.max(masked, axis=axes, keepdims=True)
    peak = jnp.where(jnp.isfinite(peak), peak, 0.0)
    unnormalized = jnp.where(mask, jnp.exp(masked - peak), 0.0)
    total = jnp.sum(unnormalized, axis=axes, keepdims=True)
    return unnormalized / jnp.where(total > 0, total, 1.0)


def weighted_importance_sampling(
    log_weights: ArrayLike,
    values: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    axis: int | Sequence[int] | None = None,
) -> jax.Array:
    """The weighted importance-sampling estimate Σᵢ wᵢ fᵢ / Σᵢ wᵢ of E_π[f].

    With wᵢ = p_θ(τᵢ)/p_μ(τᵢ) and fᵢ = R(τᵢ) it is the weighted estimate of J(θ) from
    behavior data (Sutton & Barto, eq. 5.6); weights as in :func:`self_normalized_weights`.

    Args:
      log_weights: finite floats, log wᵢ.
      values: fᵢ, floats of the same shape.
      mask: optional boolean array of the same shape; False entries are left out.
      axis: the axis or axes the estimate averages over; None for all of them.

    Returns:
      The estimate, `values`' shape without `axis` (a scalar for None); 0 where no
      entry is valid.
    """
    fn = "weighted_importance_sampling"
    values = checks.float_array(values, fn, "values")
    log_weights = checks.float_array(log_weights, fn, "log_weights")
    checks.same_shape(values, log_weights, fn, "values", "log_weights")
    weights = self_normalized_weights(log_weights, mask=mask, axis=axis)
    axes = _axes(axis, values.ndim, fn)
    return jnp.sum(jnp.where(weights > 0, weights * values, 0.0), axis=axes)


def per_decision_returns(
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    rewards: ArrayLike,
    next_values: ArrayLike | None = None,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    max_log_ratio: ArrayLike | None = None,
    differentiate_targets: bool = False,
) -> jax.Array:
    """Per-decision importance-sampled returns Ĝₜ = Σ_{k=t}^{end} (Π_{i=t}^{k−1} γᵢ) ρ_{t₀:k} rₖ.

    Each reward is weighted by the ratios of the actions up to it and no further, so
    E_μ[Ĝₜ · f(s_{t₀}, a_{t₀}, …, sₜ, aₜ)] = E_πθ[Gₜ · f(…)] for every f: Ĝₜ is
    ρ_{t₀:t} times an unbiased estimate of Q^π(sₜ, aₜ), and Ĝ_{t₀} estimates V^π(s_{t₀})
    (Precup et al. 2000). Where the episode is cut (``truncated[t]`` or the batch's last
    step) and `next_values` is given, the bootstrap γₖV^π(sₖ₊₁) is weighted by ρ_{t₀:k}
    like the reward of its step; without it the cut return ends there (as in
    :func:`~pgjax.estimators.returns.discounted_returns`, which computes Ĝ on the
    weighted rewards ρ_{t₀:k}rₖ). `next_values` must be values under πθ, not μ.

    Args:
      log_probs, behavior_log_probs: ``[T, *batch]`` floats.
      rewards: ``[T, *batch]`` floats.
      next_values: optional ``[T, *batch]`` V^π(sₜ₊₁), used where the episode is cut.
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged (``truncated=None``: no time limits). Required keywords.
      gamma: scalar or ``[T, *batch]`` in [0, 1]. Required keyword.
      max_log_ratio: L, see the module docstring.
      differentiate_targets: let gradients of the rewards and `next_values` flow
        through Ĝ (by default Ĝ is under ``stop_gradient``; the ratios in it never carry
        gradient).

    Returns:
      Ĝ, ``[T, *batch]``.
    """
    fn = "per_decision_returns"
    ep, (next_values, log_probs, behavior_log_probs) = episodes(
        fn,
        rewards,
        terminated,
        truncated,
        gamma,
        ("next_values", next_values),
        ("log_probs", log_probs),
        ("behavior_log_probs", behavior_log_probs),
    )
    log_rho, bound = _log_ratios(fn, log_probs, behavior_log_probs, max_log_ratio, min_rank=1)
    starts = episode_starts(ep.terminated | ep.truncated)
    weights = jax.lax.stop_gradient(_exp_capped(_cumulative(log_rho, starts), bound))
    return discounted_returns(
        weights * ep.rewards,
        None if next_values is None else weights * next_values,
        terminated=ep.terminated,
        truncated=ep.truncated,
        gamma=ep.gamma,
        differentiate_targets=differentiate_targets,
    )


def off_policy_pg_loss(
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    rewards: ArrayLike,
    next_values: ArrayLike | None = None,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    weighting: str = "per_decision",
    mask: ArrayLike | None = None,
    max_log_ratio: ArrayLike | None = None,
) -> jax.Array:
    """Surrogate loss of the importance-sampled REINFORCE gradient from behavior data.

    L(θ) = −(1/N) Σ_{valid t} sg(Ĝₜ) · log πθ(aₜ|sₜ), so −∇L = (1/N) Σₜ Ĝₜ ∇θ log πθ(aₜ|sₜ)
    with N the number of valid steps, and

    - ``weighting="per_decision"``: Ĝₜ = Σ_{k≥t} γ^{k−t} ρ_{t₀:k} rₖ, the
      :func:`per_decision_returns` (Precup et al. 2000; Degris et al. 2012);
    - ``weighting="trajectory"``: Ĝₜ = p_θ(τ)/p_μ(τ) · Gₜ with Gₜ the reward-to-go of
      :func:`~pgjax.estimators.returns.discounted_returns`, the importance-sampled
      policy gradient E_μ[p_θ(τ)/p_μ(τ) Σₜ ∇log πθ(aₜ|sₜ) Gₜ] of the "Theories &
      Applications" handout (module docstring), with causality.

    Either way E_μ[−∇L] equals the expectation under πθ of the on-policy REINFORCE
    estimate (1/N) Σₜ Gₜ ∇log πθ(aₜ|sₜ): the estimator is unbiased for it when μ > 0
    wherever πθ > 0. The per-decision form usually has the lower variance. Like on-policy practice
    it has no γᵗ factor; with γ = 1 it is unbiased for ∇J of the episodic task. Ratios
    and returns carry no gradient; the gradient flows only through `log_probs`.

    Args:
      log_probs: log πθ(aₜ|sₜ), ``[T, *batch]``, differentiable in θ.
      behavior_log_probs: log μ(aₜ|sₜ), ``[T, *batch]``.
      rewards: ``[T, *batch]`` floats.
      next_values: optional ``[T, *batch]`` V^π(sₜ₊₁), bootstrapped where episodes are cut.
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged (``truncated=None``: no time limits). Required keywords.
      gamma: scalar or ``[T, *batch]`` in [0, 1]. Required keyword.
      weighting: ``"per_decision"`` or ``"trajectory"``.
      mask: optional ``[T, *batch]`` boolean array of the steps averaged over (the returns
        are still computed over every step).
      max_log_ratio: L, see the module docstring.

    Returns:
      The scalar loss L (0 when no step is valid).
    """
    fn = "off_policy_pg_loss"
    checks.one_of(weighting, ("per_decision", "trajectory"), fn, "weighting")
    ep, (next_values, log_probs, behavior_log_probs) = episodes(
        fn,
        rewards,
        terminated,
        truncated,
        gamma,
        ("next_values", next_values),
        ("log_probs", log_probs),
        ("behavior_log_probs", behavior_log_probs),
    )
    mask = checks.optional_mask(mask, ep.rewards, fn)
    target = jax.lax.stop_gradient(log_probs)
    if weighting == "per_decision":
        returns = per_decision_returns(
            target,
            behavior_log_probs,
            ep.rewards,
            next_values,
            terminated=ep.terminated,
            truncated=ep.truncated,
            gamma=ep.gamma,
            max_log_ratio=max_log_ratio,
        )
    else:
        ratios = trajectory_ratios(
            target,
            behavior_log_probs,
            terminated=ep.terminated,
            truncated=ep.truncated,
            max_log_ratio=max_log_ratio,
        )
        returns = ratios * discounted_returns(
            ep.rewards,
            next_values,
            terminated=ep.terminated,
            truncated=ep.truncated,
            gamma=ep.gamma,
        )
    return policy_gradient_loss(log_probs, returns, mask=mask)
