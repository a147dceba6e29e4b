"""A fixed-capacity replay buffer on the device, as pure functions.

The buffer holds any pytree of per-transition fields, every leaf ``[capacity, ...]``,
plus the next slot to write and the number of filled slots. :func:`add` writes a batch
of N transitions at once into slots (i, i + 1, …, i + N − 1) mod capacity, so once the
buffer is full the oldest transitions are overwritten first (a ring buffer);
:func:`sample` draws indices uniformly, with replacement, from the filled slots only.
Every function is pure and jit-/vmap-safe: ``jax.vmap(init, ...)`` or a buffer inside
a vmapped training state gives each seed its own buffer. ::

    buffer = replay.init(example_transition, capacity=10_000)
    buffer = replay.add(buffer, batch)  # every leaf of batch is [N, ...]
    minibatch = replay.sample(buffer, key, 64)  # every leaf [64, ...]
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from pgjax._typing import PyTree


class ReplayBuffer(NamedTuple):
    data: Any  # a pytree, every leaf [capacity, ...]
    insert_index: jax.Array  # int32 scalar: the slot the next transition goes to
    size: jax.Array  # int32 scalar: how many slots hold transitions, ≤ capacity

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]


def init(example_transition: PyTree, capacity: int) -> ReplayBuffer:
    """An empty buffer of `capacity` slots shaped like `example_transition` (one
    transition, no leading axis: only its leaves' shapes and dtypes are used)."""
    if not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"replay.init: capacity must be a positive int, got {capacity!r}")
    data = jax.tree.map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example_transition
    )
    return ReplayBuffer(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def add(buffer: ReplayBuffer, batch: PyTree) -> ReplayBuffer:
    """`buffer` with the N transitions of `batch` (leaves ``[N, ...]``) written after the
    newest ones, overwriting the oldest when full. With N > capacity only the newest
    `capacity` of the batch are kept, each in the slot it would have reached."""
    leaves = jax.tree.leaves(batch)
    num_new = leaves[0].shape[0]
    if any(leaf.shape[0] != num_new for leaf in leaves):
        raise ValueError("replay.add: every leaf of batch needs the same leading size N")
    capacity = buffer.capacity
    start = buffer.insert_index
    if num_new > capacity:  # scattering to repeated slots would leave the winner undefined
        batch = jax.tree.map(lambda x: x[num_new - capacity :], batch)
        start = (start + num_new - capacity) % capacity
    slots = (start + jnp.arange(min(num_new, capacity))) % capacity
    data = jax.tree.map(
        lambda store, x: store.at[slots].set(x.astype(store.dtype)), buffer.data, batch
    )
    return ReplayBuffer(
        data,
        ((buffer.insert_index + num_new) % capacity).astype(jnp.int32),
        jnp.minimum(buffer.size + num_new, capacity).astype(jnp.int32),
    )


def sample_indices(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> jax.Array:
    """``[batch_size]`` slot indices drawn uniformly, with replacement, from the filled
    slots. An empty buffer gives slot 0 (unfilled: zeros), so callers check ``size``."""
    return jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> PyTree:
    """A minibatch of `batch_size` transitions drawn uniformly from the filled slots,
    every leaf ``[batch_size, ...]``."""
    indices = sample_indices(buffer, key, batch_size)
    return jax.tree.map(lambda store: store[indices], buffer.data)
