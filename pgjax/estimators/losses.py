"""Surrogate ("pseudo") losses whose gradient is a policy-gradient estimator, PPO's losses,
and the diagnostics logged beside them.

Every loss returns a scalar to MINIMIZE: its negative gradient is the ascent direction
of the estimator it stands for. Per-step arrays are time-major ``[T, *batch]`` (any
trailing batch shape, no vmap needed). Weights — returns, advantages, TD errors, Q — and
the behavior policy's log-probabilities are always under ``stop_gradient``, so the
only gradient is the one of the estimator.

Reduction rule (all losses and diagnostics): with an optional boolean `mask` of the
per-step shape, the mean over the valid steps, Σₜ mₜ ℓₜ / Σₜ mₜ, and 0 when no step is
valid (never NaN). The ``per_step_*`` variants return ℓₜ unreduced for other rules
(e.g. a sum over time and a mean over N trajectories, the 1/N Σᵢ Σₜ of the handout
below).

Calling convention: the per-step arrays are positional, in the order of a transition
(``log_probs``, ``old_log_probs``, then ``values`` and the derived ``advantages``,
``targets`` or ``weights``); ``mask`` and every option are keyword-only. Names shared
with rlax mean rlax's quantity: :func:`policy_gradient_loss` is
``rlax.policy_gradient_loss`` with log-probabilities in place of (logits, actions). The
entropy term is :func:`entropy_bonus_loss`, of entropies, where ``rlax.entropy_loss``
takes logits.

References: Williams (1992) (REINFORCE); Sutton & Barto (2018), 13.3–13.5; the course
handout "Reinforcement Learning: Theories & Applications", Lecture 5 "Policy Gradient",
"Implementing Policy Gradients" (after Levine, CS 285 lecture 5: the pseudo-loss as
weighted maximum likelihood); Schulman, Wolski, Dhariwal, Radford & Klimov (2017),
"Proximal Policy Optimization Algorithms" (clipped surrogate, eq. 7; KL penalty,
eq. 8); Ye et al. (2020), "Mastering Complex Control in MOBA Games with Deep
Reinforcement Learning" (dual clip); Schulman (2020), "Approximating KL Divergence",
http://joschu.net/blog/kl-approx.html (the k3 estimator); Dhariwal et al.
(2017), OpenAI Baselines ppo2 (value clipping).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from pgjax.estimators import checks
from pgjax.estimators._core import mean_over_valid

__all__ = [
    "approx_kl",
    "clip_fraction",
    "entropy_bonus_loss",
    "masked_mean",
    "per_step_policy_gradient_loss",
    "per_step_ppo_clip_loss",
    "policy_gradient_loss",
    "ppo_clip_loss",
    "value_loss",
]


def _per_step(fn: str, *named: tuple[str, ArrayLike | None]) -> list[jax.Array]:
    """(name, array) pairs → float arrays of the first one's shape, in their common dtype."""
    (first_name, first), *others = named
    first = checks.float_array(first, fn, first_name, min_rank=1)
    arrays = [first]
    for name, array in others:
        array = checks.float_array(array, fn, name)
        checks.same_shape(array, first, fn, name, first_name, layout="[T, *batch]")
        arrays.append(array)
    dtype = jnp.result_type(*arrays)
    return [x.astype(dtype) for x in arrays]


def masked_mean(x: ArrayLike, *, mask: ArrayLike | None = None) -> jax.Array:
    """The losses' reduction: Σₜ mₜ xₜ / Σₜ mₜ over the valid entries, 0 if none is valid.

    Args:
      x: float array of any shape (e.g. a ``per_step_*`` loss).
      mask: optional booleans of the same shape; None means every entry is valid.

    Returns:
      A scalar of `x`'s dtype.
    """
    fn = "masked_mean"
    x = checks.float_array(x, fn, "x")
    return mean_over_valid(x, checks.optional_mask(mask, x, fn))


def _policy_gradient_terms(fn: str, log_probs: ArrayLike, weights: ArrayLike) -> jax.Array:
    log_probs, weights = _per_step(fn, ("log_probs", log_probs), ("weights", weights))
    return -log_probs * jax.lax.stop_gradient(weights)


def per_step_policy_gradient_loss(log_probs: ArrayLike, weights: ArrayLike) -> jax.Array:
    """ℓₜ = −log πθ(aₜ|sₜ)·Ψₜ with Ψₜ under stop_gradient (see :func:`policy_gradient_loss`).

    Args:
      log_probs: ``[T, *batch]`` floats, log πθ(aₜ|sₜ) (differentiable in θ).
      weights: ``[T, *batch]`` floats, Ψₜ.

    Returns:
      ℓ, ``[T, *batch]``.
    """
    return _policy_gradient_terms("per_step_policy_gradient_loss", log_probs, weights)


def policy_gradient_loss(
    log_probs: ArrayLike, weights: ArrayLike, *, mask: ArrayLike | None = None
) -> jax.Array:
    """The policy-gradient pseudo-loss L(θ) = −(1/Σₜmₜ) Σₜ mₜ log πθ(aₜ|sₜ)·Ψₜ.

    Ψₜ is under stop_gradient, so −∇θL = (1/Σₜmₜ) Σₜ mₜ Ψₜ ∇θ log πθ(aₜ|sₜ), the
    policy-gradient estimate, with the weight Ψₜ choosing the estimator: the episode
    return R(τ) (REINFORCE without causality), the reward-to-go Gₜ (REINFORCE), Gₜ − b
    (with a baseline), an advantage Âₜ (advantage actor-critic, GAE), the TD error δₜ
    (TD actor-critic) or a critic Q_w(sₜ, aₜ) (QAC), times γᵗ for the discounted J₁
    (Sutton & Barto 13.3). A minimizer descends it. The pseudo-loss J̃(θ) =
    (1/N) Σᵢ Σₜ log πθ(aᵢₜ|sᵢₜ) Q̂ᵢₜ of the "Theories & Applications" handout (Lecture 5,
    "Implementing Policy Gradients") is −T times this for N full trajectories of length
    T: the same direction, a step size T times smaller.

    It is weighted maximum likelihood, −log π being the negative log-likelihood of the
    action taken:

    - categorical π = softmax(l(s)): −log π(a|s) is the softmax cross-entropy of the
      logits with the one-hot label a, so L is the Ψ-weighted mean cross-entropy;
    - Gaussian π = N(μ(s), Σ) with a fixed Σ: −log π(a|s) = ½‖a − μ(s)‖²_{Σ⁻¹} + const,
      so L has the gradient of the Ψ-weighted mean squared error ½‖a − μ(s)‖²_{Σ⁻¹}.

    The same quantity as ``rlax.policy_gradient_loss(logits_t, a_t, adv_t, w_t)``, which
    takes a softmax's logits and the actions where this takes their log-probabilities:
    ``policy_gradient_loss(categorical_log_prob(logits, a), adv)`` equals
    ``rlax.policy_gradient_loss(logits, a, adv, ones)``. rlax's per-step weights wₜ
    multiply a mean over all T steps, (1/T) Σₜ wₜℓₜ; a `mask` here averages over the
    valid steps, Σₜ mₜℓₜ / Σₜ mₜ.

    Args:
      log_probs: ``[T, *batch]`` floats, log πθ(aₜ|sₜ).
      weights: ``[T, *batch]`` floats, Ψₜ.
      mask: optional ``[T, *batch]`` booleans, the valid steps.

    Returns:
      L, a scalar to minimize.
    """
    fn = "policy_gradient_loss"
    terms = _policy_gradient_terms(fn, log_probs, weights)
    return mean_over_valid(terms, checks.optional_mask(mask, terms, fn))


def _k3(log_ratio: jax.Array) -> jax.Array:
    """(r − 1) − log r with log r given; expm1 keeps it accurate as r → 1."""
    return jnp.expm1(log_ratio) - log_ratio


def _ppo_terms(
    fn: str,
    log_probs: ArrayLike,
    old_log_probs: ArrayLike,
    advantages: ArrayLike,
    clip_epsilon: ArrayLike,
    dual_clip: ArrayLike | None,
    kl_coef: ArrayLike | None,
) -> jax.Array:
    log_probs, old_log_probs, advantages = _per_step(
        fn,
        ("log_probs", log_probs),
        ("old_log_probs", old_log_probs),
        ("advantages", advantages),
    )
    dtype = log_probs.dtype
    epsilon = checks.scalar_above(clip_epsilon, 0.0, fn, "clip_epsilon", dtype)
    log_ratio = log_probs - jax.lax.stop_gradient(old_log_probs)
    ratio = jnp.exp(log_ratio)
    advantages = jax.lax.stop_gradient(advantages)
    clipped_ratio = jnp.clip(ratio, 1.0 - epsilon, 1.0 + epsilon)
    objective = jnp.minimum(ratio * advantages, clipped_ratio * advantages)
    if dual_clip is not None:
        c = checks.scalar_above(dual_clip, 1.0, fn, "dual_clip", dtype)
        objective = jnp.where(advantages < 0, jnp.maximum(objective, c * advantages), objective)
    loss = -objective
    if kl_coef is not None:
        beta = checks.scalar_above(kl_coef, 0.0, fn, "kl_coef", dtype, inclusive=True)
        loss = loss + beta * _k3(log_ratio)
    return loss


def per_step_ppo_clip_loss(
    log_probs: ArrayLike,
    old_log_probs: ArrayLike,
    advantages: ArrayLike,
    *,
    clip_epsilon: ArrayLike = 0.2,
    dual_clip: ArrayLike | None = None,
    kl_coef: ArrayLike | None = None,
) -> jax.Array:
    """Unreduced PPO clipped surrogate ℓₜ (see :func:`ppo_clip_loss`), ``[T, *batch]``."""
    return _ppo_terms(
        "per_step_ppo_clip_loss",
        log_probs,
        old_log_probs,
        advantages,
        clip_epsilon,
        dual_clip,
        kl_coef,
    )


def ppo_clip_loss(
    log_probs: ArrayLike,
    old_log_probs: ArrayLike,
    advantages: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    clip_epsilon: ArrayLike = 0.2,
    dual_clip: ArrayLike | None = None,
    kl_coef: ArrayLike | None = None,
) -> jax.Array:
    """PPO's clipped surrogate loss (Schulman et al. 2017, eq. 7), as a mean to minimize.

    ℓₜ = −min(rₜÂₜ, clip(rₜ, 1 − ε, 1 + ε)Âₜ) with rₜ = πθ(aₜ|sₜ)/πθ_old(aₜ|sₜ) =
    exp(log πθ − log πθ_old). Â and log πθ_old are under stop_gradient.

    - Dual clip (Ye et al. 2020), c = `dual_clip` > 1: where Âₜ < 0 the objective becomes
      max(min(rₜÂₜ, clip(rₜ)Âₜ), c·Âₜ), bounding the loss when rₜ ≫ 1.
    - KL penalty (eq. 8's β·KL[πθ_old, πθ]), β = `kl_coef` ≥ 0: adds β·k3ₜ with
      k3ₜ = (rₜ − 1) − log rₜ, Schulman's low-variance estimator, which is ≥ 0 and whose
      mean under the old policy's actions is KL(πθ_old ‖ πθ) (see :func:`approx_kl`).
      An adaptive β may be traced. With ``clip_epsilon`` large and β > 0 this is the
      paper's KL-penalty variant.

    Args:
      log_probs: ``[T, *batch]`` floats, log πθ(aₜ|sₜ) under the current parameters.
      old_log_probs: ``[T, *batch]`` floats, log πθ_old(aₜ|sₜ) from the rollout.
      advantages: ``[T, *batch]`` floats, Âₜ.
      mask: optional ``[T, *batch]`` booleans, the valid steps.
      clip_epsilon: ε > 0 (scalar; may be traced, e.g. annealed).
      dual_clip: None (off) or c > 1.
      kl_coef: None (off) or β ≥ 0.

    Returns:
      Σₜ mₜ ℓₜ / Σₜ mₜ, a scalar to minimize.
    """
    fn = "ppo_clip_loss"
    terms = _ppo_terms(fn, log_probs, old_log_probs, advantages, clip_epsilon, dual_clip, kl_coef)
    return mean_over_valid(terms, checks.optional_mask(mask, terms, fn))


def value_loss(
    values: ArrayLike,
    targets: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    old_values: ArrayLike | None = None,
    clip_epsilon: ArrayLike | None = None,
) -> jax.Array:
    """The critic's regression loss L(φ) = mean over valid steps of ½(V_φ(sₜ) − yₜ)².

    The targets yₜ (Monte-Carlo or λ-returns, TD targets) are under stop_gradient. With
    `clip_epsilon` ε (and `old_values` V_old, the rollout's values), the PPO-style clipped
    loss of OpenAI Baselines' ppo2::

      ½ max((V − y)², (V_old + clip(V − V_old, −ε, ε) − y)²),

    whose gradient vanishes once V(sₜ) has moved more than ε from V_old in the direction
    that reduces the error: a trust region for the critic.

    Args:
      values: ``[T, *batch]`` floats, V_φ(sₜ) (differentiable).
      targets: ``[T, *batch]`` floats, yₜ.
      mask: optional ``[T, *batch]`` booleans, the valid steps.
      old_values: ``[T, *batch]`` floats; required with `clip_epsilon`, else unused.
      clip_epsilon: None (no clipping) or ε > 0.

    Returns:
      L, a scalar to minimize.
    """
    fn = "value_loss"
    if (old_values is None) != (clip_epsilon is None):
        raise checks.error(fn, "old_values", "and `clip_epsilon` must be given together")
    if clip_epsilon is None:
        values, targets = _per_step(fn, ("values", values), ("targets", targets))
        targets = jax.lax.stop_gradient(targets)
        per_step = 0.5 * jnp.square(values - targets)
    else:
        values, targets, old_values = _per_step(
            fn, ("values", values), ("targets", targets), ("old_values", old_values)
        )
        epsilon = checks.scalar_above(clip_epsilon, 0.0, fn, "clip_epsilon", values.dtype)
        targets = jax.lax.stop_gradient(targets)
        old_values = jax.lax.stop_gradient(old_values)
        clipped = old_values + jnp.clip(values - old_values, -epsilon, epsilon)
        per_step = 0.5 * jnp.maximum(jnp.square(values - targets), jnp.square(clipped - targets))
    return mean_over_valid(per_step, checks.optional_mask(mask, per_step, fn))


def entropy_bonus_loss(entropies: ArrayLike, *, mask: ArrayLike | None = None) -> jax.Array:
    """−(mean entropy over valid steps), −Σₜ mₜ Hₜ / Σₜ mₜ: minimizing it maximizes entropy.

    Add c·entropy_bonus_loss to the total loss for the usual entropy bonus c·H (Williams
    & Peng 1991; Mnih et al. 2016). It takes per-step ENTROPIES, from
    :func:`~pgjax.estimators.distributions.categorical_entropy` or
    :func:`~pgjax.estimators.distributions.gaussian_entropy`, not logits: this is why it
    is not called ``entropy_loss``. ``rlax.entropy_loss(logits_t, w_t)`` takes ``[T, A]``
    logits and computes the softmax entropy itself, −(1/T) Σₜ wₜ H(softmax(lₜ)) (a mean
    over all T steps, wₜ a weight); logits passed here would be read as entropies and
    give −mean(logits) without an error, since their shape cannot tell them apart.
    ``entropy_bonus_loss(categorical_entropy(logits))`` equals
    ``rlax.entropy_loss(logits, ones)``.

    Args:
      entropies: ``[T, *batch]`` floats, Hₜ = H(πθ(· | sₜ)).
      mask: optional ``[T, *batch]`` booleans, the valid steps.

    Returns:
      A scalar to minimize.
    """
    fn = "entropy_bonus_loss"
    (entropies,) = _per_step(fn, ("entropies", entropies))
    return -mean_over_valid(entropies, checks.optional_mask(mask, entropies, fn))


def approx_kl(
    log_probs: ArrayLike, old_log_probs: ArrayLike, *, mask: ArrayLike | None = None
) -> jax.Array:
    """The k3 estimate of KL(πθ_old ‖ πθ) from the actions taken under πθ_old.

    mean over valid steps of k3ₜ = (rₜ − 1) − log rₜ, rₜ = πθ(aₜ|sₜ)/πθ_old(aₜ|sₜ)
    (Schulman 2020). Since E_old[r] = 1 it is unbiased, and unlike k1 = −log r it is ≥ 0
    per sample with a much lower variance when the policies are close. Its gradient is an
    unbiased estimate of ∇θ KL(πθ_old ‖ πθ) (the old log-probs are under
    stop_gradient), so it also serves as a penalty; wrap it in stop_gradient to log it.

    Args:
      log_probs, old_log_probs: ``[T, *batch]`` floats.
      mask: optional ``[T, *batch]`` booleans, the valid steps.

    Returns:
      A scalar ≥ 0.
    """
    fn = "approx_kl"
    log_probs, old_log_probs = _per_step(
        fn, ("log_probs", log_probs), ("old_log_probs", old_log_probs)
    )
    k3 = _k3(log_probs - jax.lax.stop_gradient(old_log_probs))
    return mean_over_valid(k3, checks.optional_mask(mask, k3, fn))


def clip_fraction(
    log_probs: ArrayLike,
    old_log_probs: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    clip_epsilon: ArrayLike = 0.2,
) -> jax.Array:
    """The fraction of valid steps whose ratio lies outside the clip range, ``|rₜ − 1| > ε``.

    The diagnostic of PPO implementations (a rising value means the policy moved too far
    from the rollout's); it carries no gradient.

    Args:
      log_probs, old_log_probs: ``[T, *batch]`` floats.
      mask: optional ``[T, *batch]`` booleans, the valid steps.
      clip_epsilon: ε > 0, as passed to :func:`ppo_clip_loss`.

    Returns:
      A scalar in [0, 1].
    """
    fn = "clip_fraction"
    log_probs, old_log_probs = _per_step(
        fn, ("log_probs", log_probs), ("old_log_probs", old_log_probs)
    )
    epsilon = checks.scalar_above(clip_epsilon, 0.0, fn, "clip_epsilon", log_probs.dtype)
    ratio = jnp.exp(jax.lax.stop_gradient(log_probs - old_log_probs))
    outside = (jnp.abs(ratio - 1.0) > epsilon).astype(log_probs.dtype)
    return mean_over_valid(outside, checks.optional_mask(mask, outside, fn))
