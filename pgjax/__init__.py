"""pgjax: pure-function policy-gradient estimators in JAX.

The public API is flat: ``pgjax.gae``, ``pgjax.ppo_clip_loss``, … re-export
``pgjax.estimators`` (jax + chex only); ``pgjax.exact`` holds exact tabular values and
gradients; ``pgjax.envs`` the small worlds of the lectures as gymnax environments,
``pgjax.algos`` the training loops and ``pgjax.variance`` the estimator comparison (these
three imported on first use, since they pull in gymnax and flax). Layers import
downward only: estimators and exact ← envs ← algorithms ← variance ← CLI, benchmarks,
notebooks.
"""

import importlib

from pgjax import _xla

_xla.configure()  # before anything can start JAX's backend; see pgjax/_xla.py

from pgjax import exact  # noqa: E402
from pgjax.estimators import *  # noqa: E402, F403
from pgjax.estimators import __all__ as _estimators_all  # noqa: E402

__version__ = "0.1.0"

_LAZY_SUBPACKAGES = ("envs", "algos", "variance")

__all__ = [*_estimators_all, "exact", *_LAZY_SUBPACKAGES]


def __getattr__(name):
    if name in _LAZY_SUBPACKAGES:
        return importlib.import_module(f"pgjax.{name}")
    raise AttributeError(f"module 'pgjax' has no attribute {name!r}")
