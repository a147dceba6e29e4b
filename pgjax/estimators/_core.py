"""The pieces every return and advantage estimator is built from.

Argument validation into one :class:`Episodes` record, and the scan over time that
returns, λ-returns, GAE, importance ratios and per-episode quantities are built on.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from pgjax.estimators import checks


def scan_over_time(
    update: Callable[..., jax.Array], init: jax.Array, *, reverse: bool, **inputs: ArrayLike
) -> jax.Array:
    """yₜ = update(yₜ₊₁, **inputsₜ) (``reverse=True``, y_T = init), or with yₜ₋₁ forwards.

    Array inputs (``[T, *batch]``) are scanned over axis 0 and reach `update` one step
    (``[*batch]``) at a time; scalar inputs are passed as they are. The carry is the
    whole batch row, so any trailing batch shape works without vmap. Every per-step
    computation stays inside `update`, where XLA fuses it with the recurrence, instead of
    being precomputed into coefficient arrays, which would cost an extra pass over memory
    and an extra kernel (the alternatives' timings: ``benchmarks/README.md``, section
    ``estimators.py``). `init` is ``[*batch]``.

    `update` must be a module-level function (no closure over arrays): the scan is one
    jitted program keyed on it, so an eager call at shapes seen before runs the program
    compiled the first time instead of tracing and compiling the scan again (≈0.2 s per
    call otherwise); under an outer ``jit`` it is inlined, the same program as before.
    """
    if getattr(update, "__closure__", None):  # a closure: a new program, kept, every call
        raise TypeError(f"scan_over_time: `update` must be a module-level function, got {update}")
    per_step = {k: v for k, v in inputs.items() if jnp.ndim(v) > 0}
    constant = {k: v for k, v in inputs.items() if jnp.ndim(v) == 0}
    return _scan(update, init, per_step, constant, reverse=reverse)


@functools.partial(jax.jit, static_argnames=("update", "reverse"))
def _scan(
    update: Callable[..., jax.Array],
    init: jax.Array,
    per_step: dict[str, jax.Array],
    constant: dict[str, jax.Array],
    *,
    reverse: bool,
) -> jax.Array:
    def step(carry, x):
        y = update(carry, **constant, **x)
        return y, y

    _, ys = jax.lax.scan(step, init, per_step, reverse=reverse)
    return ys


class Episodes(NamedTuple):
    """Validated per-step inputs shared by the estimators."""

    rewards: jax.Array
    terminated: jax.Array  # bool
    truncated: jax.Array  # bool
    gamma: jax.Array  # scalar or [T, *batch], rewards' dtype

    @property
    def continuing(self) -> jax.Array:
        """γₜ(1 − terminatedₜ): the weight of anything valued at sₜ₊₁."""
        return self.gamma * (~self.terminated).astype(self.rewards.dtype)


def episodes(
    fn: str,
    rewards: ArrayLike,
    terminated: ArrayLike | None,
    truncated: ArrayLike | None,
    gamma: ArrayLike,
    *value_arrays: tuple[str, ArrayLike | None],
) -> tuple[Episodes, list[Any]]:
    """Checks the common arguments; returns the episodes and value arrays in one dtype.

    `value_arrays` are (name, array or None) pairs that must be float and shaped like
    `rewards`; all floats are promoted to a common dtype. `terminated` and `truncated`
    may be None (no step flagged); see :func:`pgjax.estimators.checks.flag_array`.
    The value arrays come back in their order, each a ``jax.Array`` or None where None
    was passed (typed ``Any``: callers that require one check it with :func:`require`,
    which a type checker cannot follow).
    """
    rewards = checks.float_array(rewards, fn, "rewards", min_rank=1)
    arrays = []
    for name, array in value_arrays:
        if array is not None:
            array = checks.float_array(array, fn, name)
            checks.same_shape(array, rewards, fn, name, "rewards", layout="[T, *batch]")
        arrays.append(array)
    dtype = jnp.result_type(rewards, *[x for x in arrays if x is not None])
    rewards = rewards.astype(dtype)
    arrays = [None if x is None else x.astype(dtype) for x in arrays]
    ep = Episodes(
        rewards=rewards,
        terminated=checks.flag_array(terminated, rewards, fn, "terminated"),
        truncated=checks.flag_array(truncated, rewards, fn, "truncated"),
        gamma=checks.unit_interval(gamma, rewards, fn, "gamma"),
    )
    return ep, arrays


def stop(x: jax.Array, enabled: bool) -> jax.Array:
    """`x` under stop_gradient when `enabled` (``not differentiate_targets``)."""
    return jax.lax.stop_gradient(x) if enabled else x


def episode_starts(done: jax.Array) -> jax.Array:
    """startₜ: step t begins an episode (t = 0, or the previous step ended one)."""
    return jnp.concatenate([jnp.ones_like(done[:1]), done[:-1]], axis=0)


def require(x: object, fn: str, arg: str) -> None:
    """A required array argument was passed as None."""
    if x is None:
        raise checks.error(fn, arg, "is required")


def mean_over_valid(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Σ mᵢxᵢ / Σ mᵢ over the valid entries; 0 (and a zero gradient) when none is valid."""
    count = jnp.maximum(jnp.sum(mask), 1).astype(x.dtype)
    return jnp.sum(jnp.where(mask, x, jnp.zeros((), x.dtype))) / count
