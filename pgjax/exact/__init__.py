"""Exact ground truth for sampled estimators, one topic per module.

- :mod:`pgjax.exact.tabular`: values, visitations, objectives and policy gradients of
  tabular MDPs (:class:`TabularMDP`), by linear solves.

Everything needs jax alone and is jit-, vmap- and grad-safe; the public functions are
re-exported here flat (``pgjax.exact.state_values``, ``pgjax.exact.theorem_gradient``, …).
"""

from pgjax.exact import tabular
from pgjax.exact.tabular import *  # noqa: F403

__all__ = sorted([*tabular.__all__])
