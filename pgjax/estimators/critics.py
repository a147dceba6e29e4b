"""Critics and the natural gradient: linear TD/MC critics, compatible features, Fisher, CG, TRPO.

Linear critics are pure update functions, parameters in and parameters out. A linear
state-value critic V_κ(s) = ψ(s)ᵀκ and a linear action-value critic Q_w(s, a) =
φ(s, a)ᵀw are the same computation on different features, so one set of functions
serves both: pass ψ(sₜ) for V, φ(sₜ, aₜ) for Q. Each is the semi-gradient update of
"Critic at Different Time-Scales" in the UCLA course notes, Week 5 "Policy Optimization I:
Policy Gradient and Actor-Critic" (also Silver, UCL RL course (2015), lecture 7 "Policy
Gradient"), ::

    Δκ = α · reduce_{valid t} (targetₜ − ψ(sₜ)ᵀκ) ψ(sₜ),

with the target the Monte-Carlo return Gₜ, the TD(0) target rₜ + γV_κ(sₜ₊₁) (for Q with
next features φ(sₜ₊₁, aₜ₊₁): SARSA's rₜ + γQ_w(sₜ₊₁, aₜ₊₁), the critic of QAC), or the
k-step return. Targets come from :mod:`pgjax.estimators.returns` with its ``[T, *batch]``
conventions (terminated successors are worth 0; truncated ones bootstrap from the
critic's value of the true successor, ``next_features``) and carry no gradient. The
batch reduction is ``"mean"`` over valid steps (the step size does not depend on the
batch size; the expected update of a sample) or ``"sum"`` (all per-sample updates of one
sweep, every one evaluated at the incoming κ). Each update takes κ first, then the
per-step arrays in transition order (``rewards``, ``features``, ``next_features``); the
flags, γ, ``n``, the step size and every option are keyword-only, and ``terminated``,
``truncated`` and ``gamma`` have no default (``docs/design.md``, "Calling convention").

The natural gradient works on per-sample scores gᵢ = ∇θ log πθ(aᵢ|sᵢ), given as an array
or a pytree shaped like the policy parameters with leading sample axes (each leaf
``[*sample, *param_shape]``, as ``jax.vmap(jax.grad(log_prob))`` returns them). They are
the compatible features of Sutton et al. (1999): the critic Q_w(s, a) = wᵀ∇θ log πθ(a|s)
fitted by least squares to Q^π has w = F⁻¹∇J, the natural gradient of Kakade (2002), with
the Fisher matrix F = E[g gᵀ]. Flat vectors follow ``jax.flatten_util.ravel_pytree``'s
order of one sample. F⁻¹g is available densely (a solve with F + λI) and matrix-free by
conjugate gradient on Fisher-vector products F v = E[g (gᵀv)] or on any ``fvp``
callable, such as the Hessian-vector product of a KL divergence. :func:`trpo_step`
builds the TRPO update on top. Callables come before the parameters they are evaluated
at (``trpo_step(surrogate_fn, kl_fn, params, …)``, ``hessian_vector_product(fn,
params)``), each takes one argument, and one that cannot be called so is an
:class:`~pgjax.InputError` naming it before anything is traced.

References: Sutton & Barto (2018), 9.3–9.4 (semi-gradient TD(0) and its fixed point),
7.1 (n-step returns), 10.1 (SARSA), 13.5 (actor-critic); Sutton, McAllester, Singh &
Mansour (1999), "Policy Gradient Methods for Reinforcement Learning with Function
Approximation" (compatible function approximation); Kakade (2002), "A Natural Policy
Gradient"; Peters & Schaal (2008), "Natural Actor-Critic"; Hestenes & Stiefel (1952) and
Nocedal & Wright (2006), algorithm 5.2 (conjugate gradient); Schulman et al. (2015),
"Trust Region Policy Optimization", appendix C (CG step, maximal step length,
backtracking line search).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree
from jax.typing import ArrayLike, DTypeLike

from pgjax._typing import PyTree
from pgjax.estimators import checks
from pgjax.estimators._core import episodes, require
from pgjax.estimators.returns import discounted_returns, n_step_returns, td_errors

__all__ = [
    "CGResult",
    "TRPOInfo",
    "compatible_features",
    "conjugate_gradient",
    "fisher_matrix",
    "fisher_vector_product",
    "fit_compatible_critic",
    "hessian_vector_product",
    "linear_critic_update",
    "linear_mc_update",
    "linear_n_step_update",
    "linear_td0_update",
    "natural_gradient",
    "trpo_step",
]

_REDUCTIONS = ("mean", "sum")


# --------------------------------------------------------------------------- linear critics


def _linear(
    fn: str, params: ArrayLike, features: ArrayLike, next_features: ArrayLike | None = None
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array | None]:
    """Checked κ ``[d]``, ψ ``[T, *batch, d]`` and the values ψᵀκ, ψ'ᵀκ.

    Values and features are in the common dtype of the inputs; κ keeps its own, so an
    update returns parameters of the dtype it was given (a stable ``lax.scan`` carry).
    """
    params = checks.float_array(params, fn, "params", min_rank=1)
    if params.ndim != 1:
        raise checks.error(fn, "params", f"must be a vector [d], got shape {params.shape}")
    features = checks.float_array(features, fn, "features", min_rank=2)
    if features.shape[-1] != params.shape[0]:
        raise checks.error(
            fn,
            "features",
            f"must end in the parameter dimension {params.shape[0]} "
            f"([T, *batch, d]), got shape {features.shape}",
        )
    dtype = jnp.result_type(params, features)
    if next_features is not None:
        next_features = checks.float_array(next_features, fn, "next_features")
        checks.same_shape(next_features, features, fn, "next_features", "features")
        dtype = jnp.result_type(dtype, next_features)
    kappa = params.astype(dtype)
    values = features.astype(dtype) @ kappa
    next_values = None if next_features is None else next_features.astype(dtype) @ kappa
    return params, features.astype(dtype), values, next_values


def _step(
    fn: str,
    params: jax.Array,
    features: jax.Array,
    errors: jax.Array,
    step_size: ArrayLike,
    mask: ArrayLike | None,
    reduction: str,
) -> jax.Array:
    """κ + α · reduce(eₜ ψₜ) for the errors eₜ = targetₜ − ψₜᵀκ."""
    checks.one_of(reduction, _REDUCTIONS, fn, "reduction")
    mask = checks.optional_mask(mask, errors, fn)
    errors = jnp.where(mask, errors, 0.0)
    batch_axes = tuple(range(errors.ndim))
    update = jnp.tensordot(errors, features, axes=(batch_axes, batch_axes))
    step_size = checks.scalar_above(step_size, 0.0, fn, "step_size", update.dtype)
    if reduction == "mean":
        update = update / jnp.maximum(jnp.sum(mask), 1).astype(update.dtype)
    return (params + step_size * update).astype(params.dtype)


def _rewards(fn: str, rewards: ArrayLike, values: jax.Array) -> jax.Array:
    rewards = checks.float_array(rewards, fn, "rewards", min_rank=1)
    checks.same_shape(rewards, values, fn, "rewards", "features[..., 0]")
    return rewards


def linear_critic_update(
    params: ArrayLike,
    features: ArrayLike,
    targets: ArrayLike,
    *,
    step_size: ArrayLike,
    mask: ArrayLike | None = None,
    reduction: str = "mean",
) -> jax.Array:
    """One semi-gradient step of a linear critic towards given targets.

    κ ← κ + α · reduce_{valid t}(targetₜ − ψ(sₜ)ᵀκ) ψ(sₜ), the gradient step on
    ½(targetₜ − ψ(sₜ)ᵀκ)² with the target held fixed. The MC, TD(0) and k-step updates
    below are this with their targets; use it directly for any other (a λ-return, a
    V-trace target).

    Args:
      params: κ, ``[d]``.
      features: ψ(sₜ) (or φ(sₜ, aₜ)), ``[T, *batch, d]``.
      targets: ``[T, *batch]`` floats, used as constants.
      step_size: α > 0.
      mask: optional ``[T, *batch]`` boolean array of the steps that count.
      reduction: ``"mean"`` over valid steps or ``"sum"`` (module docstring).

    Returns:
      The updated κ, ``[d]``.
    """
    fn = "linear_critic_update"
    params, features, values, _ = _linear(fn, params, features)
    targets = checks.float_array(targets, fn, "targets", min_rank=1)
    checks.same_shape(targets, values, fn, "targets", "features[..., 0]")
    targets = jax.lax.stop_gradient(targets)
    return _step(fn, params, features, targets - values, step_size, mask, reduction)


def linear_mc_update(
    params: ArrayLike,
    rewards: ArrayLike,
    features: ArrayLike,
    next_features: ArrayLike | None = None,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    step_size: ArrayLike,
    mask: ArrayLike | None = None,
    reduction: str = "mean",
) -> jax.Array:
    """Monte-Carlo update Δκ = α · reduce (Gₜ − ψ(sₜ)ᵀκ) ψ(sₜ).

    Gₜ is :func:`~pgjax.estimators.returns.discounted_returns`: the reward-to-go of step
    t's episode; where the episode is cut (truncated, or the batch's last step) it is
    completed with ψ(sₜ₊₁)ᵀκ when `next_features` is given, else it stops there.

    Args:
      params: κ, ``[d]``.
      rewards: ``[T, *batch]`` floats.
      features: ψ(sₜ), ``[T, *batch, d]``.
      next_features: optional ψ(sₜ₊₁) of the true successors, ``[T, *batch, d]``.
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged (``truncated=None``: no time limits). Required keywords.
      gamma: scalar or ``[T, *batch]`` in [0, 1]. Required keyword.
      step_size, mask, reduction: as :func:`linear_critic_update`.

    Returns:
      The updated κ, ``[d]``.
    """
    fn = "linear_mc_update"
    params, features, values, next_values = _linear(fn, params, features, next_features)
    rewards = _rewards(fn, rewards, values)
    ep, _ = episodes(fn, rewards, terminated, truncated, gamma)
    targets = discounted_returns(
        ep.rewards,
        next_values,
        terminated=ep.terminated,
        truncated=ep.truncated,
        gamma=ep.gamma,
    )
    return _step(fn, params, features, targets - values, step_size, mask, reduction)


def linear_td0_update(
    params: ArrayLike,
    rewards: ArrayLike,
    features: ArrayLike,
    next_features: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    step_size: ArrayLike,
    mask: ArrayLike | None = None,
    reduction: str = "mean",
) -> jax.Array:
    """TD(0) update Δκ = α · reduce δₜ ψ(sₜ), δₜ = rₜ + γ(1 − terminatedₜ)ψ(sₜ₊₁)ᵀκ − ψ(sₜ)ᵀκ.

    δₜ is :func:`~pgjax.estimators.returns.td_errors`. `truncated` is taken (and
    checked) like everywhere else, but it does not change the TD(0) target: a truncated
    step bootstraps from ψ(sₜ₊₁)ᵀκ like any other step, since `next_features` is the true
    successor's, which is not terminal. For a Q critic pass φ(sₜ, aₜ) and φ(sₜ₊₁, aₜ₊₁)
    with aₜ₊₁ the next action taken: this is SARSA's target rₜ + γQ_w(sₜ₊₁, aₜ₊₁) and
    the critic step of QAC. Repeated "mean" steps on on-policy data converge (for small
    α) to the TD fixed point κ* solving Ψᵀ D (r + γPΨκ* − Ψκ*) = 0 (Sutton & Barto, 9.4).

    Args:
      params: κ, ``[d]``.
      rewards: ``[T, *batch]`` floats.
      features, next_features: ψ(sₜ), ψ(sₜ₊₁), ``[T, *batch, d]``.
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged. Required keywords; `truncated` leaves the target unchanged (above).
      gamma: scalar or ``[T, *batch]`` in [0, 1]. Required keyword.
      step_size, mask, reduction: as :func:`linear_critic_update`.

    Returns:
      The updated κ, ``[d]``.
    """
    fn = "linear_td0_update"
    require(next_features, fn, "next_features")
    params, features, values, next_values = _linear(fn, params, features, next_features)
    assert next_values is not None  # `next_features` is required above
    rewards = _rewards(fn, rewards, values)
    ep, _ = episodes(fn, rewards, terminated, truncated, gamma)  # truncated: checked only
    deltas = td_errors(
        ep.rewards,
        values,
        next_values,
        terminated=ep.terminated,
        truncated=ep.truncated,
        gamma=ep.gamma,
    )
    return _step(fn, params, features, deltas, step_size, mask, reduction)


def linear_n_step_update(
    params: ArrayLike,
    rewards: ArrayLike,
    features: ArrayLike,
    next_features: ArrayLike,
    *,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    n: int,
    step_size: ArrayLike,
    mask: ArrayLike | None = None,
    reduction: str = "mean",
) -> jax.Array:
    """k-step update Δκ = α · reduce (G⁽ᵏ⁾ₜ − ψ(sₜ)ᵀκ) ψ(sₜ), k = `n`.

    G⁽ᵏ⁾ₜ = Σ_{i<m} γⁱ rₜ₊ᵢ + γᵐ ψ(sₜ₊ₘ)ᵀκ is
    :func:`~pgjax.estimators.returns.n_step_returns` with the critic's values of the
    true successors: m = k, or fewer where the episode is cut first (a termination
    bootstraps nothing). n = 1 is :func:`linear_td0_update`; n ≥ T is
    :func:`linear_mc_update` bootstrapped at the cut.

    Args:
      params: κ, ``[d]``.
      rewards: ``[T, *batch]`` floats.
      features, next_features: ψ(sₜ), ψ(sₜ₊₁), ``[T, *batch, d]``.
      terminated, truncated: ``[T, *batch]`` boolean episode flags; None means no step
        is flagged (``truncated=None``: no time limits). Required keywords.
      gamma: scalar or ``[T, *batch]`` in [0, 1]. Required keyword.
      n: static Python int ≥ 1. Required keyword.
      step_size, mask, reduction: as :func:`linear_critic_update`.

    Returns:
      The updated κ, ``[d]``.
    """
    fn = "linear_n_step_update"
    require(next_features, fn, "next_features")
    n = checks.positive_int(n, fn, "n")
    params, features, values, next_values = _linear(fn, params, features, next_features)
    assert next_values is not None  # `next_features` is required above
    rewards = _rewards(fn, rewards, values)
    ep, _ = episodes(fn, rewards, terminated, truncated, gamma)
    targets = n_step_returns(
        ep.rewards,
        next_values,
        terminated=ep.terminated,
        truncated=ep.truncated,
        gamma=ep.gamma,
        n=n,
    )
    return _step(fn, params, features, targets - values, step_size, mask, reduction)


# --------------------------------------------------------------- scores, Fisher, CG


def _score_matrix(
    fn: str, scores: PyTree, sample_ndim: int
) -> tuple[jax.Array, tuple[int, ...], Callable[[jax.Array], PyTree]]:
    """Per-sample scores as G ``[N, n]``, the sample shape, and unravel for one sample."""
    leaves, treedef = jax.tree_util.tree_flatten(scores)
    if not leaves:
        raise checks.error(fn, "scores", "is empty")
    leaves = [checks.float_array(leaf, fn, "scores", min_rank=sample_ndim) for leaf in leaves]
    sample_shape = leaves[0].shape[:sample_ndim]
    for leaf in leaves:
        if leaf.shape[:sample_ndim] != sample_shape:
            raise checks.error(
                fn,
                "scores",
                f"every leaf must start with the same {sample_ndim} sample "
                f"axes {sample_shape}, got a leaf of shape {leaf.shape}",
            )
    dtype = jnp.result_type(*leaves)
    count = math.prod(sample_shape)
    matrix = jnp.concatenate([leaf.astype(dtype).reshape(count, -1) for leaf in leaves], axis=1)
    one = jax.tree_util.tree_unflatten(
        treedef, [jnp.zeros(leaf.shape[sample_ndim:], dtype) for leaf in leaves]
    )
    return matrix, sample_shape, ravel_pytree(one)[1]


def _sample_ndim_like(fn: str, scores: PyTree, like: PyTree, like_arg: str) -> int:
    """How many sample axes `scores` has in front of a pytree shaped like `like`."""
    score_leaves, score_tree = jax.tree_util.tree_flatten(scores)
    like_leaves, like_tree = jax.tree_util.tree_flatten(like)
    # mypy cannot compare PyTreeDefs (a compiled class without type stubs)
    if score_tree != like_tree:  # type: ignore[operator]
        raise checks.error(
            fn,
            "scores",
            f"must have the tree structure of `{like_arg}`, got {score_tree} and {like_tree}",
        )
    ndims = {jnp.ndim(s) - jnp.ndim(p) for s, p in zip(score_leaves, like_leaves, strict=False)}
    shapes_match = all(
        jnp.shape(s)[jnp.ndim(s) - jnp.ndim(p) :] == jnp.shape(p)
        for s, p in zip(score_leaves, like_leaves, strict=False)
    )
    if len(ndims) != 1 or not shapes_match or min(ndims) < 1:
        raise checks.error(
            fn,
            "scores",
            f"each leaf must be [*sample, *shape] with the shape of the "
            f"matching leaf of `{like_arg}`, got {[jnp.shape(s) for s in score_leaves]} and "
            f"{[jnp.shape(p) for p in like_leaves]}",
        )
    return ndims.pop()


def _probabilities(
    fn: str, weights: ArrayLike | None, sample_shape: tuple[int, ...], dtype: DTypeLike
) -> jax.Array:
    """Sample weights normalized to sum to 1, flat ``[N]``; uniform when None."""
    count = math.prod(sample_shape)
    if weights is None:
        return jnp.full((count,), 1.0 / max(count, 1), dtype)
    weights = jnp.asarray(weights)
    if weights.shape != tuple(sample_shape):
        raise checks.error(
            fn, "weights", f"must have the sample shape {tuple(sample_shape)}, got {weights.shape}"
        )
    if not (weights.dtype == jnp.bool_ or jnp.issubdtype(weights.dtype, jnp.floating)):
        raise checks.error(fn, "weights", f"must be floats or a boolean mask, got {weights.dtype}")
    weights = weights.astype(dtype).reshape(count)
    total = jnp.sum(weights)
    return weights / jnp.where(total > 0, total, 1.0)


def compatible_features(scores: PyTree, *, sample_ndim: int = 1) -> jax.Array:
    """The compatible features ∇θ log πθ(a|s) as one flat vector per sample.

    The features of the critic Q_w(s, a) = wᵀ∇θ log πθ(a|s), whose gradient in w is the
    score, as the compatible function approximation theorem requires (Sutton et al.
    1999); for a softmax policy over φ(s, a) they are φ(s, a) − Σ_b πθ(b|s)φ(s, b).
    Q_w is ``compatible_features(scores) @ ravel_pytree(w)[0]``.

    Args:
      scores: per-sample scores, an array or pytree with leaves ``[*sample, *param_shape]``.
      sample_ndim: the number of leading sample axes (static).

    Returns:
      ``[*sample, n]`` with n the number of policy parameters, in ``ravel_pytree`` order.
    """
    fn = "compatible_features"
    sample_ndim = checks.positive_int(sample_ndim, fn, "sample_ndim")
    matrix, sample_shape, _ = _score_matrix(fn, scores, sample_ndim)
    return matrix.reshape(tuple(sample_shape) + (matrix.shape[1],))


def fit_compatible_critic(
    scores: PyTree, targets: ArrayLike, *, weights: ArrayLike | None = None, ridge: ArrayLike = 0.0
) -> PyTree:
    """Least-squares compatible critic w = argmin_w Σᵢ pᵢ (wᵀgᵢ − Q̂ᵢ)² + ridge·‖w‖².

    gᵢ = ∇θ log πθ(aᵢ|sᵢ) and pᵢ are the weights normalized to sum to 1, so the solution
    is w = (F + ridge·I)⁻¹ E_p[g Q̂] with F = E_p[g gᵀ]: with Q̂ = Q^π and p = d(s)πθ(a|s),
    E_p[g Q̂] = ∇J and w is the natural gradient F⁻¹∇J (Sutton et al. 1999; Kakade 2002),
    the ridge acting as the damping of :func:`natural_gradient`. Solved by least squares
    on the weighted, ridge-augmented design (the minimum-norm w when F is singular and
    ridge = 0), which costs O(N n²): use :func:`natural_gradient` with CG for large n.

    Args:
      scores: per-sample scores, array or pytree of leaves ``[*sample, *param_shape]``.
      targets: Q̂ᵢ, ``[*sample]`` floats (returns, Q estimates, or the true Q^π).
      weights: optional nonnegative ``[*sample]`` weights (e.g. d(s)πθ(a|s) when every
        (s, a) is enumerated; a boolean mask works); None weighs samples equally.
      ridge: ridge ≥ 0.

    Returns:
      w, a pytree shaped like one sample of `scores` (like the policy parameters).
    """
    fn = "fit_compatible_critic"
    targets = checks.float_array(targets, fn, "targets", min_rank=1)
    matrix, sample_shape, unravel = _score_matrix(fn, scores, targets.ndim)
    if tuple(sample_shape) != targets.shape:
        raise checks.error(
            fn,
            "targets",
            f"must have the sample shape of `scores` {tuple(sample_shape)}, got {targets.shape}",
        )
    dtype = jnp.result_type(matrix, targets)
    matrix = matrix.astype(dtype)
    ridge = checks.scalar_above(ridge, 0.0, fn, "ridge", dtype, inclusive=True)
    roots = jnp.sqrt(_probabilities(fn, weights, sample_shape, dtype))
    n = matrix.shape[1]
    design = jnp.concatenate([roots[:, None] * matrix, jnp.sqrt(ridge) * jnp.eye(n, dtype=dtype)])
    rhs = jnp.concatenate([roots * targets.astype(dtype).reshape(-1), jnp.zeros(n, dtype)])
    solution = jnp.linalg.lstsq(design, rhs)[0]
    return unravel(solution)


def fisher_matrix(
    scores: PyTree, *, sample_ndim: int = 1, weights: ArrayLike | None = None
) -> jax.Array:
    """The empirical Fisher information F = Σᵢ pᵢ gᵢ gᵢᵀ from per-sample scores.

    gᵢ = ∇θ log πθ(aᵢ|sᵢ); pᵢ are the weights normalized to sum to 1 (1/N when None),
    so F estimates E_{s∼d, a∼πθ}[∇log πθ ∇log πθᵀ] (Kakade 2002).

    Args:
      scores: per-sample scores, array or pytree of leaves ``[*sample, *param_shape]``.
      sample_ndim: the number of leading sample axes (static).
      weights: optional nonnegative ``[*sample]`` weights or a boolean mask.

    Returns:
      F, ``[n, n]`` in ``ravel_pytree`` order of one sample.
    """
    fn = "fisher_matrix"
    sample_ndim = checks.positive_int(sample_ndim, fn, "sample_ndim")
    matrix, sample_shape, _ = _score_matrix(fn, scores, sample_ndim)
    probabilities = _probabilities(fn, weights, sample_shape, matrix.dtype)
    return (matrix * probabilities[:, None]).T @ matrix


def _fisher_matvec(matrix: jax.Array, probabilities: jax.Array) -> Callable[[jax.Array], jax.Array]:
    """v ↦ F v = Gᵀ(p ⊙ (G v)), without forming F."""
    return lambda v: matrix.T @ (probabilities * (matrix @ v))


def fisher_vector_product(scores: PyTree, v: PyTree, *, weights: ArrayLike | None = None) -> PyTree:
    """Matrix-free Fisher-vector product F v = Σᵢ pᵢ gᵢ (gᵢᵀ v), O(N n) instead of O(N n²).

    Args:
      scores: per-sample scores, array or pytree of leaves ``[*sample, *param_shape]``.
      v: a pytree shaped like one sample (like the policy parameters).
      weights: optional nonnegative ``[*sample]`` weights or a boolean mask.

    Returns:
      F v, shaped like `v`.
    """
    fn = "fisher_vector_product"
    sample_ndim = _sample_ndim_like(fn, scores, v, "v")
    matrix, sample_shape, unravel = _score_matrix(fn, scores, sample_ndim)
    probabilities = _probabilities(fn, weights, sample_shape, matrix.dtype)
    flat_v = ravel_pytree(v)[0].astype(matrix.dtype)
    return unravel(_fisher_matvec(matrix, probabilities)(flat_v))


class CGResult(NamedTuple):
    """The conjugate-gradient solution and how it stopped."""

    x: PyTree  # the solution, shaped like b
    iterations: jax.Array  # iterations run
    residual_norm: jax.Array  # ‖b − A x‖ at exit


def _cg(
    matvec: Callable[[jax.Array], jax.Array], b: jax.Array, max_iters: int, tol: ArrayLike
) -> CGResult:
    """CG on flat vectors for a symmetric positive-definite A (Nocedal & Wright, alg. 5.2)."""
    threshold = jnp.square(tol) * jnp.vdot(b, b)

    def cond(carry):
        k, _, _, _, rr, broke = carry
        return (k < max_iters) & (rr > threshold) & ~broke

    def body(carry):
        k, x, r, p, rr, _ = carry
        ap = matvec(p)
        curvature = jnp.vdot(p, ap)
        broke = ~(curvature > 0)  # A not positive definite along p: stop, keep x
        alpha = jnp.where(broke, 0.0, rr / jnp.where(broke, 1.0, curvature))
        x = x + alpha * p
        r = r - alpha * ap
        rr_new = jnp.vdot(r, r)
        p = r + (rr_new / jnp.where(rr > 0, rr, 1.0)) * p
        return k + 1, x, r, p, rr_new, broke

    init = (jnp.asarray(0), jnp.zeros_like(b), b, b, jnp.vdot(b, b), jnp.asarray(False))
    k, x, _, _, rr, _ = jax.lax.while_loop(cond, body, init)
    return CGResult(x, k, jnp.sqrt(rr))


def conjugate_gradient(
    matvec: Callable[[PyTree], PyTree], b: PyTree, *, max_iters: int = 10, tol: ArrayLike = 1e-10
) -> CGResult:
    """Solves A x = b for symmetric positive-definite A given only x ↦ A x.

    Starting from x₀ = 0, each iteration costs one product A p; in exact arithmetic CG
    ends in n iterations, and it stops early once ‖b − A x‖ ≤ tol·‖b‖ (or if pᵀAp ≤ 0,
    where A is not positive definite). Schulman et al. (2015) use 10 iterations. A
    ``lax.while_loop``: jit- and vmap-safe, not reverse-differentiable.

    Args:
      matvec: a pure function v ↦ A v on pytrees shaped like `b` (e.g. a damped
        Fisher-vector product ``lambda v: fvp(v) + λ·v``).
      b: the right-hand side, a pytree of float arrays.
      max_iters: static Python int ≥ 1.
      tol: relative residual tolerance ≥ 0.

    Returns:
      :class:`CGResult` ``(x, iterations, residual_norm)`` with x shaped like `b`.
    """
    fn = "conjugate_gradient"
    checks.callable_taking(matvec, 1, fn, "matvec", "matvec(v)")
    max_iters = checks.positive_int(max_iters, fn, "max_iters")
    flat_b, unravel = ravel_pytree(b)
    if not jnp.issubdtype(flat_b.dtype, jnp.floating):
        raise checks.error(fn, "b", f"must hold floats, got {flat_b.dtype}")
    tol = checks.scalar_above(tol, 0.0, fn, "tol", flat_b.dtype, inclusive=True)

    def flat_matvec(v):
        return ravel_pytree(matvec(unravel(v)))[0].astype(flat_b.dtype)

    result = _cg(flat_matvec, flat_b, max_iters, tol)
    return result._replace(x=unravel(result.x))


def hessian_vector_product(
    fn: Callable[[PyTree], ArrayLike], params: PyTree
) -> Callable[[PyTree], PyTree]:
    """v ↦ ∇²f(θ) v at θ = `params`, by forward-over-reverse autodiff (jvp of grad).

    With f(θ') = E_s[KL(πθ(· | s) ‖ πθ'(· | s))] the Hessian at θ' = θ is the Fisher matrix
    F, so this is the exact Fisher-vector product of TRPO (Schulman et al. 2015, app. C)
    without per-sample scores; pass it as ``fvp`` to :func:`natural_gradient`.

    Args:
      fn: a scalar function of a parameter pytree, ``fn(params)``.
      params: the point θ.

    Returns:
      A function from a pytree shaped like `params` to one of the same shape.
    """
    checks.callable_taking(fn, 1, "hessian_vector_product", "fn", "fn(params)")
    gradient = jax.grad(fn)
    return lambda v: jax.jvp(gradient, (params,), (v,))[1]


def natural_gradient(
    grad: PyTree,
    scores: PyTree | None = None,
    *,
    fvp: Callable[[PyTree], PyTree] | None = None,
    damping: ArrayLike = 0.0,
    weights: ArrayLike | None = None,
    solver: str = "cg",
    max_iters: int = 10,
    tol: ArrayLike = 1e-10,
) -> PyTree:
    """The natural gradient (F + λI)⁻¹ g (Kakade 2002; Peters & Schaal 2008).

    F is the Fisher matrix Σᵢ pᵢ gᵢgᵢᵀ of per-sample `scores` (see :func:`fisher_matrix`),
    or the operator given as `fvp`; λ = `damping` keeps the solve well posed where F is
    singular (a softmax's scores always are along directions that shift every logit
    of a state equally). ``solver="dense"`` forms F and solves with it (scores only,
    O(N n² + n³)); ``solver="cg"`` runs :func:`conjugate_gradient` on Fisher-vector
    products, never forming F (O(N n) per iteration).

    Args:
      grad: g, the vanilla policy gradient, a pytree shaped like the policy parameters.
      scores: per-sample scores, leaves ``[*sample, *param_shape]`` matching `grad`.
      fvp: instead of `scores`, a pure function v ↦ F v on pytrees shaped like `grad`
        (e.g. :func:`hessian_vector_product` of a mean KL); CG only.
      damping: λ ≥ 0.
      weights: optional nonnegative ``[*sample]`` weights of the scores.
      solver: ``"cg"`` or ``"dense"``.
      max_iters, tol: CG's iteration cap and relative residual tolerance.

    Returns:
      (F + λI)⁻¹ g, shaped like `grad`.
    """
    fn = "natural_gradient"
    checks.one_of(solver, ("cg", "dense"), fn, "solver")
    if (scores is None) == (fvp is None):
        raise checks.error(fn, None, "pass exactly one of `scores` and `fvp`")
    if fvp is not None:
        checks.callable_taking(fvp, 1, fn, "fvp", "fvp(v)")
    if fvp is not None and solver == "dense":
        raise checks.error(fn, "solver", "'dense' needs `scores`, not `fvp`")
    if fvp is not None and weights is not None:
        raise checks.error(fn, "weights", "weigh `scores`; they cannot be used with `fvp`")
    max_iters = checks.positive_int(max_iters, fn, "max_iters")
    flat_g, unravel = ravel_pytree(grad)
    if not jnp.issubdtype(flat_g.dtype, jnp.floating):
        raise checks.error(fn, "grad", f"must hold floats, got {flat_g.dtype}")
    damping = checks.scalar_above(damping, 0.0, fn, "damping", flat_g.dtype, inclusive=True)
    tol = checks.scalar_above(tol, 0.0, fn, "tol", flat_g.dtype, inclusive=True)
    if scores is not None:
        sample_ndim = _sample_ndim_like(fn, scores, grad, "grad")
        matrix, sample_shape, _ = _score_matrix(fn, scores, sample_ndim)
        dtype = jnp.result_type(matrix, flat_g)
        matrix = matrix.astype(dtype)
        probabilities = _probabilities(fn, weights, sample_shape, dtype)
        if solver == "dense":
            fisher = (matrix * probabilities[:, None]).T @ matrix
            damped = fisher + damping.astype(dtype) * jnp.eye(fisher.shape[0], dtype=dtype)
            return unravel(jnp.linalg.solve(damped, flat_g.astype(dtype)))
        product = _fisher_matvec(matrix, probabilities)
    else:
        dtype = flat_g.dtype

        def product(v):
            return ravel_pytree(fvp(unravel(v)))[0].astype(dtype)

    lam = damping.astype(dtype)
    result = _cg(lambda v: product(v) + lam * v, flat_g.astype(dtype), max_iters, tol.astype(dtype))
    return unravel(result.x)


# ---------------------------------------------------------------------------------- TRPO


class TRPOInfo(NamedTuple):
    """Diagnostics of one :func:`trpo_step`."""

    step_fraction: jax.Array  # accepted fraction of the maximal step (0: no step taken)
    kl: jax.Array  # KL of the accepted parameters (0 when none was accepted)
    improvement: jax.Array  # L(θ_new) − L(θ), the surrogate's gain (0 when none)
    expected_improvement: jax.Array  # gᵀ(θ_new − θ), the linear model's prediction
    backtracks: jax.Array  # shrinks before acceptance (line_search_steps when none)


def trpo_step(
    surrogate_fn: Callable[[PyTree], ArrayLike],
    kl_fn: Callable[[PyTree], ArrayLike],
    params: PyTree,
    *,
    max_kl: ArrayLike,
    fvp: Callable[[PyTree], PyTree] | None = None,
    damping: ArrayLike = 0.0,
    cg_iters: int = 10,
    backtrack_ratio: ArrayLike = 0.5,
    line_search_steps: int = 10,
) -> tuple[PyTree, TRPOInfo]:
    """One trust-region policy-optimization step (Schulman et al. 2015, appendix C).

    Maximises the surrogate L(θ') subject to KL(θ, θ') ≤ δ:

    1. g = ∇L(θ), and the step direction s = (F + λI)⁻¹ g by ``cg_iters`` CG iterations
       on `fvp` (by default the Hessian-vector product of `kl_fn` at θ, which is the
       Fisher matrix when `kl_fn` is the mean KL from the current policy);
    2. the maximal step β s with β = sqrt(2δ / sᵀ(F + λI)s), where the quadratic model
       ½ΔᵀFΔ of the KL reaches δ;
    3. a backtracking line search over θ + ηʲ β s, j = 0, 1, …, ``line_search_steps`` − 1
       (η = `backtrack_ratio`), accepting the first candidate whose KL ≤ δ and whose
       surrogate improves, L(θ') > L(θ). If none does, θ is returned unchanged.

    The full step lands on the model's boundary ½ΔᵀFΔ = δ; for an exactly quadratic KL
    with λ = 0 rounding may put it either side of δ, and λ > 0 keeps it inside. All of
    it is jax control flow (``lax.while_loop``), so the step jits with the callables
    closed over.

    Args:
      surrogate_fn: θ' ↦ L(θ'), a scalar to maximize (e.g. the importance-sampled
        advantage E[πθ'(a|s)/πθ(a|s) Â]), called as ``surrogate_fn(params)``.
      kl_fn: θ' ↦ KL(θ, θ'), a scalar, e.g. E_s[KL(πθ(· | s) ‖ πθ'(· | s))], called as
        ``kl_fn(params)``.
      params: θ, a pytree of float arrays.
      max_kl: δ > 0.
      fvp: optional pure function v ↦ F v on pytrees shaped like `params` (e.g.
        ``functools.partial(fisher_vector_product, scores)``).
      damping: λ ≥ 0, added to F in both the solve and β.
      cg_iters: static Python int ≥ 1.
      backtrack_ratio: η in (0, 1) (checked when concrete; a traced η outside makes
        the new parameters NaN).
      line_search_steps: static Python int ≥ 1, the number of candidates tried.

    Returns:
      ``(new_params, TRPOInfo)``.
    """
    fn = "trpo_step"
    checks.callable_taking(surrogate_fn, 1, fn, "surrogate_fn", "surrogate_fn(params)")
    checks.callable_taking(kl_fn, 1, fn, "kl_fn", "kl_fn(params)")
    if fvp is not None:
        checks.callable_taking(fvp, 1, fn, "fvp", "fvp(v)")
    cg_iters = checks.positive_int(cg_iters, fn, "cg_iters")
    line_search_steps = checks.positive_int(line_search_steps, fn, "line_search_steps")
    flat, unravel = ravel_pytree(params)
    if not jnp.issubdtype(flat.dtype, jnp.floating):
        raise checks.error(fn, "params", f"must hold floats, got {flat.dtype}")
    dtype = flat.dtype
    max_kl = checks.scalar_above(max_kl, 0.0, fn, "max_kl", dtype)
    lam = checks.scalar_above(damping, 0.0, fn, "damping", dtype, inclusive=True)
    ratio = checks.scalar_above(backtrack_ratio, 0.0, fn, "backtrack_ratio", dtype)
    concrete_ratio = checks.concrete_values(backtrack_ratio)
    if concrete_ratio is not None and not (concrete_ratio < 1).all():
        raise checks.error(fn, "backtrack_ratio", f"must be less than 1, got {backtrack_ratio}")

    def surrogate(x):
        return jnp.asarray(surrogate_fn(unravel(x)), dtype)

    def kl(x):
        return jnp.asarray(kl_fn(unravel(x)), dtype)

    if fvp is None:
        kl_grad = jax.grad(kl)

        def product(v):
            return jax.jvp(kl_grad, (flat,), (v,))[1]
    else:

        def product(v):
            return ravel_pytree(fvp(unravel(v)))[0].astype(dtype)

    def damped(v):
        return product(v) + lam * v

    base, g = jax.value_and_grad(surrogate)(flat)
    direction = _cg(damped, g, cg_iters, jnp.asarray(0.0, dtype)).x
    curvature = jnp.vdot(direction, damped(direction))
    positive = curvature > 0  # 0 when g = 0: no step, not NaN
    beta = jnp.where(positive, jnp.sqrt(2 * max_kl / jnp.where(positive, curvature, 1)), 0)
    full_step = beta * direction
    if concrete_ratio is None:  # traced η ∉ (0, 1): a NaN step (η⁰ = 1 would hide it)
        full_step = checks.poison_if_outside(full_step, ratio < 1)

    def cond(carry):
        j, accepted, _, _, _ = carry
        return (~accepted) & (j < line_search_steps)

    def body(carry):
        j, _, _, _, _ = carry
        fraction = ratio**j
        candidate = flat + fraction * full_step
        divergence = kl(candidate)
        gain = surrogate(candidate) - base
        accepted = (divergence <= max_kl) & (gain > 0)
        return j + 1, accepted, fraction, divergence, gain

    zero = jnp.zeros((), dtype)
    j, accepted, fraction, divergence, gain = jax.lax.while_loop(
        cond, body, (jnp.asarray(0), jnp.asarray(False), zero, zero, zero)
    )
    fraction = jnp.where(accepted, fraction, zero)
    step = fraction * full_step
    info = TRPOInfo(
        step_fraction=fraction,
        kl=jnp.where(accepted, divergence, zero),
        improvement=jnp.where(accepted, gain, zero),
        expected_improvement=jnp.vdot(g, step),
        backtracks=jnp.where(accepted, j - 1, line_search_steps),
    )
    return unravel(flat + step), info
