"""Functions whose ``vmap`` runs them once per batch element instead of batching them.

Under ``jax.vmap`` a linear-algebra primitive (QR, Cholesky, LU, …) becomes one batched
LAPACK custom call on XLA:CPU. In jaxlib 0.10, every batched LAPACK kernel splits its
batch over XLA:CPU's intra-op thread pool (``jax::ParallelBatchMap``) and blocks until
the pieces finish; under the concurrency-optimised scheduler several such kernels can be
running at once, and when every pool thread runs one, none is left for the pieces: the
process deadlocks (``benchmarks/deadlock.py``). An unbatched kernel (batch of one) runs
inline and waits on nothing.

:func:`unbatched_under_vmap` gives a function a batching rule that runs the unbatched
function on each batch element in turn (``lax.map``), so that no batched kernel is ever
emitted. Each element's arithmetic is the unbatched function's, so the values equal the
unbatched function's bit for bit (and the batched kernel's too: it loops over the same
LAPACK routine). The wrapped function has no derivative rule: use it for computations
that are not differentiated (initialisers, fits whose result is held constant).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax


def unbatched_under_vmap(fn: Callable[..., Any]) -> Callable[..., Any]:
    """`fn` with a ``vmap`` rule that maps the unbatched `fn` over the batch.

    ``vmap(unbatched_under_vmap(fn))(*args)`` is ``lax.map`` of `fn` over the arguments
    that carry the batch axis, the others passed whole to every call; nested ``vmap``
    applies the rule once per level, so the innermost call is always unbatched. Where no
    argument is batched, ``vmap`` never calls the rule. The arguments are arrays (a
    pytree of them each); the result is any pytree of arrays, every leaf batched.

    Args:
      fn: a pure function of positional array arguments.

    Returns:
      A function with `fn`'s signature and values, which ``vmap`` never batches.
    """

    @jax.custom_batching.custom_vmap
    def wrapped(*args):
        return fn(*args)

    @wrapped.def_vmap
    def _rule(axis_size, in_batched, *args):
        # in_batched mirrors args: one bool per leaf; an argument is mapped when any of
        # its leaves is (an unbatched leaf of it is then broadcast, as vmap would)
        mapped = [any(jax.tree.leaves(batched)) for batched in in_batched]

        def one(sliced):
            rest = iter(sliced)
            return wrapped(*(next(rest) if m else arg for arg, m in zip(args, mapped, strict=True)))

        out = lax.map(
            one,
            [
                _broadcast(arg, batched, axis_size)
                for arg, batched, m in zip(args, in_batched, mapped, strict=True)
                if m
            ],
        )
        return out, jax.tree.map(lambda _: True, out)

    return wrapped


def _broadcast(arg, batched, size: int):
    """`arg` with every unbatched leaf repeated `size` times along a new leading axis."""
    return jax.tree.map(
        lambda leaf, b: leaf if b else jnp.broadcast_to(leaf, (size, *leaf.shape)),
        arg,
        batched,
    )
