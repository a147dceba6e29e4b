"""The estimator layer: pure functions of arrays, built on jax and chex only.

Every function is jit-, vmap- and grad-safe and takes time-major ``[T, *batch]`` arrays;
see :mod:`pgjax.estimators.returns` for the conventions.
"""

from pgjax.estimators.advantages import (
    gae,
    mean_baseline,
    n_step_advantages,
    normalize_advantages,
    optimal_baseline,
)
from pgjax.estimators.returns import (
    discount_weights,
    discounted_returns,
    episode_returns,
    lambda_returns,
    n_step_returns,
    td_errors,
)

__all__ = [
    "discount_weights",
    "discounted_returns",
    "episode_returns",
    "gae",
    "lambda_returns",
    "mean_baseline",
    "n_step_advantages",
    "n_step_returns",
    "normalize_advantages",
    "optimal_baseline",
    "td_errors",
]
