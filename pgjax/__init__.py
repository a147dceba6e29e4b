"""pgjax: pure-function policy-gradient estimators in JAX.

The public API is flat: ``pgjax.gae``, ``pgjax.discounted_returns``, … Layers, each
importing only the ones below it: ``pgjax.estimators`` (jax + chex only) ← envs ←
algorithms ← CLI and benchmarks.
"""

from pgjax.estimators import *  # noqa: F403
from pgjax.estimators import __all__ as _estimators_all

__version__ = "0.1.0"

__all__ = list(_estimators_all)
