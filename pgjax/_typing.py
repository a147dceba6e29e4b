"""The type aliases pgjax's annotations share, defined once.

Arrays follow JAX's own convention: an argument that may be anything ``jnp.asarray``
accepts (a numpy array, a Python or numpy scalar, a JAX array) is annotated
:data:`jax.typing.ArrayLike`, a returned array :class:`jax.Array`, and a dtype argument
:data:`jax.typing.DTypeLike`. What JAX has no name for is written here.
"""

from __future__ import annotations

from typing import Any

__all__ = ["PyTree"]

#: A pytree (JAX's nested containers of arrays: a dict, list, tuple or NamedTuple of
#: arrays, or one array): policy and critic parameters, their gradients, per-sample
#: scores. JAX gives pytrees no static type (any Python object can be registered as a
#: node), so this is :data:`typing.Any`, named for the reader.
PyTree = Any
