"""The estimator layer: pure functions of arrays, built on jax (and numpy) only.

Every function is jit-, vmap- and grad-safe and takes time-major ``[T, *batch]`` arrays;
see :mod:`pgjax.estimators.returns` for the conventions. One topic per module:

- ``returns``: reward-to-go, R(τ), γᵗ weights, TD errors, n-step and λ-returns;
- ``advantages``: GAE, n-step advantages, baselines, normalisation;
- ``distributions``: categorical and diagonal-Gaussian log-probs and entropies;
- ``scores``: closed-form and autodiff score functions, the score-function estimator;
- ``losses``: surrogate losses (policy gradient, PPO, value, entropy) and diagnostics;
- ``offpolicy``: importance ratios and the off-policy policy gradient;
- ``critics``: linear critics, compatible features, natural gradient, TRPO step;
- ``derivative_free``: evolution strategies, the cross-entropy method, finite differences;
- ``pathwise``: reparameterized rollouts, pathwise and rollout score-function gradients,
  the deterministic policy gradient and its compatible critic, α-mixtures of the two.

A bad argument is one :class:`InputError` (a ValueError and a TypeError), raised at
trace time, whose one-line message names the function and the argument:
``pgjax.gae: `values` must have the shape of `rewards` [T, *batch] = (128, 4), got (128,)``.
Importing this layer changes no environment variable and no JAX setting.
"""

from pgjax.estimators import (
    advantages,
    critics,
    derivative_free,
    distributions,
    losses,
    offpolicy,
    pathwise,
    returns,
    scores,
)
from pgjax.estimators.advantages import *  # noqa: F403
from pgjax.estimators.checks import InputError as InputError
from pgjax.estimators.critics import *  # noqa: F403
from pgjax.estimators.derivative_free import *  # noqa: F403
from pgjax.estimators.distributions import *  # noqa: F403
from pgjax.estimators.losses import *  # noqa: F403
from pgjax.estimators.offpolicy import *  # noqa: F403
from pgjax.estimators.pathwise import *  # noqa: F403
from pgjax.estimators.returns import *  # noqa: F403
from pgjax.estimators.scores import *  # noqa: F403

__all__ = sorted(
    [
        "InputError",
        *advantages.__all__,
        *critics.__all__,
        *derivative_free.__all__,
        *distributions.__all__,
        *losses.__all__,
        *offpolicy.__all__,
        *pathwise.__all__,
        *returns.__all__,
        *scores.__all__,
    ]
)
