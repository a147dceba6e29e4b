"""Comparing policy-gradient estimators: the statistics, and the canon on tabular worlds.

- :func:`compare` / :func:`statistics`: bias, per-component variance, covariance trace,
  SNR and cosine similarities of repeated estimates, with standard errors, over sample
  sizes (:mod:`pgjax.variance._statistics`);
- :mod:`pgjax.variance.tabular`: the registry of estimators on pgjax's small worlds and
  their exact gradients.
"""

from pgjax.variance import tabular
from pgjax.variance._statistics import (
    Family,
    compare,
    estimate_repeats,
    large_sample_reference,
    statistics,
)

__all__ = ["Family", "compare", "estimate_repeats", "large_sample_reference", "statistics",
           "tabular"]
