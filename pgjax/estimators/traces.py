"""Off-policy multi-step corrections: V-trace, Retrace, Tree-backup, Q^π(λ), IS TD(λ).

Data come from a behavior policy μ; values are wanted for a target policy π. Each
function here is a backward recursion over time whose per-step trace coefficient cₜ
decides how much of the next step's correction is kept: a product of cut ratios makes
the estimate safe (bounded variance) and still multi-step where π and μ agree.

Conventions (``docs/design.md``, "Array conventions", and
:mod:`pgjax.estimators.returns`): arrays are time-major ``[T, *batch]``; step t is the
transition (xₜ, aₜ, rₜ, xₜ₊₁); ``terminated[t]`` (xₜ₊₁ terminal, worth 0) and
``truncated[t]`` (cut by a time limit: bootstrap from ``next_values[t]``, the value of the
*true* successor, gymnax's ``final_observation``) are separate boolean flags. Either flag
ends every trace: no credit and no product of ratios crosses an episode boundary, and the
batch's last step is a cut too. γ and λ are scalars or per-step arrays in [0, 1];
λₜ belongs to step t: it weighs what step t inherits from step t + 1.

Ratios. ``log_probs[t]`` = log π(aₜ|xₜ) and ``behavior_log_probs[t]`` = log μ(aₜ|xₜ);
the ratio wₜ = π(aₜ|xₜ)/μ(aₜ|xₜ) = exp(clip(log π − log μ, −L, L)) is formed in log space as in
:mod:`pgjax.estimators.offpolicy` (L = ``max_log_ratio``, by default half the log of the
dtype's largest number), so any log-prob gap (±10⁴, ±inf) gives a finite ratio. Ratios
and trace coefficients never carry gradient.

Gradients. Targets are under ``stop_gradient`` unless ``differentiate_targets=True``,
and TD errors (target − V(xₜ)) by default keep exactly −∇V(xₜ), as :func:`pgjax.gae`'s
advantages do; V-trace's policy-gradient advantages never carry gradient (they weigh ∇log π).

Against rlax (0.1.9), whose functions compute the same quantities where they can express
the input:

- rlax takes one per-step ``discount_t`` = γ(1 − terminated). It cannot tell a time-limit
  cut from a termination: passing a cut as discount 0 drops the bootstrap V(xₜ₊₁) and
  biases the fixed point; passing it as γ lets the trace run into the next episode.
  Here ``terminated`` and ``truncated`` are apart and a cut bootstraps from
  ``next_values``. Without truncation, rlax's ``discount_t`` is
  ``gamma * (1 - terminated)``.
- rlax takes [T] arrays of one trajectory (vmapped by the user over the batch); here
  any trailing batch shape works in one call.
- rlax's V-trace takes ratios ρ (Retrace: probabilities π(a), μ(a) plus an ε = 1e-8 on
  μ); here log-probabilities, so no ratio is formed as a quotient.
- λ is inside the trace, as in rlax: cₜ = λₜ·min(c̄, wₜ), not min(λ, wₜ). rlax has no
  c̄ (it is 1 there, the default here).
- rlax's ``vtrace`` returns errors vₛ − V(xₛ) and its ``retrace`` returns target − Q;
  here :func:`vtrace` and :func:`retrace` return the targets.
- rlax's ``q_lambda`` is Peng's Q(λ), a λ-return on max_a Q; :func:`q_lambda` here is
  Harutyunyan et al.'s Q^π(λ) (see there for the mapping).
- rlax's ``sample_mask`` is not offered: cut the batch with ``truncated`` instead.

References: Espeholt et al. (2018), "IMPALA: Scalable Distributed Deep-RL with Importance
Weighted Actor-Learner Architectures" (V-trace, eq. 1 and Theorem 1, section 4.2);
Munos, Stepleton, Harutyunyan & Bellemare (2016), "Safe and Efficient Off-Policy
Reinforcement Learning" (Retrace(λ), eq. 4, Table 1); Precup, Sutton & Singh (2000),
"Eligibility Traces for Off-Policy Policy Evaluation" (tree backup, per-decision
importance sampling); Harutyunyan, Bellemare, Stepleton & Munos (2016), "Q(λ) with
Off-Policy Corrections"; Zahavy et al. (2020), "A Self-Tuning Actor-Critic Algorithm"
(arXiv:2002.12928, leaky V-trace); Sutton & Barto (2018), 12.9-12.11.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from pgjax.estimators import checks
from pgjax.estimators._core import Episodes, episodes, require, scan_over_time, stop
from pgjax.estimators.advantages import _minus_values
from pgjax.estimators.offpolicy import _log_ratios

__all__ = [
    "VTraceAdvantages",
    "importance_corrected_td_errors",
    "q_lambda",
    "retrace",
    "retrace_continuous",
    "tree_backup",
    "vtrace",
    "vtrace_advantages",
]


class VTraceAdvantages(NamedTuple):
    """V-trace's value targets, TD errors and policy-gradient advantages, ``[T, *batch]``."""

    targets: jax.Array  # vₛ, under stop_gradient unless differentiate_targets
    td_errors: jax.Array  # vₛ − V(xₛ), whose gradient is −∇V(xₛ)
    pg_advantages: jax.Array  # ρ^pg_s(rₛ + γₛ v̂ₛ₊₁ − V(xₛ)), no gradient


def _backward(x: jax.Array, k: jax.Array) -> jax.Array:
    """yₜ = xₜ + kₜ·yₜ₊₁ from t = T − 1 down (y_T = 0), with kₜ = 0 taking nothing.

    Every trace of this module is this linear recurrence on coefficients formed before
    it, elementwise over the whole batch (one fused pass), so that the scan's step is
    one multiply-add on the batch row. Forming them inside the step instead (as the
    returns do) gave V-trace 1.2 times rlax's time at [T = 1024, B = 64], where this
    form takes 0.4 (and 0.2 at [128, 1024]; ``benchmarks/estimators.py``): a heavier
    step is paid T times.
    """
    return scan_over_time(_accumulate, jnp.zeros(x.shape[1:], x.dtype), reverse=True, x=x, k=k)


def _accumulate(y_next: jax.Array, x: jax.Array, k: jax.Array) -> jax.Array:
    return x + _times(k, y_next)


def _next_step(x: jax.Array, last: jax.Array) -> jax.Array:
    """xₜ₊₁ at step t, `last` at t = T − 1."""
    return jnp.concatenate([x[1:], last[None]], axis=0)


def _times(coefficient: jax.Array, x: jax.Array) -> jax.Array:
    """coefficient·x, and exactly 0 where the coefficient is 0 (never 0·inf = NaN).

    A step whose trace is cut (a termination, λ = 0) must take nothing from the next
    one, not even an overflow of the next episode's ratios. A NaN coefficient (a traced
    γ or λ out of range) still makes the product NaN.
    """
    return jnp.where(coefficient == 0, jnp.zeros((), x.dtype), coefficient * x)


def _is_one(x: ArrayLike) -> bool:
    """`x` is a concrete scalar 1 (no leaky mixing to compute)."""
    concrete = checks.concrete_values(x)
    return concrete is not None and concrete.ndim == 0 and bool(concrete == 1)


# ------------------------------------------------------------------------ V-trace


class _VTraceArgs(NamedTuple):
    ep: Episodes
    values: jax.Array
    next_values: jax.Array
    log_rho: jax.Array  # clipped log ratios, stopped
    lambda_: jax.Array


def _vtrace_args(
    fn: str,
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    rewards: ArrayLike,
    values: ArrayLike,
    next_values: ArrayLike,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    lambda_: ArrayLike,
    max_log_ratio: ArrayLike | None,
) -> _VTraceArgs:
    ep, (values, next_values, log_probs, behavior_log_probs) = episodes(
        fn,
        rewards,
        terminated,
        truncated,
        gamma,
        ("values", values),
        ("next_values", next_values),
        ("log_probs", log_probs),
        ("behavior_log_probs", behavior_log_probs),
    )
    require(values, fn, "values")
    require(next_values, fn, "next_values")
    log_rho, _ = _log_ratios(fn, log_probs, behavior_log_probs, max_log_ratio, min_rank=1)
    lambda_ = checks.unit_interval(lambda_, ep.rewards, fn, "lambda_")
    return _VTraceArgs(ep, values, next_values, jax.lax.stop_gradient(log_rho), lambda_)


def _truncation(
    fn: str, arg: str, bar: ArrayLike, alpha: ArrayLike, like: jax.Array
) -> Callable[[jax.Array], jax.Array]:
    """w ↦ α·min(bar, w) + (1 − α)·w (just min(bar, w) when α is a concrete 1)."""
    bar = checks.scalar_above(bar, 0.0, fn, arg, like.dtype)
    if _is_one(alpha):
        return lambda ratio: jnp.minimum(bar, ratio)
    if jnp.ndim(checks.as_array(alpha, fn, "alpha")) != 0:
        raise checks.error(fn, "alpha", f"must be a scalar, got shape {jnp.shape(alpha)}")
    alpha = checks.unit_interval(alpha, like, fn, "alpha")

    def leaky(ratio):
        return alpha * jnp.minimum(bar, ratio) + (1 - alpha) * ratio

    return leaky


def _vtrace(
    args: _VTraceArgs,
    rho_of: Callable[[jax.Array], jax.Array],
    c_of: Callable[[jax.Array], jax.Array],
    pg_rho_of: Callable[[jax.Array], jax.Array] | None,
) -> tuple[jax.Array, ...]:
    """(vₛ, vₛ − V(xₛ)), and ρ^pg_s(rₛ + γₛ(1 − termₛ)v̂ₛ₊₁ − V(xₛ)) with `pg_rho_of`.

    Aₛ = vₛ − V(xₛ) = ρₛδₛ + γₛcₛ(1 − doneₛ)·Aₛ₊₁ with δₛ = rₛ + γₛ(1 − termₛ)V'ₛ − V(xₛ),
    and v̂ₛ₊₁ = V(xₛ₊₁) + λₛAₛ₊₁ inside an episode, V'ₛ where it ends.
    """
    ep = args.ep
    zero = jnp.zeros((), ep.rewards.dtype)
    ratio = jnp.exp(args.log_rho)
    gamma_t = jnp.where(ep.terminated, zero, ep.gamma)
    delta = ep.rewards + gamma_t * args.next_values - args.values
    done = ep.terminated | ep.truncated
    k = jnp.where(done, zero, ep.gamma * args.lambda_) * c_of(ratio)  # γₛcₛ(1 − doneₛ)
    a = _backward(rho_of(ratio) * delta, k)
    if pg_rho_of is None:
        return args.values + a, a
    a_next = _next_step(a, jnp.zeros_like(a[-1]))
    v_next = _next_step(args.values, args.next_values[-1])
    v_hat = jnp.where(done, args.next_values, v_next + _times(args.lambda_, a_next))
    pg = pg_rho_of(ratio) * (ep.rewards + gamma_t * v_hat - args.values)
    return args.values + a, a, pg


def vtrace(
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    rewards: ArrayLike,
    values: ArrayLike,
    next_values: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    lambda_: ArrayLike = 1.0,
    rho_bar: ArrayLike = 1.0,
    c_bar: ArrayLike = 1.0,
    alpha: ArrayLike = 1.0,
    max_log_ratio: ArrayLike | None = None,
    differentiate_targets: bool = False,
) -> jax.Array:
    """V-trace value targets vₛ (Espeholt et al. 2018, eq. 1).

    With the ratio wₜ = π(aₜ|xₜ)/μ(aₜ|xₜ), ρₜ = min(ρ̄, wₜ), cₜ = λₜ·min(c̄, wₜ) and
    δₜ = rₜ + γₜ(1 − terminatedₜ)·V(xₜ₊₁) − V(xₜ) (V(xₜ₊₁) = ``next_values[t]``):

        vₛ = V(xₛ) + Σ_{t=s}^{end} (Π_{i=s}^{t−1} γᵢcᵢ) ρₜδₜ,

    the sum running to the end of step s's episode (a termination, a truncation or the
    batch's last step), computed backwards as
    vₛ − V(xₛ) = ρₛδₛ + γₛcₛ(1 − doneₛ)·(vₛ₊₁ − V(xₛ₊₁)), with V(xₛ₊₁) = ``values[s+1]``
    inside an episode (= ``next_values[s]`` in a consistent rollout).
    By Theorem 1 of the paper, with c̄ ≤ ρ̄ the expected target's fixed point is V^{π_ρ̄}
    of π_ρ̄(a|x) ∝ min(ρ̄μ(a|x), π(a|x)): ρ̄ sets what is evaluated, c̄ (and λ) only how
    fast the trace contracts. ρ̄ = c̄ = ∞ is per-decision importance sampling
    (:func:`importance_corrected_td_errors`); π = μ, λ = 1 is the bootstrapped
    Monte-Carlo return.

    Leaky V-trace (α < 1, Zahavy et al. 2020, as rlax's ``leaky_vtrace``) mixes in the
    untruncated ratio: ρₜ = α·min(ρ̄, wₜ) + (1 − α)·wₜ and
    cₜ = λₜ·(α·min(c̄, wₜ) + (1 − α)·wₜ). With α < 1 or ρ̄ = c̄ = ∞ a run of ratios near
    e^L overflows to ±inf within a few steps (the estimate's scale is beyond the dtype);
    it never gives NaN.

    Against rlax: ``vtrace(...) − values`` is ``rlax.vtrace(v_tm1=values, v_t=next_values,
    r_t=rewards, discount_t=gamma * (1 - terminated), rho_tm1=exp(log_probs −
    behavior_log_probs), lambda_, clip_rho_threshold=rho_bar)`` vmapped over the batch,
    for c̄ = 1 and no truncation; α as rlax's ``leaky_vtrace``'s ``alpha_``.

    Args:
      log_probs: log π(aₜ|xₜ), ``[T, *batch]``.
      behavior_log_probs: log μ(aₜ|xₜ), ``[T, *batch]``.
      rewards: rₜ, ``[T, *batch]``.
      values: V(xₜ), ``[T, *batch]``.
      next_values: V(xₜ₊₁) of the true successor, ``[T, *batch]``.
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged. Required keywords.
      gamma: γ, scalar or ``[T, *batch]`` in [0, 1]. Required keyword.
      lambda_: λ, scalar or ``[T, *batch]`` in [0, 1], inside the traces cₜ.
      rho_bar, c_bar: truncation levels ρ̄, c̄ > 0 (``jnp.inf``: untruncated).
      alpha: α, a scalar in [0, 1]; 1 is V-trace, 0 per-decision importance sampling.
      max_log_ratio: L, the clip −L ≤ log π − log μ ≤ L; None for the dtype's default.
      differentiate_targets: let gradients flow through the targets (rewards, values
        and next values; never through the ratios). By default vₛ is under
        ``stop_gradient``.

    Returns:
      vₛ, ``[T, *batch]``.
    """
    fn = "vtrace"
    args = _vtrace_args(
        fn, log_probs, behavior_log_probs, rewards, values, next_values,
        terminated, truncated, gamma, lambda_, max_log_ratio,
    )  # fmt: skip
    dtype_like = args.ep.rewards
    rho_of = _truncation(fn, "rho_bar", rho_bar, alpha, dtype_like)
    c_of = _truncation(fn, "c_bar", c_bar, alpha, dtype_like)
    targets, _ = _vtrace(args, rho_of, c_of, None)
    return stop(targets, not differentiate_targets)


def vtrace_advantages(
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    rewards: ArrayLike,
    values: ArrayLike,
    next_values: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    lambda_: ArrayLike = 1.0,
    rho_bar: ArrayLike = 1.0,
    c_bar: ArrayLike = 1.0,
    alpha: ArrayLike = 1.0,
    max_log_ratio: ArrayLike | None = None,
    differentiate_targets: bool = False,
    pg_rho_bar: ArrayLike = 1.0,
) -> VTraceAdvantages:
    """V-trace targets, TD errors and policy-gradient advantages (IMPALA's learner).

    ``targets`` are :func:`vtrace`'s vₛ; ``td_errors`` = vₛ − V(xₛ), the critic's error
    (its gradient is −∇V(xₛ): minimizing ½·td_errors² moves V(xₛ) towards vₛ); and

        pg_advantages = ρ^pg_s·(rₛ + γₛ(1 − terminatedₛ)·v̂ₛ₊₁ − V(xₛ)),
        ρ^pg_s = min(ρ̄_pg, wₛ)  (leaky: α·min(ρ̄_pg, wₛ) + (1 − α)·wₛ),
        v̂ₛ₊₁ = λₛ·vₛ₊₁ + (1 − λₛ)·V(xₛ₊₁) inside an episode,
        v̂ₛ₊₁ = ``next_values[s]`` at a cut (a truncation or the batch's last step),

    with V(xₛ₊₁) = ``values[s+1]``: the weight of ∇log π(aₛ|xₛ) in the off-policy
    actor-critic update (Espeholt et al. 2018, section 4.2), entirely under
    ``stop_gradient``. rₛ + γ v̂ₛ₊₁ is the V-trace estimate of Q(xₛ, aₛ): the target vₛ
    given aₛ, which needs no correction at step s itself. At λ = 1, v̂ₛ₊₁ = vₛ₊₁, the
    paper's; λ < 1 mixes in V(xₛ₊₁) as rlax does, so that λ = 0 gives the one-step
    advantage ρ^pg_s·δₛ.

    ``pg_rho_bar`` is an option of its own, with rlax's ``clip_pg_rho_threshold``
    default of 1; the paper clips the policy gradient's ratio at ρ̄ itself
    (``pg_rho_bar=rho_bar``).

    Against rlax: ``(td_errors, pg_advantages)`` are ``rlax.vtrace_td_error_and_advantage``'s
    ``(errors, pg_advantage)`` (``leaky_vtrace_td_error_and_advantage`` for α < 1) with
    the inputs of :func:`vtrace`, for c̄ = 1 and no truncation; its ``q_estimate`` is
    ``pg_advantages / ρ^pg + values``.

    Args:
      log_probs, behavior_log_probs, rewards, values, next_values: as :func:`vtrace`.
      terminated, truncated, gamma, lambda_: as :func:`vtrace`.
      rho_bar, c_bar, alpha, max_log_ratio: as :func:`vtrace`.
      differentiate_targets: let gradients flow through ``targets`` and
        ``td_errors``'s target part (never through the ratios, nor into
        ``pg_advantages``). By default ``targets`` carry none and ``td_errors`` only
        −∇V(xₛ).
      pg_rho_bar: ρ̄_pg > 0, the truncation of the policy-gradient ratio.

    Returns:
      :class:`VTraceAdvantages` ``(targets, td_errors, pg_advantages)``, each
      ``[T, *batch]``.
    """
    fn = "vtrace_advantages"
    args = _vtrace_args(
        fn, log_probs, behavior_log_probs, rewards, values, next_values,
        terminated, truncated, gamma, lambda_, max_log_ratio,
    )  # fmt: skip
    dtype_like = args.ep.rewards
    rho_of = _truncation(fn, "rho_bar", rho_bar, alpha, dtype_like)
    c_of = _truncation(fn, "c_bar", c_bar, alpha, dtype_like)
    pg_rho_of = _truncation(fn, "pg_rho_bar", pg_rho_bar, alpha, dtype_like)
    targets, errors, pg = _vtrace(args, rho_of, c_of, pg_rho_of)
    stopped = not differentiate_targets
    return VTraceAdvantages(
        targets=stop(targets, stopped),
        td_errors=_minus_values(errors, args.values, stopped),
        pg_advantages=jax.lax.stop_gradient(pg),
    )


def _untruncated(ratio: jax.Array) -> jax.Array:
    return ratio


def importance_corrected_td_errors(
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    rewards: ArrayLike,
    values: ArrayLike,
    next_values: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    lambda_: ArrayLike,
    max_log_ratio: ArrayLike | None = None,
    differentiate_targets: bool = False,
) -> jax.Array:
    """Per-decision importance-sampled TD(λ) errors, V-trace with ρ̄ = c̄ = ∞.

    Eₛ = wₛ·(δₛ + γₛλₛ(1 − doneₛ)·Eₛ₊₁) with the untruncated ratio wₛ = π(aₛ|xₛ)/μ(aₛ|xₛ)
    and δₛ the one-step TD error: Eₛ = Σ_{t=s}^{end} (Π_{i=s}^{t−1} γᵢλᵢwᵢ) wₜδₜ, so
    V(xₛ) + Eₛ is the per-decision importance-sampled λ-return of Precup et al. (2000)
    (Sutton & Barto, 12.9): at λ = 1 unbiased for V^π(xₛ) whatever V is inside the
    episode (V only enters as a zero-mean control variate; at a cut V must be V^π), and
    of unbounded variance.
    It is exactly :func:`vtrace_advantages`'s ``td_errors`` at ``rho_bar=c_bar=jnp.inf``
    (the one recursion with both truncations removed). A run of ratios near e^L
    overflows to ±inf, never NaN.

    rlax does not export a counterpart; its private ``rlax._src.multistep`` has one of
    this name, which takes ``r_t=rewards``, ``discount_t=gamma * (1 - terminated)``,
    ``rho_tm1=exp(log_probs − behavior_log_probs)``, ``values=[values; next_values[-1]]``
    and ``lambda_[t]`` = λₜ for a consistent rollout without truncation (pgjax's tests
    import no library's private modules; they check this function against a numpy loop
    of its sum form).

    Args:
      log_probs, behavior_log_probs, rewards, values, next_values: as :func:`vtrace`.
      terminated, truncated, gamma, max_log_ratio: as :func:`vtrace`.
      lambda_: λ, scalar or ``[T, *batch]`` in [0, 1]. Required keyword.
      differentiate_targets: let gradients flow through the target part; by default
        the errors carry only −∇V(xₛ).

    Returns:
      Eₛ, ``[T, *batch]``.
    """
    fn = "importance_corrected_td_errors"
    args = _vtrace_args(
        fn, log_probs, behavior_log_probs, rewards, values, next_values,
        terminated, truncated, gamma, lambda_, max_log_ratio,
    )  # fmt: skip
    _, errors = _vtrace(args, _untruncated, _untruncated, None)
    return _minus_values(errors, args.values, not differentiate_targets)


# ----------------------------------------------------------- Retrace and its family


def _action_values(x: ArrayLike, like: jax.Array, fn: str, arg: str) -> jax.Array:
    """A float ``[T, *batch, A]`` array whose leading axes are `like`'s ``[T, *batch]``."""
    x = checks.float_array(x, fn, arg, min_rank=like.ndim + 1, layout="[T, *batch, A]")
    if x.ndim != like.ndim + 1 or tuple(x.shape[:-1]) != tuple(like.shape):
        raise checks.error(
            fn,
            arg,
            "must be [T, *batch, A] with [T, *batch] the shape of `rewards` "
            f"{tuple(like.shape)}, got {tuple(x.shape)}",
        )
    return x


def _expected_next(
    fn: str, next_action_values: ArrayLike, next_policy_probs: ArrayLike, like: jax.Array
) -> jax.Array:
    """Eₜ = Σₐ π(a|xₜ₊₁)·Q(xₜ₊₁, a), ``[T, *batch]``, in the two arrays' common dtype."""
    q = _action_values(next_action_values, like, fn, "next_action_values")
    pi = _action_values(next_policy_probs, like, fn, "next_policy_probs")
    checks.same_shape(pi, q, fn, "next_policy_probs", "next_action_values", layout="[T, *batch, A]")
    dtype = jnp.result_type(q, pi)
    return jnp.sum(pi.astype(dtype) * q.astype(dtype), axis=-1)


def _off_policy_returns(
    ep: Episodes,
    q_values: jax.Array,
    expected_next: jax.Array,
    lambda_: jax.Array,
    kappa: jax.Array | None,
) -> jax.Array:
    """Gₜ = rₜ + γₜ(1 − termₜ)·Eₜ + γₜλₜ(1 − doneₜ)·κₜ₊₁·(Gₜ₊₁ − qₜ₊₁), G_T's term 0.

    The general off-policy return of Munos et al. (2016, eq. 4) with trace
    cₜ₊₁ = λₜκₜ₊₁ (κ = 1 where `kappa` is None). With bₜ = rₜ + γₜ(1 − termₜ)Eₜ and
    hₜ = γₜλₜ(1 − doneₜ), the part of step t that step t − 1 inherits,
    Dₜ = κₜ(Gₜ − qₜ), is the linear recurrence Dₜ = κₜ(bₜ − qₜ) + κₜhₜ·Dₜ₊₁, and
    Gₜ = bₜ + hₜ·Dₜ₊₁.
    """
    zero = jnp.zeros((), ep.rewards.dtype)
    b = ep.rewards + jnp.where(ep.terminated, zero, ep.gamma) * expected_next
    h = jnp.where(ep.terminated | ep.truncated, zero, ep.gamma * lambda_)
    if kappa is None:
        d = _backward(b - q_values, h)
    else:
        kappa = jax.lax.stop_gradient(kappa)
        d = _backward(kappa * (b - q_values), kappa * h)
    return b + _times(h, _next_step(d, jnp.zeros_like(d[-1])))


def _q_args(
    fn: str,
    rewards: ArrayLike,
    q_values: ArrayLike,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    lambda_: ArrayLike,
    *others: tuple[str, ArrayLike | None],
    action_arrays: tuple[ArrayLike, ArrayLike] | None = None,
) -> tuple[Episodes, jax.Array, Any, jax.Array, list[Any]]:
    """(episodes, Q(xₜ, aₜ), Eₜ, λ, the `others`), all floats in one dtype.

    Eₜ is None without `action_arrays` (typed ``Any``, as :func:`episodes`' arrays are:
    a type checker cannot follow which callers pass them).
    """
    ep, (q_values, *rest) = episodes(
        fn, rewards, terminated, truncated, gamma, ("q_values", q_values), *others
    )
    require(q_values, fn, "q_values")
    expected = None
    if action_arrays is not None:
        expected = _expected_next(fn, *action_arrays, ep.rewards)
        dtype = jnp.result_type(ep.rewards, expected)
        ep = ep._replace(rewards=ep.rewards.astype(dtype), gamma=ep.gamma.astype(dtype))
        q_values, expected = q_values.astype(dtype), expected.astype(dtype)
        rest = [None if x is None else x.astype(dtype) for x in rest]
    lambda_ = checks.unit_interval(lambda_, ep.rewards, fn, "lambda_")
    return ep, q_values, expected, lambda_, rest


def _cut_ratios(
    fn: str,
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    c_bar: ArrayLike,
    max_log_ratio: ArrayLike | None,
    like: jax.Array,
) -> jax.Array:
    """κₜ = min(c̄, π(aₜ|xₜ)/μ(aₜ|xₜ)), from the clipped log ratio."""
    log_rho, _ = _log_ratios(fn, log_probs, behavior_log_probs, max_log_ratio, min_rank=1)
    bar = checks.scalar_above(c_bar, 0.0, fn, "c_bar", like.dtype)
    return jnp.minimum(bar, jnp.exp(log_rho.astype(like.dtype)))


def retrace(
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    rewards: ArrayLike,
    q_values: ArrayLike,
    next_action_values: ArrayLike,
    next_policy_probs: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    lambda_: ArrayLike,
    c_bar: ArrayLike = 1.0,
    max_log_ratio: ArrayLike | None = None,
    differentiate_targets: bool = False,
) -> jax.Array:
    """Retrace(λ) targets for Q(xₜ, aₜ) (Munos et al. 2016), discrete actions.

        Gₜ = rₜ + γₜ(1 − terminatedₜ)·[Eₜ + (1 − doneₜ)·cₜ₊₁·(Gₜ₊₁ − Q(xₜ₊₁, aₜ₊₁))],
        Eₜ = Σₐ π(a|xₜ₊₁)·Q(xₜ₊₁, a),   cₜ₊₁ = λₜ·min(c̄, π(aₜ₊₁|xₜ₊₁)/μ(aₜ₊₁|xₜ₊₁)),

    with no trace term where step t ends its episode or the batch: there
    Gₜ = rₜ + γₜ(1 − terminatedₜ)·Eₜ, Eₜ at the true successor. Equivalently
    Gₜ = Q(xₜ, aₜ) + Σ_{k=t}^{end} γ^{k−t}(Π_{i=t+1}^{k} cᵢ)(rₖ + γEₖ − Q(xₖ, aₖ)).
    Its expected operator is a γ-contraction to Q^π for any μ (Munos et al., Theorem 1),
    safe like tree backup and as efficient as Q^π(λ) where π ≈ μ. λₜ weighs step t's
    inheritance, so with per-step λ the trace from t to t + 1 is λₜ (not λₜ₊₁) times the
    ratio of aₜ₊₁.

    Against rlax: ``retrace(...) − q_values`` is ``rlax.retrace(q_tm1, q_t=
    next_action_values, a_tm1, a_t=actions[1:], r_t=rewards, discount_t=gamma * (1 −
    terminated), pi_t=next_policy_probs, mu_t=μ(aₜ₊₁|xₜ₊₁), lambda_, eps=0)`` for a
    consistent rollout (``q_values[t+1]`` = ``next_action_values[t, a_{t+1}]``,
    ``log_probs[t+1]`` = log ``next_policy_probs[t, a_{t+1}]``) without truncation;
    rlax's c̄ is 1 and it adds ε = 1e-8 to μ.

    Args:
      log_probs: log π(aₜ|xₜ), ``[T, *batch]``.
      behavior_log_probs: log μ(aₜ|xₜ), ``[T, *batch]``.
      rewards: rₜ, ``[T, *batch]``.
      q_values: Q(xₜ, aₜ), ``[T, *batch]`` (``q_values[0]`` does not enter the targets).
      next_action_values: Q(xₜ₊₁, ·) at the true successor, ``[T, *batch, A]``.
      next_policy_probs: π(· | xₜ₊₁), ``[T, *batch, A]``.
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged. Required keywords.
      gamma: γ, scalar or ``[T, *batch]`` in [0, 1]. Required keyword.
      lambda_: λ, scalar or ``[T, *batch]`` in [0, 1]. Required keyword.
      c_bar: c̄ > 0 (1 in Munos et al.; ``jnp.inf`` gives per-decision importance
        sampling).
      max_log_ratio: L, the clip −L ≤ log π − log μ ≤ L; None for the dtype's default.
      differentiate_targets: let gradients flow through the targets (rewards, Q values
        and π(· | xₜ₊₁) in Eₜ; never through the traces). By default Gₜ is under
        ``stop_gradient``.

    Returns:
      Gₜ, ``[T, *batch]``.
    """
    fn = "retrace"
    ep, q_values, expected, lambda_, (log_probs, behavior_log_probs) = _q_args(
        fn, rewards, q_values, terminated, truncated, gamma, lambda_,
        ("log_probs", log_probs), ("behavior_log_probs", behavior_log_probs),
        action_arrays=(next_action_values, next_policy_probs),
    )  # fmt: skip
    kappa = _cut_ratios(fn, log_probs, behavior_log_probs, c_bar, max_log_ratio, ep.rewards)
    targets = _off_policy_returns(ep, q_values, expected, lambda_, kappa)
    return stop(targets, not differentiate_targets)


def retrace_continuous(
    log_probs: ArrayLike,
    behavior_log_probs: ArrayLike,
    rewards: ArrayLike,
    q_values: ArrayLike,
    next_values: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    lambda_: ArrayLike,
    c_bar: ArrayLike = 1.0,
    max_log_ratio: ArrayLike | None = None,
    differentiate_targets: bool = False,
) -> jax.Array:
    """Retrace(λ) targets with a sampled expectation, for continuous actions.

    :func:`retrace`'s recursion with Eₜ replaced by ``next_values[t]``, an estimate of
    E_{a∼π} Q(xₜ₊₁, a) such as Q(xₜ₊₁, a′) for one a′ ∼ π(· | xₜ₊₁) (or a learned V^π):

        Gₜ = rₜ + γₜ(1 − terminatedₜ)·[V'ₜ + (1 − doneₜ)·cₜ₊₁·(Gₜ₊₁ − Q(xₜ₊₁, aₜ₊₁))],
        cₜ₊₁ = λₜ·min(c̄, π(aₜ₊₁|xₜ₊₁)/μ(aₜ₊₁|xₜ₊₁)),

    log π and log μ being densities here. An unbiased one-sample V' leaves the expected
    target that of :func:`retrace`.

    Against rlax: ``retrace_continuous(...) − q_values`` is ``rlax.retrace_continuous(
    q_tm1=q_values, q_t=q_values[1:], v_t=next_values, r_t=rewards, discount_t=gamma *
    (1 − terminated), log_rhos=(log_probs − behavior_log_probs)[1:], lambda_)`` without
    truncation (rlax's c̄ is 1).

    Args:
      log_probs, behavior_log_probs, rewards, q_values: as :func:`retrace`.
      next_values: V'ₜ ≈ E_π Q(xₜ₊₁, ·) at the true successor, ``[T, *batch]``.
      terminated, truncated, gamma, lambda_: as :func:`retrace`.
      c_bar, max_log_ratio: as :func:`retrace`.
      differentiate_targets: let gradients flow through the targets (rewards, Q values,
        next values; never through the traces). By default Gₜ is under
        ``stop_gradient``.

    Returns:
      Gₜ, ``[T, *batch]``.
    """
    fn = "retrace_continuous"
    ep, q_values, _, lambda_, (next_values, log_probs, behavior_log_probs) = _q_args(
        fn, rewards, q_values, terminated, truncated, gamma, lambda_,
        ("next_values", next_values),
        ("log_probs", log_probs), ("behavior_log_probs", behavior_log_probs),
    )  # fmt: skip
    require(next_values, fn, "next_values")
    kappa = _cut_ratios(fn, log_probs, behavior_log_probs, c_bar, max_log_ratio, ep.rewards)
    targets = _off_policy_returns(ep, q_values, next_values, lambda_, kappa)
    return stop(targets, not differentiate_targets)


def tree_backup(
    log_probs: ArrayLike,
    rewards: ArrayLike,
    q_values: ArrayLike,
    next_action_values: ArrayLike,
    next_policy_probs: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    lambda_: ArrayLike,
    differentiate_targets: bool = False,
) -> jax.Array:
    """Tree-backup(λ) targets for Q(xₜ, aₜ) (Precup, Sutton & Singh 2000).

    :func:`retrace`'s recursion with cₜ₊₁ = λₜ·π(aₜ₊₁|xₜ₊₁): each step keeps the part of
    the next correction that π would have taken, whatever μ did, so μ is not needed
    (nor known: the data may come from any policy). Safe for any μ, but it cuts the trace
    even where π = μ (unless π is deterministic), which is what Retrace improves on
    (Munos et al. 2016, Table 1).

    Against rlax: ``rlax.general_off_policy_returns_from_action_values`` with
    ``c_t = λ·π(aₜ₊₁|xₜ₊₁)`` (rlax has no tree-backup function of its own).

    Args:
      log_probs: log π(aₜ|xₜ), ``[T, *batch]`` (discrete: ≤ 0).
      rewards, q_values, next_action_values, next_policy_probs: as :func:`retrace`.
      terminated, truncated, gamma, lambda_: as :func:`retrace`.
      differentiate_targets: as :func:`retrace` (the traces π(aₜ|xₜ) never carry
        gradient).

    Returns:
      Gₜ, ``[T, *batch]``.
    """
    fn = "tree_backup"
    ep, q_values, expected, lambda_, (log_probs,) = _q_args(
        fn, rewards, q_values, terminated, truncated, gamma, lambda_, ("log_probs", log_probs),
        action_arrays=(next_action_values, next_policy_probs),
    )  # fmt: skip
    require(log_probs, fn, "log_probs")
    targets = _off_policy_returns(ep, q_values, expected, lambda_, jnp.exp(log_probs))
    return stop(targets, not differentiate_targets)


def q_lambda(
    rewards: ArrayLike,
    q_values: ArrayLike,
    next_action_values: ArrayLike,
    next_policy_probs: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    lambda_: ArrayLike,
    differentiate_targets: bool = False,
) -> jax.Array:
    """Q^π(λ) targets for Q(xₜ, aₜ) (Harutyunyan, Bellemare, Stepleton & Munos 2016).

    :func:`retrace`'s recursion with cₜ₊₁ = λₜ: no ratio at all,

        Gₜ = rₜ + γₜ(1 − terminatedₜ)·[Eₜ + (1 − doneₜ)·λₜ·(Gₜ₊₁ − Q(xₜ₊₁, aₜ₊₁))],

    the sum of π-expected TD errors rₖ + γEₖ − Q(xₖ, aₖ) discounted by (γλ)^{k−t}. It
    converges to Q^π only when π and μ are close enough for the given λ
    (λ < (1 − γ)/(γ·max‖π − μ‖₁), Harutyunyan et al., Theorem 2), and is the fastest of
    the family where they are. With greedy ``next_policy_probs`` it is Q*(λ).

    Peng's Q(λ), which ``rlax.q_lambda`` computes (G = λ-return on max_a Q(xₜ₊₁, a)), is
    this recursion with the state value Eₜ₋₁ in place of Q(xₜ, aₜ): it is
    ``q_lambda(rewards, q_values=E, next_action_values, one_hot(argmax next_action_values),
    ...)`` with ``E[t+1] = max_a next_action_values[t]`` (``E[0]`` is unused), which is
    also :func:`pgjax.lambda_returns` ``(rewards, next_values=max_a next_action_values)``;
    the two agree whenever the behavior's aₜ₊₁ is the greedy action.

    Args:
      rewards: rₜ, ``[T, *batch]``.
      q_values: Q(xₜ, aₜ), ``[T, *batch]`` (``q_values[0]`` does not enter the targets).
      next_action_values: Q(xₜ₊₁, ·) at the true successor, ``[T, *batch, A]``.
      next_policy_probs: π(· | xₜ₊₁), ``[T, *batch, A]``.
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged. Required keywords.
      gamma, lambda_: scalars or ``[T, *batch]`` in [0, 1]. Required keywords.
      differentiate_targets: let gradients flow through the targets; by default Gₜ is
        under ``stop_gradient``.

    Returns:
      Gₜ, ``[T, *batch]``.
    """
    fn = "q_lambda"
    ep, q_values, expected, lambda_, _ = _q_args(
        fn, rewards, q_values, terminated, truncated, gamma, lambda_,
        action_arrays=(next_action_values, next_policy_probs),
    )  # fmt: skip
    targets = _off_policy_returns(ep, q_values, expected, lambda_, None)
    return stop(targets, not differentiate_targets)
