"""Comparing policy-gradient estimators: the statistics, and the canon on tabular worlds.

- :func:`compare` / :func:`statistics`: bias, per-component variance, covariance trace,
  SNR and cosine similarities of repeated estimates, with standard errors, over sample
  sizes (:mod:`pgjax.variance._statistics`);
- :mod:`pgjax.variance.tabular`: the registry of estimators on pgjax's small worlds and
  their exact gradients;
- :mod:`pgjax.variance.sequences`: the group estimators of sequence training (GRPO, Dr.
  GRPO, DAPO, GSPO, RLOO, …) against the group size G on an exact sequence world, by
  their exact bias, variance and MSE;
- :mod:`pgjax.variance.sampled`: estimators on gymnax environments from rollouts of an
  actor-critic, large-sample references and the detection of degenerate points;
- :mod:`pgjax.variance.pathwise`: pathwise, score-function and mixed estimators of a
  Gaussian policy on continuous-action envs (LQG with its exact gradient, Pendulum-v1,
  MountainCarContinuous-v0), over horizons H and numbers of trajectories n;
- :func:`along_training` (:mod:`pgjax.variance.training`): the estimators at every
  checkpoint of a training run (Ilyas et al. 2020, "A Closer Look at Deep Policy
  Gradients").
"""

from typing import Any

from pgjax.variance import sequences, tabular
from pgjax.variance._statistics import (
    Family,
    compare,
    estimate_repeats,
    large_sample_reference,
    statistics,
)


def __getattr__(name: str) -> Any:
    """``sampled``, ``pathwise`` and ``along_training`` on first use: they need the
    training stack (:mod:`pgjax.algos`, which sets XLA's flags), the rest of the package
    does not."""
    import importlib

    if name in ("sampled", "pathwise"):
        return importlib.import_module(f"pgjax.variance.{name}")
    if name == "along_training":
        return importlib.import_module("pgjax.variance.training").along_training
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "Family",
    "along_training",
    "compare",
    "estimate_repeats",
    "large_sample_reference",
    "pathwise",
    "sampled",
    "sequences",
    "statistics",
    "tabular",
]
