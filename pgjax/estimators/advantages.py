"""Advantage estimators, baselines and advantage normalization.

Same time-major ``[T, *batch]`` contract and termination/truncation semantics as
:mod:`pgjax.estimators.returns`. Advantages are Âₜ = (a target) − V(sₜ): by default
(``differentiate_targets=False``) the target carries no gradient and Âₜ's gradient is
exactly −∇V(sₜ), as for the TD error δₜ. Policy losses stop the gradient of
their weights themselves, so an advantage never trains the critic through the actor.

References: Schulman et al. (2016), "High-Dimensional Continuous Control Using
Generalized Advantage Estimation"; Sutton & Barto (2018), 7.1 and 13.4 (baselines);
Greensmith, Bartlett & Baxter (2004), "Variance Reduction Techniques for Gradient
Estimates in Reinforcement Learning" (the variance-optimal constant baseline).

**Fitted baselines and cross-fitting.** A baseline fitted on the batch it is applied to
depends on each sample's own score, so E[∇log p(xᵢ)·b̂] ≠ 0 and the estimate is biased
by O(1/n) (of either sign). The ``leave_one_out_*`` variants fit, for each sample i (an
episode, or a batch column of a rollout), the same constant from the other samples
only, b̂₋ᵢ; then b̂₋ᵢ is independent of sample i and E[∇log p(xᵢ)·b̂₋ᵢ] =
E[∇log p(xᵢ)]·E[b̂₋ᵢ] = 0 — the estimate is exactly unbiased, at the cost of n
constants instead of one (closed forms here: each sum taken over the samples but i), and
of some variance at small n (b̂₋ᵢ is fitted on n − 1 samples, and no longer cancels part
of sample i's own noise as the batch fit does).
This is cross-fitting in the sense of Chernozhukov et al. (2018), "Double/debiased
machine learning", with n folds; for policy gradients see the leave-one-out baseline
of Kool, van Hoof & Welling (2019), "Buy 4 REINFORCE samples, get a baseline for free!".
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from pgjax._typing import PyTree
from pgjax.estimators import checks
from pgjax.estimators._core import episodes, mean_over_valid, require, scan_over_time
from pgjax.estimators.returns import n_step_returns

__all__ = [
    "gae",
    "leave_one_out_mean_baseline",
    "leave_one_out_optimal_baseline",
    "leave_one_out_reward_to_go_optimal_baseline",
    "mean_baseline",
    "n_step_advantages",
    "normalize_advantages",
    "optimal_baseline",
    "reward_to_go_optimal_baseline",
]


@jax.custom_jvp
def _gradient_only_through_values(advantages: jax.Array, values: jax.Array) -> jax.Array:
    """Âₜ as it is, differentiated as if it were (stopped target) − V(sₜ).

    A custom JVP rather than ``sg(Â) + (sg(V) − V)``: the same derivative without an
    extra elementwise pass over the batch at run time.
    """
    return advantages


@_gradient_only_through_values.defjvp
def _gradient_only_through_values_jvp(
    primals: tuple[jax.Array, jax.Array], tangents: tuple[jax.Array, jax.Array]
) -> tuple[jax.Array, jax.Array]:
    advantages, _ = primals
    _, values_dot = tangents
    return advantages, -values_dot


def _minus_values(target_minus_values: jax.Array, values: jax.Array, stop: bool) -> jax.Array:
    """Âₜ unchanged in value, with gradient −∇V(sₜ) only when the target is stopped."""
    return (
        _gradient_only_through_values(target_minus_values, values) if stop else target_minus_values
    )


def _gae_step(a_next, r, v, next_v, term, trunc, gamma, lam):
    zero = jnp.zeros((), r.dtype)
    delta = r + jnp.where(term, zero, gamma) * next_v - v
    return delta + jnp.where(term | trunc, zero, gamma * lam) * a_next


def gae(
    rewards: ArrayLike,
    values: ArrayLike,
    next_values: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    lambda_: ArrayLike,
    differentiate_targets: bool = False,
) -> jax.Array:
    """Generalized advantage estimation, GAE(γ, λ).

    δₜ = rₜ + γₜ(1 − terminatedₜ)·V(sₜ₊₁) − V(sₜ) and
    Âₜ = δₜ + γₜλₜ(1 − doneₜ)·Âₜ₊₁ with doneₜ = terminatedₜ ∨ truncatedₜ and Â_T = 0.

    A truncated step keeps its bootstrap γV(sₜ₊₁) inside δₜ but passes no credit back
    from the next episode. λ = 0 gives δₜ; λ = 1 gives Gₜ − V(sₜ) with the bootstrapped
    Monte-Carlo return.

    Args:
      rewards, values, next_values: ``[T, *batch]`` floats (rₜ, V(sₜ), V(sₜ₊₁) of the
        true successor — gymnax's ``final_observation`` after an auto-reset).
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged (``truncated=None``: no time limits).
      gamma, lambda_: scalars or ``[T, *batch]`` in [0, 1].
      differentiate_targets: let gradients flow through the targets (rewards and
        bootstrapped next values) as well; by default they flow only through −V(sₜ).

    Returns:
      Â, ``[T, *batch]``.
    """
    fn = "gae"
    ep, (values, next_values) = episodes(
        fn, rewards, terminated, truncated, gamma, ("values", values), ("next_values", next_values)
    )
    require(values, fn, "values")
    require(next_values, fn, "next_values")
    lambda_ = checks.unit_interval(lambda_, ep.rewards, fn, "lambda_")
    advantages = scan_over_time(
        _gae_step,
        jnp.zeros(ep.rewards.shape[1:], ep.rewards.dtype),
        reverse=True,
        r=ep.rewards,
        v=values,
        next_v=next_values,
        term=ep.terminated,
        trunc=ep.truncated,
        gamma=ep.gamma,
        lam=lambda_,
    )
    return _minus_values(advantages, values, not differentiate_targets)


def n_step_advantages(
    rewards: ArrayLike,
    values: ArrayLike,
    next_values: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    n: int,
    differentiate_targets: bool = False,
) -> jax.Array:
    """n-step advantages Â⁽ⁿ⁾ₜ = G⁽ⁿ⁾ₜ − V(sₜ) (see :func:`n_step_returns`).

    n = 1 is the TD error δₜ; n ≥ T is the Monte-Carlo advantage Gₜ − V(sₜ); in between,
    the weight of the k-step actor-critic of the UCLA course notes, Week 5 "Policy
    Optimization I: Policy Gradient and Actor-Critic" ("Actors at Different Time-Scales").

    Args:
      rewards, values, next_values: ``[T, *batch]`` floats (rₜ, V(sₜ), V(sₜ₊₁)).
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged (``truncated=None``: no time limits).
      gamma: scalar or ``[T, *batch]`` in [0, 1].
      n: static Python int ≥ 1.
      differentiate_targets: let gradients flow through the n-step targets as well; by
        default they flow only through −V(sₜ).

    Returns:
      Â⁽ⁿ⁾, ``[T, *batch]``.
    """
    fn = "n_step_advantages"
    checks.positive_int(n, fn, "n")
    ep, (values, next_values) = episodes(
        fn, rewards, terminated, truncated, gamma, ("values", values), ("next_values", next_values)
    )
    require(values, fn, "values")
    returns = n_step_returns(
        ep.rewards,
        next_values,
        terminated=ep.terminated,
        truncated=ep.truncated,
        gamma=ep.gamma,
        n=n,
        differentiate_targets=differentiate_targets,
    )
    return _minus_values(returns - values, values, not differentiate_targets)


def mean_baseline(returns: ArrayLike, *, mask: ArrayLike | None = None) -> jax.Array:
    """The mean-return baseline b = Σ mᵢGᵢ / Σ mᵢ over the valid entries (a scalar).

    Args:
      returns: float array of any shape (e.g. ``[T, *batch]`` returns-to-go).
      mask: optional boolean array of the same shape; False entries are ignored. With
        no valid entry the baseline is 0.

    Returns:
      b, a scalar of `returns`' dtype.
    """
    fn = "mean_baseline"
    returns = checks.float_array(returns, fn, "returns")
    mask = checks.optional_mask(mask, returns, fn, like_arg="returns")
    return mean_over_valid(returns, mask)


def _sums_without_each(x: jax.Array, num_axes: int) -> jax.Array:
    """Σ_{j≠i} xⱼ for every index i of `x`'s first `num_axes` axes (the samples).

    Exclusive prefix plus suffix sums: O(n), and free of cancellation, which the total
    minus xᵢ is not (it loses every digit of a small remainder when one sample holds
    nearly all of the sum). With no sample axis there is no other sample: zeros.
    """
    flat = x.reshape((-1, *x.shape[num_axes:]))
    zero = jnp.zeros_like(flat[:1])
    before = jnp.concatenate([zero, jnp.cumsum(flat, axis=0)[:-1]], axis=0)
    after = jnp.concatenate([jnp.cumsum(flat[::-1], axis=0)[::-1][1:], zero], axis=0)
    others = before + after
    return others.reshape(x.shape) if num_axes else jnp.zeros_like(x)


def _ratio(num: jax.Array, den: jax.Array) -> jax.Array:
    """num / den, and 0 where den is 0 (no information: every b gives the same variance)."""
    positive = den > 0
    return jnp.where(positive, num / jnp.where(positive, den, 1.0), 0.0).astype(num.dtype)


def leave_one_out_mean_baseline(returns: ArrayLike, *, mask: ArrayLike | None = None) -> jax.Array:
    """The mean-return baseline of every batch column, fitted on the *other* columns.

    b₋ᵢ = Σₜ Σ_{j≠i} mₜⱼ Gₜⱼ / Σₜ Σ_{j≠i} mₜⱼ for each column i of ``[T, *batch]``
    (each column an episode, or one environment's stream of episodes): the
    cross-fitted :func:`mean_baseline`. A column's steps share one constant fitted
    without them, so γᵗ ∇log π(aₜ|sₜ)(Gₜ − b₋ᵢ) is unbiased, while the batch mean is
    biased by O(1/n) through the column's own returns (see the module docstring; Kool
    et al. 2019). 0 for a column when no other column has a valid step.

    Args:
      returns: ``[T, *batch]`` floats (e.g. returns-to-go Gₜ).
      mask: optional ``[T, *batch]`` booleans, True at valid steps.

    Returns:
      b₋ᵢ, ``[*batch]`` (broadcast it against ``[T, *batch]`` as ``b[None]``).
    """
    fn = "leave_one_out_mean_baseline"
    returns = checks.float_array(returns, fn, "returns", min_rank=1)
    mask = checks.optional_mask(mask, returns, fn, like_arg="returns")
    return _leave_one_out_mean(returns, mask)


@jax.jit  # as each function's computation below: an eager call compiles one program
def _leave_one_out_mean(returns: jax.Array, mask: jax.Array) -> jax.Array:
    totals = jnp.sum(jnp.where(mask, returns, jnp.zeros((), returns.dtype)), axis=0)
    counts = jnp.sum(mask.astype(returns.dtype), axis=0)
    batch_axes = returns.ndim - 1
    return _ratio(_sums_without_each(totals, batch_axes), _sums_without_each(counts, batch_axes))


def _checked_optimal_baseline_inputs(
    fn: str, scores: PyTree, returns: ArrayLike, mask: ArrayLike | None
) -> tuple[list[jax.Array], jax.tree_util.PyTreeDef, jax.Array, jax.Array]:
    """The checked score leaves, their treedef, the returns and the mask."""
    returns = checks.float_array(returns, fn, "returns")
    mask = checks.optional_mask(mask, returns, fn, like_arg="returns")
    sample_shape = returns.shape
    leaves, treedef = jax.tree_util.tree_flatten(scores)
    if not leaves:
        raise checks.error(fn, "scores", "is empty")
    checked = []
    for leaf in leaves:
        leaf = checks.float_array(leaf, fn, "scores")
        if leaf.shape[: len(sample_shape)] != sample_shape:
            raise checks.error(
                fn,
                "scores",
                f"every leaf must start with the sample shape of "
                f"`returns` {sample_shape}, got a leaf of shape {leaf.shape}",
            )
        checked.append(leaf)
    return checked, treedef, returns, mask


@functools.partial(jax.jit, static_argnames=("per_component", "leave_one_out"))
def _fitted_optimal_baseline(
    leaves: list[jax.Array],
    returns: jax.Array,
    mask: jax.Array,
    per_component: bool,
    leave_one_out: bool,
) -> list[jax.Array]:
    """b* (or b*₋ᵢ) from the per-sample terms of its numerator and denominator.

    Scalar b*: one term each, ``[*sample]``: mᵢ‖gᵢ‖²Gᵢ and mᵢ‖gᵢ‖². Per component: one
    term per leaf of the scores, ``[*sample, *param_shape]``: mᵢgᵢₖ²Gᵢ and mᵢgᵢₖ².
    """
    sample_shape = returns.shape
    dtype = jnp.result_type(returns, *leaves)
    weight = jnp.where(mask, 1.0, 0.0).astype(dtype)
    returns = returns.astype(dtype)

    def expand(x, leaf):
        return x.reshape(sample_shape + (1,) * (leaf.ndim - len(sample_shape)))

    squares = [jnp.square(leaf.astype(dtype)) for leaf in leaves]
    if per_component:
        numerators = [sq * expand(weight * returns, sq) for sq in squares]
        denominators = [sq * expand(weight, sq) for sq in squares]
    else:
        norms = sum(jnp.sum(sq.reshape(sample_shape + (-1,)), axis=-1) for sq in squares)
        numerators, denominators = [weight * norms * returns], [weight * norms]
    sample_axes = len(sample_shape)
    if leave_one_out:
        return [
            _ratio(_sums_without_each(num, sample_axes), _sums_without_each(den, sample_axes))
            for num, den in zip(numerators, denominators, strict=True)
        ]
    axes = tuple(range(sample_axes))
    return [
        _ratio(jnp.sum(num, axis=axes), jnp.sum(den, axis=axes))
        for num, den in zip(numerators, denominators, strict=True)
    ]


def optimal_baseline(
    scores: PyTree,
    returns: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    per_component: bool = False,
) -> PyTree:
    """The variance-minimizing constant baseline for ĝ = ∇log p(x)·(G − b).

    b* = E[‖g‖² G] / E[‖g‖²] with g = ∇θ log p(x) the per-sample score (Greensmith et
    al. 2004; Peters & Schaal 2008); per component, b*ₖ = E[gₖ² G] / E[gₖ²] minimizes
    each component's variance separately. Expectations are sample means over the valid
    samples. Where the denominator is 0 (every score is zero) any b gives the same
    variance and 0 is returned.

    This is exact for one score per sample — a bandit draw, or a whole episode with
    g = Σₜ ∇log π(aₜ|sₜ) and G = R(τ). Applied to the steps of episodes (gₜ, Gₜ) it is
    only a heuristic for the reward-to-go estimator, whose steps' terms are correlated;
    :func:`reward_to_go_optimal_baseline` is the exact constant there. Fitted on the
    batch it weighs, it biases the estimate by O(1/n);
    :func:`leave_one_out_optimal_baseline` does not.

    Args:
      scores: per-sample scores, an array or a pytree of arrays, each leaf shaped
        ``[*sample, *param_shape]`` where ``sample`` is `returns`' shape.
      returns: ``[*sample]`` floats, the return each score is multiplied by.
      mask: optional ``[*sample]`` booleans, True at valid samples.
      per_component: return one baseline per parameter (a pytree shaped like one
        sample of `scores`) instead of one scalar.

    Returns:
      b*, a scalar, or with `per_component` a pytree of ``param_shape`` arrays.
    """
    leaves, treedef, returns, mask = _checked_optimal_baseline_inputs(
        "optimal_baseline", scores, returns, mask
    )
    out = _fitted_optimal_baseline(
        leaves, returns, mask, per_component=bool(per_component), leave_one_out=False
    )
    return jax.tree_util.tree_unflatten(treedef, out) if per_component else out[0]


def leave_one_out_optimal_baseline(
    scores: PyTree,
    returns: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    per_component: bool = False,
) -> PyTree:
    """:func:`optimal_baseline` fitted for each sample on the other samples only.

    b*₋ᵢ = Σ_{j≠i} mⱼ‖gⱼ‖²Gⱼ / Σ_{j≠i} mⱼ‖gⱼ‖² (per component: gⱼₖ² in place of ‖gⱼ‖²),
    the cross-fitted variance-minimizing constant (Greensmith et al. 2004 for b*; the
    leave-one-out fit as in Kool et al. 2019). Sample i's estimate gᵢ(Gᵢ − b*₋ᵢ) is
    then exactly unbiased, since b*₋ᵢ is independent of gᵢ and E[gᵢ] = 0; the batch-
    fitted b* is not (an O(1/n) bias). The samples must be independent: one entry per
    episode (g = Σₜ ∇log π(aₜ|sₜ), G = R(τ)), not the steps of one episode. 0 for a
    sample whose others all have zero scores.

    Args:
      scores: per-sample scores, an array or a pytree of arrays, each leaf shaped
        ``[*sample, *param_shape]`` where ``sample`` is `returns`' shape.
      returns: ``[*sample]`` floats.
      mask: optional ``[*sample]`` booleans, True at valid samples (invalid ones are
        left out of every fit; they still get a baseline).
      per_component: one baseline per parameter and sample.

    Returns:
      b*₋ᵢ, ``[*sample]``, or with `per_component` a pytree shaped like `scores`
      (leaves ``[*sample, *param_shape]``).
    """
    leaves, treedef, returns, mask = _checked_optimal_baseline_inputs(
        "leave_one_out_optimal_baseline", scores, returns, mask
    )
    out = _fitted_optimal_baseline(
        leaves, returns, mask, per_component=bool(per_component), leave_one_out=True
    )
    return jax.tree_util.tree_unflatten(treedef, out) if per_component else out[0]


def _checked_reward_to_go_inputs(
    fn: str, scores: PyTree, returns: ArrayLike, mask: ArrayLike | None, weights: ArrayLike | None
) -> tuple[list[jax.Array], jax.Array, jax.Array, jax.Array | None]:
    returns = checks.float_array(returns, fn, "returns", min_rank=1)
    mask = checks.optional_mask(mask, returns, fn, like_arg="returns")
    if weights is not None:
        weights = checks.float_array(weights, fn, "weights")
        checks.same_shape(weights, returns, fn, "weights", "returns")
    leaves = jax.tree_util.tree_leaves(scores)
    if not leaves:
        raise checks.error(fn, "scores", "is empty")
    checked = []
    for leaf in leaves:
        leaf = checks.float_array(leaf, fn, "scores")
        if leaf.shape[: returns.ndim] != returns.shape:
            raise checks.error(
                fn,
                "scores",
                f"every leaf must be per step, starting with the shape of "
                f"`returns` {returns.shape} ([T, *batch]), got a leaf of shape {leaf.shape}",
            )
        checked.append(leaf)
    return checked, returns, mask, weights


@functools.partial(jax.jit, static_argnames="leave_one_out")
def _reward_to_go_baseline(
    leaves: list[jax.Array],
    returns: jax.Array,
    mask: jax.Array,
    weights: jax.Array | None,
    leave_one_out: bool,
) -> jax.Array:
    """b from uᵢᵀvᵢ and ‖vᵢ‖² per batch column, with uᵢ = Σₜ wₜGₜψₜ and vᵢ = Σₜ wₜψₜ over
    the column's valid steps: summed over the columns, or over the others (b₋ᵢ)."""
    extra = () if weights is None else (weights,)
    dtype = jnp.result_type(returns, *extra, *leaves)
    step_weight = jnp.where(mask, 1.0 if weights is None else weights, 0.0).astype(dtype)
    weighted_returns = step_weight * returns.astype(dtype)
    u_dot_v = jnp.zeros(returns.shape[1:], dtype)
    v_squared = jnp.zeros(returns.shape[1:], dtype)
    for leaf in leaves:
        leaf = leaf.astype(dtype)
        flat = leaf.reshape(returns.shape + (-1,))
        v = jnp.sum(flat * step_weight[..., None], axis=0)  # [*batch, P]
        u = jnp.sum(flat * weighted_returns[..., None], axis=0)
        u_dot_v = u_dot_v + jnp.sum(u * v, axis=-1)
        v_squared = v_squared + jnp.sum(v * v, axis=-1)
    if leave_one_out:
        batch_axes = u_dot_v.ndim
        return _ratio(
            _sums_without_each(u_dot_v, batch_axes), _sums_without_each(v_squared, batch_axes)
        )
    return _ratio(jnp.sum(u_dot_v), jnp.sum(v_squared))


def reward_to_go_optimal_baseline(
    scores: PyTree,
    returns: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    weights: ArrayLike | None = None,
) -> jax.Array:
    """The constant b that minimizes the variance of the reward-to-go estimator.

    Per episode (or batch column) the estimator with a constant baseline is ::

        ĝ(b) = Σₜ wₜ ∇log π(aₜ|sₜ)(Gₜ − b) = u − b v,
        u = Σₜ wₜ Gₜ ∇log π(aₜ|sₜ),   v = Σₜ wₜ ∇log π(aₜ|sₜ),

    with wₜ = γᵗ (:func:`~pgjax.discount_weights`, unbiased for ∇J₁) or 1. By the score
    identity E[∇log π(aₜ|sₜ) | s₀, a₀, …, sₜ] = Σₐ ∇π(a|sₜ) = ∇1 = 0, and wₜ and whether
    step t belongs to the episode are fixed by that history (a time limit too), so
    E[v] = 0: every constant b leaves E[ĝ] = E[u] unchanged, and ::

        tr Cov[ĝ(b)] = E‖u‖² − 2b E[uᵀv] + b² E‖v‖² − ‖E u‖²,

    a parabola in b with its minimum at ::

        b = E[uᵀv] / E[‖v‖²],

    estimated here by Σᵢ uᵢᵀvᵢ / Σᵢ ‖vᵢ‖² over the batch columns (the regression
    coefficient of a control variate v with E[v] = 0; Greensmith, Bartlett & Baxter
    2004 for optimal constant baselines in policy gradients, Owen 2013, *Monte Carlo
    theory, methods and examples*, ch. 8 for control variates). It differs from
    :func:`optimal_baseline` fed per-step (gₜ, Gₜ), E[Σₜ‖gₜ‖²Gₜ] / E[Σₜ‖gₜ‖²], which
    drops the cross terms gₜᵀgₛ between steps, and from the whole-episode b* for R(τ).
    Fitted on the batch it weighs, the estimate is biased by O(1/n);
    :func:`leave_one_out_reward_to_go_optimal_baseline` is not.

    Args:
      scores: per-step scores ∇θ log π(aₜ|sₜ), an array or pytree, each leaf
        ``[T, *batch, *param_shape]``.
      returns: ``[T, *batch]`` returns-to-go Gₜ.
      mask: optional ``[T, *batch]`` booleans, True at valid steps.
      weights: optional ``[T, *batch]`` wₜ (γᵗ); default 1.

    Returns:
      b, a scalar (0 when every v is zero).
    """
    leaves, returns, mask, weights = _checked_reward_to_go_inputs(
        "reward_to_go_optimal_baseline", scores, returns, mask, weights
    )
    return _reward_to_go_baseline(leaves, returns, mask, weights, leave_one_out=False)


def leave_one_out_reward_to_go_optimal_baseline(
    scores: PyTree,
    returns: ArrayLike,
    *,
    mask: ArrayLike | None = None,
    weights: ArrayLike | None = None,
) -> jax.Array:
    """:func:`reward_to_go_optimal_baseline` of each batch column fitted on the others.

    b₋ᵢ = Σ_{j≠i} uⱼᵀvⱼ / Σ_{j≠i} ‖vⱼ‖² with uⱼ = Σₜ wₜGₜ∇log πₜ and vⱼ = Σₜ wₜ∇log πₜ
    summed over column j's valid steps. Column i's estimate Σₜ wₜ∇log πₜ(Gₜ − b₋ᵢ) is
    exactly unbiased (b₋ᵢ is independent of column i and E[vᵢ] = 0), unlike the
    batch-fitted constant's (module docstring; Kool et al. 2019 for leave-one-out
    baselines). Columns must be independent (episodes, or environments' streams).

    Args:
      scores: per-step scores, leaves ``[T, *batch, *param_shape]``.
      returns: ``[T, *batch]`` returns-to-go Gₜ.
      mask: optional ``[T, *batch]`` booleans, True at valid steps.
      weights: optional ``[T, *batch]`` wₜ (γᵗ); default 1.

    Returns:
      b₋ᵢ, ``[*batch]`` (0 for a column when no other column has a nonzero v).
    """
    leaves, returns, mask, weights = _checked_reward_to_go_inputs(
        "leave_one_out_reward_to_go_optimal_baseline", scores, returns, mask, weights
    )
    return _reward_to_go_baseline(leaves, returns, mask, weights, leave_one_out=True)


def normalize_advantages(
    advantages: ArrayLike, *, mask: ArrayLike | None = None, eps: float = 1e-8
) -> jax.Array:
    """(Â − mean) / (std + eps) with mean and std over the valid entries.

    The standard trick of PPO/A2C implementations (not an unbiased estimator: it
    rescales the step). Invalid entries are returned as 0 so padding cannot leak into
    a loss. The std is the population one (divide by the count).

    Args:
      advantages: float array of any shape.
      mask: optional booleans of the same shape, True at valid entries.
      eps: added to the std so a constant batch maps to 0, not NaN.

    Returns:
      An array shaped like `advantages`.
    """
    fn = "normalize_advantages"
    advantages = checks.float_array(advantages, fn, "advantages")
    mask = checks.optional_mask(mask, advantages, fn, like_arg="advantages")
    return _normalized(advantages, mask, eps)


@jax.jit
def _normalized(advantages: jax.Array, mask: jax.Array, eps: ArrayLike) -> jax.Array:
    mean = mean_over_valid(advantages, mask)
    var = mean_over_valid(jnp.square(advantages - mean), mask)
    normalized = (advantages - mean) / (jnp.sqrt(var) + eps)
    return jnp.where(mask, normalized, 0.0).astype(advantages.dtype)
