"""Group baselines and sequence-level losses: the estimators of critic-free training on
sampled completions (GRPO, Dr. GRPO, RLOO, DAPO, GSPO) and the KL penalties beside them.

A prompt gets G sampled completions, each one verifiable reward; the advantage of a
completion is its reward against the others of its group, and one advantage weighs every
token of the completion. Every choice that changes the gradient is a keyword without a
default, so a call says which estimator it is.

Layout: **token-last**. A batch of completions is ``[*batch, L]`` (token t of a
completion on the last axis, the layout of language-model code); the per-step arrays of
the environment layer and of :mod:`pgjax.estimators.losses` stay time-major. Rewards are
``[*batch, G]`` with the group on the last axis, or flat ``[B]`` with integer group ids
(groups of any sizes).

- Group advantages (:func:`group_advantages`): Âᵢ = (rᵢ − bᵢ)/(σ + ε) with b the group
  mean (GRPO, Shao et al. 2024), the leave-one-out mean of the others (RLOO: Kool, van
  Hoof & Welling 2019; Ahmadian et al. 2024), or none, and σ the group's or the batch's
  standard deviation (population or sample), or no scale (Dr. GRPO, Liu et al. 2025).
  The leave-one-out estimate is unbiased; the mean including oneself shrinks the
  expected gradient by (1 − 1/G), since rᵢ − r̄ = (1 − 1/G)(rᵢ − b₋ᵢ).
- Sequence losses (:func:`sequence_policy_gradient_loss`, :func:`clipped_sequence_loss`)
  with the aggregation stated: each completion's token mean then the mean over
  completions (GRPO), the token sum over a constant (Dr. GRPO), the token mean over the
  batch (DAPO, Yu et al. 2025), or each completion's token sum. The clipped loss has
  PPO's per-token ratio with DAPO's asymmetric clip [1 − ε_low, 1 + ε_high] and Ye et
  al. (2020)'s dual clip, or GSPO's length-normalised sequence ratio (Zheng et al. 2025).
- KL penalties (:func:`kl_estimate`, :func:`categorical_kl`): Schulman (2020)'s k1, k2,
  k3 estimates of KL(π‖π_ref) from tokens sampled from π, and the exact KL from logits.
  They live here rather than in :mod:`~pgjax.estimators.losses` because they are the
  token-last penalties of these sequence losses (a GRPO loss adds β·kl to each token
  term), and what matters about them is the gradient each one gives as such a loss.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from pgjax.estimators import checks

__all__ = [
    "GROUP_BASELINES",
    "GROUP_SCALES",
    "KL_ESTIMATORS",
    "SEQUENCE_AGGREGATIONS",
    "aggregate_tokens",
    "categorical_kl",
    "clipped_sequence_loss",
    "group_advantages",
    "kl_estimate",
    "sequence_policy_gradient_loss",
]

#: The `baseline` of :func:`group_advantages`.
GROUP_BASELINES = ("mean", "leave_one_out", "none")
#: The `scale` of :func:`group_advantages`.
GROUP_SCALES = ("none", "group_std", "batch_std")
#: The `aggregation` of the sequence losses and :func:`aggregate_tokens`.
SEQUENCE_AGGREGATIONS = ("sequence_mean", "constant", "token_mean", "sequence_sum")
#: The `estimator` of :func:`kl_estimate`.
KL_ESTIMATORS = ("k1", "k2", "k3")
STD_KINDS = ("population", "sample")
RATIO_KINDS = ("token", "sequence")

_SEQUENCES = "[*batch, L]"


# --------------------------------------------------------------------- group advantages


def _needs_two(baseline: str, scale: str, std: str) -> str | None:
    """Why each group needs at least two members, or None where one member will do."""
    if baseline == "leave_one_out":
        return "baseline='leave_one_out'"
    if scale == "group_std" and std == "sample":
        return "scale='group_std' with std='sample'"
    return None


def group_advantages(
    rewards: ArrayLike,
    *,
    baseline: str,
    scale: str,
    group_ids: ArrayLike | None = None,
    num_groups: int | None = None,
    std: str = "population",
    epsilon: ArrayLike = 1e-6,
) -> jax.Array:
    """Each completion's advantage against its group: Âᵢ = (rᵢ − bᵢ)/(σ + ε).

    Baselines bᵢ (`baseline`):

    - ``"mean"``: the group mean r̄ including rᵢ (GRPO; Shao et al. 2024). Without a
      scale its expected gradient is (1 − 1/G)∇J: rᵢ − r̄ = (1 − 1/G)(rᵢ − b₋ᵢ).
    - ``"leave_one_out"``: b₋ᵢ = Σ_{j≠i} rⱼ/(G − 1), the mean of the others (RLOO; Kool
      et al. 2019, Ahmadian et al. 2024), independent of completion i: unbiased. Computed
      as G/(G − 1)·(rᵢ − r̄), the same number without the cancellation of Σ − rᵢ.
    - ``"none"``: bᵢ = 0.

    Scales σ (`scale`): ``"none"`` (σ + ε replaced by 1: Dr. GRPO, Liu et al. 2025),
    ``"group_std"`` (the standard deviation of the group's rewards, GRPO) or
    ``"batch_std"`` (of all rewards of the batch, about the batch mean: TRL's
    ``scale_rewards="batch"``), with ``std="population"`` (divide by n) or ``"sample"``
    (by n − 1). ε is added to σ, as GRPO implementations do. A group whose rewards are
    all equal gets exactly 0 (with ε = 0 too) for the mean and leave-one-out baselines,
    and wherever σ + ε = 0 the advantage is 0, never NaN. The advantages are under
    stop_gradient. σ is computed scaled by the group's largest deviation (its range,
    with group ids), so rewards near the float range (1e30 in float32) give finite
    advantages.

    Layouts: grouped, `rewards` ``[*batch, G]`` with the group on the last axis; or flat,
    `rewards` ``[B]`` with `group_ids` ``[B]`` integers in [0, `num_groups`) (groups of
    any sizes; an id no completion has is an empty group).

    Args:
      rewards: ``[*batch, G]`` floats, or ``[B]`` with `group_ids`.
      baseline: one of :data:`GROUP_BASELINES`.
      scale: one of :data:`GROUP_SCALES`.
      group_ids: optional ``[B]`` integers, each completion's group (flat layout).
      num_groups: static Python int, the number of group ids; given with `group_ids`.
      std: ``"population"`` or ``"sample"``, the standard deviation's divisor (n or
        n − 1); read only with a scale.
      epsilon: ε ≥ 0 added to σ (scalar; may be traced).

    Returns:
      Â, shaped like `rewards`.

    Raises:
      InputError: an unknown option; `group_ids` without `num_groups` or the reverse;
        G < 2, or with ids a group of one, where the leave-one-out baseline or a sample
        group std needs two (ids are checked when concrete; traced, those advantages are
        NaN); ids out of range.
    """
    fn = "group_advantages"
    checks.one_of(baseline, GROUP_BASELINES, fn, "baseline")
    checks.one_of(scale, GROUP_SCALES, fn, "scale")
    checks.one_of(std, STD_KINDS, fn, "std")
    if (group_ids is None) != (num_groups is None):
        given, missing = (
            ("group_ids", "num_groups") if num_groups is None else ("num_groups", "group_ids")
        )
        raise checks.error(fn, given, f"needs `{missing}` too (the flat layout takes both)")
    ddof = 1 if std == "sample" else 0
    needs_two = _needs_two(baseline, scale, std)
    if group_ids is None:
        rewards = checks.float_array(rewards, fn, "rewards", min_rank=1, layout="[*batch, G]")
        if needs_two and rewards.shape[-1] < 2:
            raise checks.error(
                fn,
                "rewards",
                f"needs groups of at least 2 for {needs_two}, got G = {rewards.shape[-1]}",
            )
        if scale == "batch_std" and std == "sample" and rewards.size < 2:
            raise checks.error(
                fn,
                "rewards",
                f"needs at least 2 rewards for a sample batch std, got {rewards.size}",
            )
        epsilon = checks.scalar_above(epsilon, 0.0, fn, "epsilon", rewards.dtype, inclusive=True)
        return _grouped_advantages(rewards, epsilon, baseline=baseline, scale=scale, ddof=ddof)
    num_groups = checks.positive_int(num_groups, fn, "num_groups")
    rewards = checks.float_array(rewards, fn, "rewards", min_rank=1, layout="[B]")
    if rewards.ndim != 1:
        raise checks.error(
            fn, "rewards", f"must be flat [B] with `group_ids`, got shape {rewards.shape}"
        )
    ids = checks.integer_array(group_ids, fn, "group_ids", size=num_groups)
    checks.same_shape(ids, rewards, fn, "group_ids", "rewards", layout="[B]")
    concrete = checks.concrete_values(group_ids)
    if needs_two and concrete is not None:
        sizes = np.bincount(concrete.astype(np.int64), minlength=num_groups)
        single = np.flatnonzero(sizes == 1)
        if single.size:
            raise checks.error(
                fn,
                "group_ids",
                f"needs groups of at least 2 for {needs_two}, got group {single[0]} of 1",
            )
    if scale == "batch_std" and std == "sample" and rewards.size < 2:
        raise checks.error(
            fn, "rewards", f"needs at least 2 rewards for a sample batch std, got {rewards.size}"
        )
    epsilon = checks.scalar_above(epsilon, 0.0, fn, "epsilon", rewards.dtype, inclusive=True)
    return _flat_advantages(
        rewards, ids, epsilon, baseline=baseline, scale=scale, ddof=ddof, num_groups=num_groups
    )


def _max_scaled(x: jax.Array, scale: jax.Array) -> jax.Array:
    """x / scale, with a zero scale read as 1 (then x is 0 too)."""
    return x / jnp.where(scale > 0, scale, jnp.ones((), x.dtype))


def _divided(deviations: jax.Array, denominator: jax.Array) -> jax.Array:
    """deviations / denominator, and 0 where the denominator is 0 (σ = ε = 0); a NaN
    denominator (a rule broken by a traced value) stays NaN."""
    zero = denominator == 0
    one = jnp.ones((), deviations.dtype)
    # deviations · 0: a NaN deviation (a group of one, traced ids) stays NaN
    return jnp.where(zero, deviations * 0, deviations / jnp.where(zero, one, denominator)).astype(
        deviations.dtype
    )


def _batch_std(rewards: jax.Array, ddof: int) -> jax.Array:
    """The standard deviation of every reward of the batch about the batch mean."""
    shifted = rewards - rewards.reshape(-1)[0]  # exact zeros for an all-equal batch
    centered = shifted - jnp.mean(shifted)
    largest = jnp.max(jnp.abs(centered))
    squares = jnp.sum(jnp.square(_max_scaled(centered, largest)))
    return largest * jnp.sqrt(squares / (rewards.size - ddof))


@functools.partial(jax.jit, static_argnames=("baseline", "scale", "ddof"))
def _grouped_advantages(
    rewards: jax.Array, epsilon: jax.Array, *, baseline: str, scale: str, ddof: int
) -> jax.Array:
    size = rewards.shape[-1]
    # shifted by a member of the group: an all-equal group is exactly zero from here on
    shifted = rewards - rewards[..., :1]
    centered = shifted - jnp.mean(shifted, axis=-1, keepdims=True)
    if baseline == "mean":
        deviations = centered
    elif baseline == "leave_one_out":
        deviations = centered * (size / (size - 1))
    else:
        deviations = rewards
    if scale == "none":
        return jax.lax.stop_gradient(deviations)
    if scale == "group_std":
        largest = jnp.max(jnp.abs(centered), axis=-1, keepdims=True)
        squares = jnp.sum(jnp.square(_max_scaled(centered, largest)), axis=-1, keepdims=True)
        sigma = largest * jnp.sqrt(squares / (size - ddof))
    else:
        sigma = _batch_std(rewards, ddof)
    return jax.lax.stop_gradient(_divided(deviations, sigma + epsilon))


@functools.partial(jax.jit, static_argnames=("baseline", "scale", "ddof", "num_groups"))
def _flat_advantages(
    rewards: jax.Array,
    group_ids: jax.Array,
    epsilon: jax.Array,
    *,
    baseline: str,
    scale: str,
    ddof: int,
    num_groups: int,
) -> jax.Array:
    # Three scatters: each group's largest and smallest reward, its count and sum, its
    # squares. The first is what the exact zeros of an all-equal group cost (the
    # timings: benchmarks/README.md, estimators.py).
    extremes = jax.ops.segment_max(
        jnp.stack([rewards, -rewards], axis=-1), group_ids, num_segments=num_groups
    )
    largest, spread = extremes[:, 0], extremes[:, 0] + extremes[:, 1]  # max, max − min
    shifted = rewards - largest[group_ids]  # exact zeros for an all-equal group
    counts, sums = jax.ops.segment_sum(
        jnp.stack([jnp.ones_like(rewards), shifted], axis=-1), group_ids, num_segments=num_groups
    ).T
    size = counts[group_ids]
    centered = shifted - (sums / jnp.maximum(counts, 1.0))[group_ids]
    nan = jnp.array(jnp.nan, rewards.dtype)
    if baseline == "mean":
        deviations = centered
    elif baseline == "leave_one_out":  # a group of one has no others: NaN (traced ids)
        deviations = jnp.where(size > 1, centered * size / jnp.maximum(size - 1, 1.0), nan)
    else:
        deviations = rewards
    if scale == "none":
        return jax.lax.stop_gradient(deviations)
    if scale == "group_std":
        # scaled by the range, which bounds every |deviation|: no square overflows
        spread = spread[group_ids]
        squares = jax.ops.segment_sum(
            jnp.square(_max_scaled(centered, spread)), group_ids, num_segments=num_groups
        )[group_ids]
        divisor = size - ddof
        sigma = jnp.where(divisor > 0, spread * jnp.sqrt(squares / jnp.maximum(divisor, 1.0)), nan)
    else:
        sigma = _batch_std(rewards, ddof)
    return jax.lax.stop_gradient(_divided(deviations, sigma + epsilon))


# ----------------------------------------------------------------------- sequence losses


def _sequence_arrays(
    fn: str, log_probs: ArrayLike, others: tuple[tuple[str, ArrayLike], ...], mask: ArrayLike | None
) -> tuple[jax.Array, list[jax.Array], jax.Array]:
    """log_probs ``[*batch, L]``, the arrays of its shape, and the mask, in one float dtype."""
    log_probs = checks.float_array(log_probs, fn, "log_probs", min_rank=1, layout=_SEQUENCES)
    arrays = []
    for name, array in others:
        array = checks.float_array(array, fn, name)
        checks.same_shape(array, log_probs, fn, name, "log_probs", layout=_SEQUENCES)
        arrays.append(array)
    mask = checks.optional_mask(mask, log_probs, fn, like_arg="log_probs")
    dtype = jnp.result_type(log_probs, *arrays)
    return log_probs.astype(dtype), [x.astype(dtype) for x in arrays], mask


def _advantages(
    fn: str, advantages: ArrayLike, log_probs: jax.Array, *, per_token: bool = True
) -> jax.Array:
    """One advantage per sequence ``[*batch]`` or (when allowed) per token ``[*batch, L]``."""
    advantages = checks.float_array(advantages, fn, "advantages")
    batch = log_probs.shape[:-1]
    if advantages.shape == batch or (per_token and advantages.shape == log_probs.shape):
        return advantages.astype(log_probs.dtype)
    allowed = f"one per sequence [*batch] = {batch}"
    if per_token:
        allowed += f" or per token {_SEQUENCES} = {log_probs.shape}"
    raise checks.error(fn, "advantages", f"must be {allowed}, got {advantages.shape}")


def _aggregation_options(fn: str, aggregation: str, max_length: int | None) -> int | None:
    checks.one_of(aggregation, SEQUENCE_AGGREGATIONS, fn, "aggregation")
    if max_length is None:
        return None
    if aggregation != "constant":
        raise checks.error(
            fn,
            "max_length",
            f"is read only with aggregation='constant', got aggregation={aggregation!r}",
        )
    return checks.positive_int(max_length, fn, "max_length")


def _aggregate(sums: jax.Array, counts: jax.Array, aggregation: str, max_length: int) -> jax.Array:
    """The scalar of per-sequence token sums Σₜ mₜℓₜ and valid-token counts Σₜ mₜ."""
    num_sequences = sums.size
    if aggregation == "sequence_mean":
        return jnp.sum(sums / jnp.maximum(counts, 1.0)) / num_sequences
    if aggregation == "sequence_sum":
        return jnp.sum(sums) / num_sequences
    if aggregation == "token_mean":
        return jnp.sum(sums) / jnp.maximum(jnp.sum(counts), 1.0)
    return jnp.sum(sums) / (num_sequences * max_length)


def _aggregate_tokens(
    terms: jax.Array, mask: jax.Array, aggregation: str, max_length: int
) -> jax.Array:
    sums = jnp.sum(jnp.where(mask, terms, jnp.zeros((), terms.dtype)), axis=-1)
    counts = jnp.sum(mask, axis=-1).astype(terms.dtype)
    return _aggregate(sums, counts, aggregation, max_length)


@functools.partial(jax.jit, static_argnames=("aggregation", "max_length"))
def _aggregated(
    terms: jax.Array, mask: jax.Array, *, aggregation: str, max_length: int
) -> jax.Array:
    return _aggregate_tokens(terms, mask, aggregation, max_length)


def aggregate_tokens(
    terms: ArrayLike,
    *,
    mask: ArrayLike | None,
    aggregation: str,
    max_length: int | None = None,
) -> jax.Array:
    """Per-token terms ℓᵢₜ of completions reduced to a scalar by a sequence aggregation.

    The reduction of :func:`sequence_policy_gradient_loss` and
    :func:`clipped_sequence_loss` (see there for the four rules), for the other token
    terms of a loss: a KL penalty ``β · aggregate_tokens(kl_estimate(…), …)`` with the
    policy loss's aggregation is the per-token ``ℓ + β·kl`` of GRPO implementations
    aggregated once, since every rule is linear in ℓ. Gradients flow through `terms`.

    Args:
      terms: ``[*batch, L]`` floats.
      mask: ``[*batch, L]`` booleans, the valid tokens; None means all.
      aggregation: one of :data:`SEQUENCE_AGGREGATIONS`.
      max_length: the constant of ``aggregation="constant"`` (default L).

    Returns:
      A scalar.
    """
    fn = "aggregate_tokens"
    max_length = _aggregation_options(fn, aggregation, max_length)
    terms = checks.float_array(terms, fn, "terms", min_rank=1, layout=_SEQUENCES)
    mask = checks.optional_mask(mask, terms, fn, like_arg="terms")
    return _aggregated(
        terms, mask, aggregation=aggregation, max_length=max_length or terms.shape[-1]
    )


def _per_token(advantages: jax.Array, log_probs: jax.Array) -> jax.Array:
    advantages = jax.lax.stop_gradient(advantages)
    return advantages if advantages.ndim == log_probs.ndim else advantages[..., None]


@functools.partial(jax.jit, static_argnames=("aggregation", "max_length"))
def _policy_gradient_loss(
    log_probs: jax.Array,
    advantages: jax.Array,
    mask: jax.Array,
    *,
    aggregation: str,
    max_length: int,
) -> jax.Array:
    terms = -log_probs * _per_token(advantages, log_probs)
    return _aggregate_tokens(terms, mask, aggregation, max_length)


def sequence_policy_gradient_loss(
    log_probs: ArrayLike,
    advantages: ArrayLike,
    *,
    mask: ArrayLike | None,
    aggregation: str,
    max_length: int | None = None,
) -> jax.Array:
    """The policy-gradient loss of sampled completions, L = −agg(mᵢₜ · log π(yᵢₜ) · Âᵢ).

    Âᵢ (under stop_gradient) weighs every token of completion i, or Âᵢₜ each token. With
    N completions, nᵢ = Σₜ mᵢₜ valid tokens and ℓᵢₜ = −log π(yᵢₜ)·Âᵢ, `aggregation` is:

    - ``"sequence_mean"`` (GRPO, Shao et al. 2024): (1/N) Σᵢ (1/nᵢ) Σₜ mᵢₜℓᵢₜ, a
      completion with no valid token contributing 0. Each completion weighs the same
      whatever its length, so a long wrong answer is penalised less per token (the length
      bias Liu et al. 2025 point out).
    - ``"constant"`` (Dr. GRPO, Liu et al. 2025): Σᵢₜ mᵢₜℓᵢₜ / (N · `max_length`), the
      token sum over a constant (`max_length` defaults to L, the padded length).
    - ``"token_mean"`` (DAPO, Yu et al. 2025): Σᵢₜ mᵢₜℓᵢₜ / Σᵢ nᵢ over the batch's valid
      tokens (0 when there is none).
    - ``"sequence_sum"``: (1/N) Σᵢ Σₜ mᵢₜℓᵢₜ, REINFORCE on whole sequences: −∇L is the
      mean of Âᵢ ∇log π(yᵢ) over the completions.

    Args:
      log_probs: ``[*batch, L]`` floats, log π(yᵢₜ | prompt, yᵢ<ₜ) of the sampled tokens.
      advantages: ``[*batch]`` floats (one per completion) or ``[*batch, L]``.
      mask: ``[*batch, L]`` booleans, the valid tokens; None means all (stated: padding
        changes the loss).
      aggregation: one of :data:`SEQUENCE_AGGREGATIONS`.
      max_length: static Python int ≥ 1, the constant of ``"constant"`` (default L);
        refused with the other aggregations.

    Returns:
      L, a scalar to minimise.
    """
    fn = "sequence_policy_gradient_loss"
    max_length = _aggregation_options(fn, aggregation, max_length)
    log_probs, _, mask = _sequence_arrays(fn, log_probs, (), mask)
    advantages = _advantages(fn, advantages, log_probs)
    return _policy_gradient_loss(
        log_probs,
        advantages,
        mask,
        aggregation=aggregation,
        max_length=max_length or log_probs.shape[-1],
    )


def _clipped_objective(
    ratio: jax.Array,
    advantages: jax.Array,
    low: jax.Array,
    high: jax.Array,
    dual_clip: jax.Array | None,
) -> jax.Array:
    """min(r·A, clip(r, 1 − ε_low, 1 + ε_high)·A), and max(that, c·A) where A < 0."""
    objective = jnp.minimum(ratio * advantages, jnp.clip(ratio, 1.0 - low, 1.0 + high) * advantages)
    if dual_clip is None:
        return objective
    return jnp.where(advantages < 0, jnp.maximum(objective, dual_clip * advantages), objective)


@functools.partial(jax.jit, static_argnames=("aggregation", "max_length", "ratio"))
def _clipped_loss(
    log_probs: jax.Array,
    old_log_probs: jax.Array,
    advantages: jax.Array,
    mask: jax.Array,
    low: jax.Array,
    high: jax.Array,
    dual_clip: jax.Array | None,
    *,
    aggregation: str,
    max_length: int,
    ratio: str,
) -> jax.Array:
    log_ratio = log_probs - jax.lax.stop_gradient(old_log_probs)
    if ratio == "token":
        objective = _clipped_objective(
            jnp.exp(log_ratio), _per_token(advantages, log_probs), low, high, dual_clip
        )
        return _aggregate_tokens(-objective, mask, aggregation, max_length)
    zero = jnp.zeros((), log_ratio.dtype)
    counts = jnp.sum(mask, axis=-1).astype(log_ratio.dtype)
    mean_log_ratio = jnp.sum(jnp.where(mask, log_ratio, zero), axis=-1) / jnp.maximum(counts, 1.0)
    objective = _clipped_objective(
        jnp.exp(mean_log_ratio), jax.lax.stop_gradient(advantages), low, high, dual_clip
    )
    # the sequence's term on each of its valid tokens, then the same aggregation
    return _aggregate(-objective * counts, counts, aggregation, max_length)


def clipped_sequence_loss(
    log_probs: ArrayLike,
    old_log_probs: ArrayLike,
    advantages: ArrayLike,
    *,
    mask: ArrayLike | None,
    aggregation: str,
    epsilon_low: ArrayLike,
    epsilon_high: ArrayLike | None = None,
    dual_clip: ArrayLike | None = None,
    ratio: str = "token",
    max_length: int | None = None,
) -> jax.Array:
    """PPO's clipped surrogate on completions, per token or per sequence, aggregated.

    ``ratio="token"`` (GRPO, DAPO): rᵢₜ = π(yᵢₜ)/π_old(yᵢₜ) and the token term
    ℓᵢₜ = −min(rᵢₜÂ, clip(rᵢₜ, 1 − ε_low, 1 + ε_high)Â) (Schulman et al. 2017, eq. 7;
    the asymmetric "clip-higher" range of DAPO, Yu et al. 2025, with ε_high > ε_low),
    aggregated over the valid tokens as `aggregation` says (see
    :func:`sequence_policy_gradient_loss`).

    ``ratio="sequence"`` (GSPO, Zheng et al. 2025): one ratio per completion,
    sᵢ = exp((1/nᵢ) Σₜ mᵢₜ(log π(yᵢₜ) − log π_old(yᵢₜ))), the geometric mean of its token
    ratios, and one term ℓᵢ = −min(sᵢÂᵢ, clip(sᵢ, 1 − ε_low, 1 + ε_high)Âᵢ) per
    completion, standing for each of its nᵢ valid tokens in the aggregation:
    ``"sequence_mean"`` gives GSPO's (1/N) Σᵢ ℓᵢ, ``"token_mean"`` Σᵢ nᵢℓᵢ / Σᵢ nᵢ. (So it
    equals verl's token-level GSPO, whose per-token ratio has sᵢ's value and the
    gradient sᵢ∇log π(yᵢₜ), with the same ``loss_agg_mode``.) Its advantages are one per
    completion.

    Dual clip (Ye et al. 2020), c = `dual_clip` > 1: where Â < 0 the objective is
    max(min(rÂ, clip(r)Â), c·Â), bounding the loss of a ratio far above 1.

    Â and log π_old are under stop_gradient.

    Args:
      log_probs: ``[*batch, L]`` floats, log π(yᵢₜ) under the current parameters.
      old_log_probs: ``[*batch, L]`` floats, log π_old(yᵢₜ) of the sampling policy.
      advantages: ``[*batch]`` floats (or ``[*batch, L]`` with ``ratio="token"``).
      mask: ``[*batch, L]`` booleans, the valid tokens; None means all.
      aggregation: one of :data:`SEQUENCE_AGGREGATIONS`.
      epsilon_low: ε_low in (0, 1), the lower clip 1 − ε_low (may be traced).
      epsilon_high: ε_high > 0, the upper clip 1 + ε_high; None means ε_low.
      dual_clip: None (off) or c > 1.
      ratio: ``"token"`` or ``"sequence"``.
      max_length: the constant of ``aggregation="constant"`` (default L).

    Returns:
      L, a scalar to minimise.
    """
    fn = "clipped_sequence_loss"
    max_length = _aggregation_options(fn, aggregation, max_length)
    checks.one_of(ratio, RATIO_KINDS, fn, "ratio")
    log_probs, (old_log_probs,), mask = _sequence_arrays(
        fn, log_probs, (("old_log_probs", old_log_probs),), mask
    )
    advantages = _advantages(fn, advantages, log_probs, per_token=ratio == "token")
    dtype = log_probs.dtype
    low = checks.scalar_between(epsilon_low, 0.0, 1.0, fn, "epsilon_low", dtype)
    high = (
        low
        if epsilon_high is None
        else checks.scalar_above(epsilon_high, 0.0, fn, "epsilon_high", dtype)
    )
    c = None if dual_clip is None else checks.scalar_above(dual_clip, 1.0, fn, "dual_clip", dtype)
    return _clipped_loss(
        log_probs,
        old_log_probs,
        advantages,
        mask,
        low,
        high,
        c,
        aggregation=aggregation,
        max_length=max_length or log_probs.shape[-1],
        ratio=ratio,
    )


# --------------------------------------------------------------------------- KL penalties


@functools.partial(jax.jit, static_argnames="estimator")
def _kl_estimate(log_probs: jax.Array, ref_log_probs: jax.Array, *, estimator: str) -> jax.Array:
    log_ratio = log_probs - jax.lax.stop_gradient(ref_log_probs)  # log π/π_ref
    if estimator == "k1":
        return log_ratio
    if estimator == "k2":
        return 0.5 * jnp.square(log_ratio)
    return jnp.expm1(-log_ratio) + log_ratio  # (ρ − 1) − log ρ, ρ = π_ref/π, exact near 1


def kl_estimate(log_probs: ArrayLike, ref_log_probs: ArrayLike, *, estimator: str) -> jax.Array:
    """Per-token estimates of KL(π‖π_ref) from tokens y sampled from π (Schulman 2020).

    With log ρ = log π_ref(y) − log π(y):

    - ``"k1"``: −log ρ = log π(y) − log π_ref(y). Unbiased for KL(π‖π_ref), of any sign.
      As a loss its gradient is ∇log π(y), whose expectation is 0: it penalises nothing.
    - ``"k2"``: ½(log ρ)². Biased (≥ 0); as a loss E[∇k2] = E[(log π − log π_ref)∇log π]
      = ∇KL(π‖π_ref), the gradient of the KL it is named for.
    - ``"k3"``: (ρ − 1) − log ρ (GRPO's penalty; Shao et al. 2024). Unbiased for
      KL(π‖π_ref) and ≥ 0; as a loss ∇k3 = (1 − ρ)∇log π(y), whose expectation is
      −Σ_y π_ref(y)∇log π(y) = ∇KL(π_ref‖π): the gradient of the reverse KL.

    The gradients are taken through log π at fixed samples (the loss of an autodiff
    framework); `ref_log_probs` are under stop_gradient. Mask and aggregate the result
    like the token terms of a loss (e.g. :func:`~pgjax.estimators.losses.masked_mean`).

    Args:
      log_probs: float array (e.g. ``[*batch, L]``), log π(y) of the sampled tokens.
      ref_log_probs: the same shape, log π_ref(y).
      estimator: one of :data:`KL_ESTIMATORS`.

    Returns:
      The estimates, shaped like `log_probs`.
    """
    fn = "kl_estimate"
    checks.one_of(estimator, KL_ESTIMATORS, fn, "estimator")
    log_probs = checks.float_array(log_probs, fn, "log_probs")
    ref_log_probs = checks.float_array(ref_log_probs, fn, "ref_log_probs")
    checks.same_shape(ref_log_probs, log_probs, fn, "ref_log_probs", "log_probs")
    dtype = jnp.result_type(log_probs, ref_log_probs)
    return _kl_estimate(log_probs.astype(dtype), ref_log_probs.astype(dtype), estimator=estimator)


@jax.jit
def _categorical_kl(logits: jax.Array, ref_logits: jax.Array) -> jax.Array:
    log_pi = jax.nn.log_softmax(logits, axis=-1)
    log_ref = jax.nn.log_softmax(jax.lax.stop_gradient(ref_logits), axis=-1)
    return jnp.sum(jnp.exp(log_pi) * (log_pi - log_ref), axis=-1)


def categorical_kl(logits: ArrayLike, ref_logits: ArrayLike) -> jax.Array:
    """The exact KL(π‖π_ref) = Σ_v π(v)(log π(v) − log π_ref(v)) of two softmax policies.

    π = softmax(`logits`) and π_ref = softmax(`ref_logits`) over the last (vocabulary)
    axis, as ``rlax.categorical_kl_divergence(logits, ref_logits)``; the log-softmaxes
    keep it finite for logits of ±1e4. `ref_logits` are under stop_gradient, so its
    gradient is ∇KL(π‖π_ref) in π's logits alone.

    Args:
      logits: ``[*batch, V]`` floats.
      ref_logits: ``[*batch, V]`` floats.

    Returns:
      KL, ``[*batch]`` (≥ 0).
    """
    fn = "categorical_kl"
    logits = checks.float_array(logits, fn, "logits", min_rank=1, layout="[*batch, V]")
    ref_logits = checks.float_array(ref_logits, fn, "ref_logits")
    checks.same_shape(ref_logits, logits, fn, "ref_logits", "logits", layout="[*batch, V]")
    dtype = jnp.result_type(logits, ref_logits)
    return _categorical_kl(logits.astype(dtype), ref_logits.astype(dtype))
