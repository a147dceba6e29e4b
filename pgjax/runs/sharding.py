"""Training across devices and hosts with JAX's own sharding: one mesh, two axes.

A :func:`make_mesh` mesh has the axes ``("seeds", "envs")``:

- **seeds** — the vmapped seeds of ``jit(vmap(trainer))``. Seeds are independent, so
  this axis communicates nothing but what the program asks for (the progress
  reports' ``psum`` of a few scalars).
- **envs** — each loop's batch of environments, laid out where the loop makes it
  (:func:`pgjax.algos.layout.shard_envs`). Each device differentiates its share, the
  partial gradients are all-reduced, and every device applies the same optimiser step
  to its copy of the parameters.

:func:`train` runs any :class:`~pgjax.algos.trainer.Trainer` this way, over the mesh it
is given or one built from all devices. The program is the unsharded one with layout
annotations, so sharded training gives the same metrics as ``jax.jit(jax.vmap(trainer))``
with the same keys, to float rounding (the partial gradients are summed in another
order). ::

    mesh = sharding.make_mesh(num_seeds=8, env_shards=2)  # 8 devices: 4 × 2
    state, metrics = sharding.train(trainer, jax.random.split(key, 8), mesh=mesh)

Many hosts: run the same program on every host and call ``jax.distributed.initialize()``
first (arguments from the cluster's environment, or the coordinator's address, the
number of processes and this process's id). ``jax.devices()`` then lists the devices of
all hosts, :func:`make_mesh` spans them, :func:`train` lays the seed keys out across
them, and :func:`gather` brings the (sharded) results back to every host as numpy.
One host is the same code path with one process.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Callable, Iterator, Sequence

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from pgjax._typing import PyTree
from pgjax.algos.layout import ENV_AXIS, SEED_AXIS, ShardingError
from pgjax.algos.trainer import Trainer


def make_mesh(
    num_seeds: int | None = None,
    *,
    env_shards: int | None = None,
    devices: Sequence[jax.Device] | None = None,
) -> Mesh:
    """A ``(seeds, envs)`` mesh over `devices` (default: every device of every host).

    With `env_shards` given, the envs axis has that many devices and the seeds axis the
    rest. Otherwise the seeds get as many devices as divide `num_seeds` (all of them
    when `num_seeds` is None) and the envs axis the remaining factor. The device order
    is ``jax.make_mesh``'s, which keeps an envs group (the axis that all-reduces
    gradients every step) on neighbouring devices.
    """
    devices = list(jax.devices() if devices is None else devices)
    count = len(devices)
    if env_shards is None:
        seed_shards = count if num_seeds is None else math.gcd(int(num_seeds), count)
        env_shards = count // seed_shards
    elif (
        isinstance(env_shards, bool)
        or not isinstance(env_shards, int)
        or env_shards < 1
        or count % env_shards
    ):
        raise ValueError(
            f"make_mesh: env_shards must be a positive divisor of the "
            f"{count} devices, got {env_shards!r}"
        )
    return jax.make_mesh(
        (count // env_shards, env_shards),
        (SEED_AXIS, ENV_AXIS),
        axis_types=(AxisType.Auto, AxisType.Auto),
        devices=devices,
    )


def seed_sharding(mesh: Mesh) -> NamedSharding:
    """Arrays with a leading seed axis, split over the mesh's seeds axis."""
    return NamedSharding(mesh, P(SEED_AXIS))


def global_keys(keys: jax.Array, mesh: Mesh) -> jax.Array:
    """The ``[seeds]`` PRNG keys (the same on every host) as one array over `mesh`.

    Built from host memory shard by shard, so it also works when the mesh spans
    devices of other processes.
    """
    if keys.ndim != 1:
        raise ValueError(
            f"keys must be one PRNG key per seed, shaped [seeds], got shape {keys.shape}"
        )
    seed_shards = mesh.shape[SEED_AXIS]
    if keys.shape[0] % seed_shards:
        raise ShardingError(
            f"the {keys.shape[0]} seeds must be divisible by the mesh's "
            f"{seed_shards} '{SEED_AXIS}' devices"
        )
    data = np.asarray(jax.random.key_data(keys))
    sharding = NamedSharding(mesh, P(SEED_AXIS, None))
    global_data = jax.make_array_from_callback(data.shape, sharding, lambda index: data[index])
    return jax.random.wrap_key_data(global_data, impl=jax.random.key_impl(keys))


def vmap_seeds(fn: Callable, seed_axis: str = SEED_AXIS) -> Callable:
    """`fn` vmapped over a leading seed axis named `seed_axis` for collectives, laid out
    over the mesh's seeds axis."""
    return jax.vmap(fn, axis_name=seed_axis, spmd_axis_name=SEED_AXIS)


@contextlib.contextmanager
def on_mesh(keys: jax.Array, mesh: Mesh) -> Iterator[jax.Array]:
    """Makes `mesh` the context mesh and yields `keys` as a global array over it."""
    with jax.set_mesh(mesh):
        yield global_keys(keys, mesh)


@functools.lru_cache(maxsize=8)
def _compiled_train(trainer: Trainer, seed_axis: str) -> Callable:
    return jax.jit(vmap_seeds(trainer, seed_axis))


def train(
    trainer: Trainer, keys: jax.Array, *, mesh: Mesh | None = None, seed_axis: str = SEED_AXIS
) -> tuple[PyTree, dict[str, jax.Array]]:
    """``jax.jit(jax.vmap(trainer))(keys)`` sharded over `mesh`: ``(state, metrics)``.

    Args:
      trainer: any :class:`~pgjax.algos.trainer.Trainer`.
      keys: ``[seeds]`` PRNG keys, the same on every host.
      mesh: a :func:`make_mesh` mesh; default: every device, seeds first.
      seed_axis: the vmap's ``axis_name``, for collectives over seeds inside the
        trainer (``progress.with_progress(..., seed_axis=...)``).

    Returns:
      State and metrics with a leading seed axis, as global arrays laid out over the
      mesh; on many hosts, :func:`gather` them to read them.
    """
    mesh = make_mesh(keys.shape[0]) if mesh is None else mesh
    with on_mesh(keys, mesh) as placed_keys:
        return _compiled_train(trainer, seed_axis)(placed_keys)


def gather(tree: PyTree) -> PyTree:
    """Every leaf of `tree` as a numpy array of its global value, on every host."""
    if jax.process_count() == 1:
        return jax.device_get(tree)

    def value(leaf):  # host values and this process's own arrays are already whole
        if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
            return multihost_utils.process_allgather(leaf, tiled=True)
        return np.asarray(leaf)

    return jax.tree.map(value, tree)
