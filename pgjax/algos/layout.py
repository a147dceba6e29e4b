"""How a loop's arrays lie over a device mesh: the env axis, annotated where it is made.

Training over many devices (:mod:`pgjax.runs.sharding`) uses a mesh with the axes
``("seeds", "envs")``. The loops only annotate: :func:`shard_envs` lays out the leading
env axis of the running environments and the time-major ``[T, N]`` rollout
(:mod:`pgjax.algos.rollout` calls it), and the population axis of ES and CEM
(:mod:`pgjax.algos.population`). Parameters and optimiser state stay replicated. Losses
are means over the env batch, so XLA's SPMD partitioner has each device differentiate
its own share and adds the partial gradients with an all-reduce (the collective behind
``jax.lax.psum``). Without a mesh in context :func:`shard_envs` does nothing, so a loop
run with ``jax.jit(jax.vmap(trainer))`` is the unannotated program.
"""

from __future__ import annotations

from typing import TypeVar

import jax
from jax.sharding import PartitionSpec as P

_T = TypeVar("_T")  # a pytree, returned with the same structure

SEED_AXIS = "seeds"
ENV_AXIS = "envs"


class ShardingError(ValueError):
    """A batch that does not divide over the mesh axis it is laid out on."""


def shard_envs(tree: _T, axis: int = 0) -> _T:
    """`tree` with axis `axis` of every leaf laid out over the context mesh's envs axis.

    A no-op outside a mesh (``jax.set_mesh``, as :func:`train` sets) or when the envs
    axis has one device. Under ``vmap(..., spmd_axis_name="seeds")`` the vmapped seed
    axis is laid out over the seeds axis as well.
    """
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty or ENV_AXIS not in mesh.axis_names or mesh.shape[ENV_AXIS] == 1:
        return tree
    shards = mesh.shape[ENV_AXIS]
    spec = P(*([None] * axis), ENV_AXIS)

    def constrain(leaf):
        if leaf.shape[axis] % shards:
            raise ShardingError(
                f"the env batch ({leaf.shape[axis]} environments or population members, "
                f"num_envs or population_size) must be divisible by the mesh's "
                f"{shards} '{ENV_AXIS}' devices"
            )
        return jax.lax.with_sharding_constraint(leaf, spec)

    return jax.tree.map(constrain, tree)
