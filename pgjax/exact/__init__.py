"""Exact ground truth for sampled estimators, one topic per module.

- :mod:`pgjax.exact.tabular`: values, visitations, objectives and policy gradients of
  tabular MDPs (:class:`TabularMDP`), by linear solves.
- :mod:`pgjax.exact.lqg`: costs, returns and policy gradients of linear-quadratic-
  Gaussian control (:class:`LinearQuadraticGaussian`) under the linear Gaussian policy
  u = Kx + σ⊙ε, finite and infinite horizon (Fazel et al. 2018's closed form), and the
  exact mean and covariance of one-step pathwise and score-function estimates.

Everything needs jax alone and is jit-, vmap- and grad-safe; the public functions are
re-exported here flat (``pgjax.exact.state_values``, ``pgjax.exact.theorem_gradient``,
``pgjax.exact.lqg_gradient``, …).
"""

from pgjax.exact import lqg, tabular
from pgjax.exact.lqg import *  # noqa: F403
from pgjax.exact.tabular import *  # noqa: F403

__all__ = sorted([*tabular.__all__, *lqg.__all__])
