"""Log-probabilities and entropies of the two policy families the losses are built on.

- Categorical from logits: π(a|s) = softmax(l(s))ₐ, Silver's softmax policy (with
  l(s, a) = φ(s, a)ᵀθ for linear features).
- Diagonal Gaussian from (μ, log σ): π(a|s) = Πₖ N(aₖ; μₖ(s), σₖ²), Silver's Gaussian
  policy (with μ(s) = φ(s)ᵀθ for linear features).

Both are written in log space so that values and gradients stay finite for logits up to
±1e4 and σ down to 1e-6 in float32: log-softmax subtracts the maximum logit before
exponentiating, and the Gaussian is evaluated through z = (a − μ)·exp(−log σ) without
ever forming log(σ) from σ. Logits must be finite: mask an impossible action with a
large negative logit (e.g. −1e9), not −inf.

References: Sutton & Barto (2018), 13.2 (softmax in action preferences) and 13.7
(Gaussian policy parameterization); Silver, UCL RL course (2015), lecture 7 "Policy
Gradient" ("Softmax Policy", "Gaussian Policy").
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from pgjax.estimators import checks

__all__ = [
    "categorical_entropy",
    "categorical_log_prob",
    "gaussian_entropy",
    "gaussian_log_prob",
]

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def categorical_log_prob(logits: ArrayLike, actions: ArrayLike) -> jax.Array:
    """log π(a|s) = lₐ − log Σ_b exp(l_b) for a softmax over `logits`.

    Its negative is the softmax cross-entropy with label a, which is why the policy
    gradient "pseudo-loss" is a weighted cross-entropy (see
    :func:`pgjax.estimators.losses.policy_gradient_loss`).

    Args:
      logits: ``[*batch, A]`` finite floats, the unnormalized log-probabilities.
      actions: ``[*batch]`` integers in [0, A) (checked when concrete).

    Returns:
      log π(a|s), ``[*batch]`` in `logits`' dtype.
    """
    fn = "categorical_log_prob"
    logits = checks.float_array(logits, fn, "logits", min_rank=1, layout="[*batch, A]")
    actions = checks.integer_array(actions, fn, "actions", size=logits.shape[-1])
    batch = jax.ShapeDtypeStruct(logits.shape[:-1], logits.dtype)
    checks.same_shape(actions, batch, fn, "actions", "logits[..., 0]")
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    return jnp.take_along_axis(log_probs, actions[..., None], axis=-1)[..., 0]


def categorical_entropy(logits: ArrayLike) -> jax.Array:
    """H(π(· | s)) = −Σₐ π(a|s) log π(a|s) for a softmax over `logits`.

    Args:
      logits: ``[*batch, A]`` finite floats.

    Returns:
      H, ``[*batch]`` in `logits`' dtype.
    """
    fn = "categorical_entropy"
    logits = checks.float_array(logits, fn, "logits", min_rank=1, layout="[*batch, A]")
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    # π·log π with log π finite (≥ −2·max|l|) is 0 wherever π underflows, so no 0·(−inf).
    return -jnp.sum(jnp.exp(log_probs) * log_probs, axis=-1)


def _gaussian_log_std(log_std: ArrayLike, mean: jax.Array, fn: str) -> jax.Array:
    log_std = checks.float_array(log_std, fn, "log_std", min_rank=1, layout="[*batch, K] or [K]")
    if log_std.shape not in (mean.shape, mean.shape[-1:]):
        raise checks.error(
            fn,
            "log_std",
            f"must have the shape of `mean` {mean.shape} or be "
            f"state-independent with shape {mean.shape[-1:]}, got {log_std.shape}",
        )
    return log_std


def gaussian_log_prob(mean: ArrayLike, log_std: ArrayLike, actions: ArrayLike) -> jax.Array:
    """log π(a|s) for a diagonal Gaussian N(μ(s), diag σ(s)²) over K action dimensions.

    log π(a|s) = −Σₖ [½ zₖ² + log σₖ + ½ log 2π] with zₖ = (aₖ − μₖ)/σₖ.

    With σ fixed, −log π = ‖a − μ‖²_{Σ⁻¹}/2 + const: the policy gradient pseudo-loss is
    a weighted squared error on the mean.

    Args:
      mean: ``[*batch, K]`` floats, μ(s).
      log_std: ``[*batch, K]`` floats, log σ(s), or ``[K]`` for a state-independent σ
        (the one broadcast allowed here, applied over every batch entry).
      actions: ``[*batch, K]`` floats, the actions taken (a scalar action is K = 1).

    Returns:
      log π(a|s), ``[*batch]`` in the common floating dtype.
    """
    fn = "gaussian_log_prob"
    mean = checks.float_array(mean, fn, "mean", min_rank=1, layout="[*batch, K]")
    log_std = _gaussian_log_std(log_std, mean, fn)
    actions = checks.float_array(actions, fn, "actions")
    checks.same_shape(actions, mean, fn, "actions", "mean")
    dtype = jnp.result_type(mean, log_std, actions)
    mean, log_std, actions = (x.astype(dtype) for x in (mean, log_std, actions))
    z = (actions - mean) * jnp.exp(-log_std)
    return -jnp.sum(0.5 * jnp.square(z) + log_std + _HALF_LOG_2PI, axis=-1)


def gaussian_entropy(log_std: ArrayLike) -> jax.Array:
    """H(N(μ, diag σ²)) = Σₖ [log σₖ + ½ log(2πe)] (independent of μ).

    Args:
      log_std: ``[*batch, K]`` floats (``[K]`` for a state-independent σ).

    Returns:
      H, ``[*batch]`` (a scalar for ``[K]``) in `log_std`'s dtype.
    """
    fn = "gaussian_entropy"
    log_std = checks.float_array(log_std, fn, "log_std", min_rank=1, layout="[*batch, K]")
    return jnp.sum(log_std + (_HALF_LOG_2PI + 0.5), axis=-1)
