"""pgjax: pure-function policy-gradient estimators in JAX.

The public API is flat: ``pgjax.gae``, ``pgjax.ppo_clip_loss``, … re-export
``pgjax.estimators`` (jax + numpy only); ``pgjax.exact`` holds exact tabular values and
gradients; ``pgjax.envs`` the small worlds of the policy-gradient literature (Sutton &
Barto's short corridor, Silver's aliased gridworld, …) as gymnax environments,
``pgjax.algos`` the training loops and ``pgjax.variance`` the estimator comparison (these
three imported on first use, since they pull in gymnax and flax). Layers import
downward only: estimators and exact ← envs ← algorithms ← variance ← CLI, benchmarks,
notebooks.

``import pgjax`` and ``from pgjax import *`` (and ``pgjax.estimators``, ``pgjax.exact``)
import none of the training stack, change no environment variable and no JAX setting,
and start no JAX backend: the star import takes the estimators, ``exact`` and the two
``use_…`` functions, not the subpackages reached by attribute. The training stack
needs XLA settings (``XLA_FLAGS``, and ``NPROC`` for emulated devices; see
``pgjax/_xla.py``) before JAX's backend starts:
``pgjax.algos`` applies them as the first thing it imports, and so does reaching
``pgjax.envs``, ``pgjax.algos`` or ``pgjax.variance`` through this module, since
gymnax starts the backend as it is imported. ``PGJAX_NO_XLA_FLAGS=1`` turns this off.
``pgjax.use_cpu_cores()``, called first, gives a script one XLA:CPU device per core, so
that many seeds train on every core (``pgjax train`` does it by default).
"""

import importlib
import types

from pgjax import exact
from pgjax._xla import use_compile_cache, use_cpu_cores
from pgjax.estimators import *  # noqa: F403
from pgjax.estimators import __all__ as _estimators_all

# the one place the version is written: pyproject.toml reads it (tool.setuptools.dynamic)
# and saved runs record it (pgjax.runs.store)
__version__ = "0.2.0"

# imported on first attribute access, never by ``from pgjax import *``: they need the
# training extras (pip install "pgjax[train]") and configure XLA before JAX starts
_LAZY_SUBPACKAGES = ("envs", "algos", "runs", "variance")

__all__ = [*_estimators_all, "exact", "use_compile_cache", "use_cpu_cores"]


def __getattr__(name: str) -> types.ModuleType:
    if name in _LAZY_SUBPACKAGES:
        from pgjax import _xla

        _xla.configure()  # before gymnax, which these import, starts JAX's backend
        return importlib.import_module(f"pgjax.{name}")
    raise AttributeError(f"module 'pgjax' has no attribute {name!r}")
