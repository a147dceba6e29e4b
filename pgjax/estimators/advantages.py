"""Advantage estimators, baselines and advantage normalisation.

Same time-major ``[T, *batch]`` contract and termination/truncation semantics as
:mod:`pgjax.estimators.returns`. Advantages are Âₜ = (a target) − V(sₜ): with
``stop_target_gradients`` (the default) the target carries no gradient and Âₜ's
gradient is exactly −∇V(sₜ), as for the TD error δₜ. Policy losses stop the gradient of
their weights themselves, so an advantage never trains the critic through the actor.

References: Schulman et al. (2016), "High-Dimensional Continuous Control Using
Generalized Advantage Estimation"; Sutton & Barto (2018), 7.1 and 13.4 (baselines);
Greensmith, Bartlett & Baxter (2004), "Variance Reduction Techniques for Gradient
Estimates in Reinforcement Learning" (the variance-optimal constant baseline).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pgjax.estimators import _checks
from pgjax.estimators._core import episodes, mean_over_valid, require, scan_over_time
from pgjax.estimators.returns import n_step_returns

__all__ = [
    "gae",
    "mean_baseline",
    "n_step_advantages",
    "normalize_advantages",
    "optimal_baseline",
]


@jax.custom_jvp
def _gradient_only_through_values(advantages: jax.Array, values: jax.Array) -> jax.Array:
    """Âₜ as it is, differentiated as if it were (stopped target) − V(sₜ).

    A custom JVP rather than ``sg(Â) + (sg(V) − V)``: the same derivative without an
    extra elementwise pass over the batch at run time.
    """
    return advantages


@_gradient_only_through_values.defjvp
def _gradient_only_through_values_jvp(primals, tangents):
    advantages, _ = primals
    _, values_dot = tangents
    return advantages, -values_dot


def _minus_values(target_minus_values: jax.Array, values: jax.Array, stop: bool) -> jax.Array:
    """Âₜ unchanged in value, with gradient −∇V(sₜ) only when the target is stopped."""
    return (
        _gradient_only_through_values(target_minus_values, values) if stop else target_minus_values
    )


def gae(
    rewards,
    values,
    next_values,
    terminated,
    truncated,
    gamma,
    lambda_,
    *,
    stop_target_gradients: bool = True,
) -> jax.Array:
    """Generalised advantage estimation, GAE(γ, λ).

    δₜ = rₜ + γₜ(1 − terminatedₜ)·V(sₜ₊₁) − V(sₜ) and
    Âₜ = δₜ + γₜλₜ(1 − doneₜ)·Âₜ₊₁ with doneₜ = terminatedₜ ∨ truncatedₜ and Â_T = 0.

    A truncated step keeps its bootstrap γV(sₜ₊₁) inside δₜ but passes no credit back
    from the next episode. λ = 0 gives δₜ; λ = 1 gives Gₜ − V(sₜ) with the bootstrapped
    Monte-Carlo return.

    Args:
      rewards, values, next_values: ``[T, *batch]`` floats (rₜ, V(sₜ), V(sₜ₊₁) of the
        true successor — gymnax's ``final_observation`` after an auto-reset).
      terminated, truncated: ``[T, *batch]`` flags.
      gamma, lambda_: scalars or ``[T, *batch]`` in [0, 1].
      stop_target_gradients: gradients flow only through −V(sₜ).

    Returns:
      Â, ``[T, *batch]``.
    """
    fn = "gae"
    ep, (values, next_values) = episodes(
        fn, rewards, terminated, truncated, gamma, ("values", values), ("next_values", next_values)
    )
    require(values, fn, "values")
    require(next_values, fn, "next_values")
    lambda_ = _checks.unit_interval(lambda_, ep.rewards, fn, "lambda_")
    zero = jnp.zeros((), ep.rewards.dtype)

    def update(a_next, r, v, next_v, term, trunc, gamma, lam):
        delta = r + jnp.where(term, zero, gamma) * next_v - v
        return delta + jnp.where(term | trunc, zero, gamma * lam) * a_next

    advantages = scan_over_time(
        update,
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
    return _minus_values(advantages, values, stop_target_gradients)


def n_step_advantages(
    rewards,
    values,
    next_values,
    terminated,
    truncated,
    gamma,
    n: int,
    *,
    stop_target_gradients: bool = True,
) -> jax.Array:
    """n-step advantages Â⁽ⁿ⁾ₜ = G⁽ⁿ⁾ₜ − V(sₜ) (see :func:`n_step_returns`).

    n = 1 is the TD error δₜ; n ≥ T is the Monte-Carlo advantage Gₜ − V(sₜ); the
    lectures' k-step actor-critic weight in between.

    Args:
      rewards, values, next_values: ``[T, *batch]`` floats.
      terminated, truncated: ``[T, *batch]`` flags.
      gamma: scalar or ``[T, *batch]`` in [0, 1].
      n: static Python int ≥ 1.
      stop_target_gradients: gradients flow only through −V(sₜ).

    Returns:
      Â⁽ⁿ⁾, ``[T, *batch]``.
    """
    fn = "n_step_advantages"
    _checks.positive_int(n, fn, "n")
    ep, (values, next_values) = episodes(
        fn, rewards, terminated, truncated, gamma, ("values", values), ("next_values", next_values)
    )
    require(values, fn, "values")
    returns = n_step_returns(
        ep.rewards,
        next_values,
        ep.terminated,
        ep.truncated,
        ep.gamma,
        n,
        stop_target_gradients=stop_target_gradients,
    )
    return _minus_values(returns - values, values, stop_target_gradients)


def mean_baseline(returns, mask=None) -> jax.Array:
    """The mean-return baseline b = Σ mᵢGᵢ / Σ mᵢ over the valid entries (a scalar).

    Args:
      returns: float array of any shape (e.g. ``[T, *batch]`` returns-to-go).
      mask: optional flags of the same shape; False entries are ignored. With no valid
        entry the baseline is 0.

    Returns:
      b, a scalar of `returns`' dtype.
    """
    fn = "mean_baseline"
    returns = _checks.float_array(returns, fn, "returns")
    mask = _checks.optional_mask(mask, returns, fn)
    return mean_over_valid(returns, mask)


def optimal_baseline(scores, returns, mask=None, *, per_component: bool = False):
    """The variance-minimising constant baseline for ĝ = ∇log p(x)·(G − b).

    b* = E[‖g‖² G] / E[‖g‖²] with g = ∇θ log p(x) the per-sample score (Greensmith et
    al. 2004; Peters & Schaal 2008); per component, b*ₖ = E[gₖ² G] / E[gₖ²] minimises
    each component's variance separately. Expectations are sample means over the valid
    samples. Where the denominator is 0 (every score is zero) any b gives the same
    variance and 0 is returned.

    Args:
      scores: per-sample scores, an array or a pytree of arrays, each leaf shaped
        ``[*sample, *param_shape]`` where ``sample`` is `returns`' shape.
      returns: ``[*sample]`` floats, the return each score is multiplied by.
      mask: optional ``[*sample]`` flags of valid samples.
      per_component: return one baseline per parameter (a pytree shaped like one
        sample of `scores`) instead of one scalar.

    Returns:
      b*, a scalar, or with `per_component` a pytree of ``param_shape`` arrays.
    """
    fn = "optimal_baseline"
    returns = _checks.float_array(returns, fn, "returns")
    mask = _checks.optional_mask(mask, returns, fn)
    sample_shape = returns.shape
    leaves, treedef = jax.tree_util.tree_flatten(scores)
    if not leaves:
        raise ValueError(f"{fn}: `scores` is empty")
    checked = []
    for leaf in leaves:
        leaf = _checks.float_array(leaf, fn, "scores")
        if leaf.shape[: len(sample_shape)] != sample_shape:
            raise ValueError(
                f"{fn}: every leaf of `scores` must start with the sample shape of "
                f"`returns` {sample_shape}, got a leaf of shape {leaf.shape}"
            )
        checked.append(leaf)
    dtype = jnp.result_type(returns, *checked)
    weight = jnp.where(mask, 1.0, 0.0).astype(dtype)
    returns = returns.astype(dtype)
    sample_axes = tuple(range(len(sample_shape)))

    def expand(x, leaf):
        return x.reshape(sample_shape + (1,) * (leaf.ndim - len(sample_shape)))

    squares = [jnp.square(leaf.astype(dtype)) for leaf in checked]
    if per_component:
        out = []
        for sq in squares:
            num = jnp.sum(sq * expand(weight * returns, sq), axis=sample_axes)
            den = jnp.sum(sq * expand(weight, sq), axis=sample_axes)
            out.append(jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0))
        return jax.tree_util.tree_unflatten(treedef, out)
    norms = sum(jnp.sum(sq.reshape(sample_shape + (-1,)), axis=-1) for sq in squares)
    num = jnp.sum(weight * norms * returns)
    den = jnp.sum(weight * norms)
    return jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0)


def normalize_advantages(advantages, mask=None, *, eps: float = 1e-8) -> jax.Array:
    """(Â − mean) / (std + eps) with mean and std over the valid entries.

    The standard trick of PPO/A2C implementations (not an unbiased estimator: it
    rescales the step). Invalid entries are returned as 0 so padding cannot leak into
    a loss. The std is the population one (divide by the count).

    Args:
      advantages: float array of any shape.
      mask: optional flags of the same shape.
      eps: added to the std so a constant batch maps to 0, not NaN.

    Returns:
      An array shaped like `advantages`.
    """
    fn = "normalize_advantages"
    advantages = _checks.float_array(advantages, fn, "advantages")
    mask = _checks.optional_mask(mask, advantages, fn)
    mean = mean_over_valid(advantages, mask)
    var = mean_over_valid(jnp.square(advantages - mean), mask)
    normalized = (advantages - mean) / (jnp.sqrt(var) + eps)
    return jnp.where(mask, normalized, 0.0).astype(advantages.dtype)
