"""Trace-time argument checks shared by every estimator.

Each check names the offending argument, so a wrong call fails before anything is
computed instead of broadcasting to a wrong answer. Shapes and dtypes are static under
``jit``; numeric ranges (γ, λ) are checked whenever the value is concrete (a Python
number or a non-traced array), which is how they are normally passed.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np


def _name(fn: str, arg: str) -> str:
    return f"{fn}: `{arg}`"


def float_array(x, fn: str, arg: str, *, min_rank: int = 0, layout: str | None = None) -> jax.Array:
    """`x` as an array of a floating dtype with at least `min_rank` axes.

    `layout` (e.g. ``"[*batch, A]"``) names the expected axes in the rank error for
    arrays that are not time-major; by default the message asks for ``[T, *batch]``.
    """
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise TypeError(
            f"{_name(fn, arg)} must have a floating dtype, got {x.dtype}; "
            f"cast it first, e.g. {arg}.astype(jnp.float32)"
        )
    if x.ndim < min_rank:
        if layout is None:
            raise ValueError(
                f"{_name(fn, arg)} must be time-major with at least {min_rank} axis "
                f"([T, *batch]), got shape {x.shape}"
            )
        raise ValueError(
            f"{_name(fn, arg)} must be shaped {layout} (at least {min_rank} axes), "
            f"got shape {x.shape}"
        )
    return x


def same_shape(x, like: jax.Array, fn: str, arg: str, like_arg: str) -> None:
    """`x` has exactly the shape of `like` (no broadcasting)."""
    chex.assert_shape(
        x,
        like.shape,
        custom_message=(
            f"{_name(fn, arg)} must have the shape of `{like_arg}` {like.shape}, got "
            f"{jnp.shape(x)}"
        ),
    )


def flag_array(x, like: jax.Array, fn: str, arg: str, like_arg: str = "rewards") -> jax.Array:
    """A per-step boolean flag array shaped like `like`; nonzero numbers mean True."""
    x = jnp.asarray(x)
    same_shape(x, like, fn, arg, like_arg)
    if x.dtype == jnp.bool_:
        return x
    if not (jnp.issubdtype(x.dtype, jnp.integer) or jnp.issubdtype(x.dtype, jnp.floating)):
        raise TypeError(f"{_name(fn, arg)} must be boolean or numeric, got {x.dtype}")
    return x != 0


def concrete_values(x):
    """`x` as a numpy array, or None when it is traced (unknown until run time).

    numpy, not jnp: inside a ``jit`` trace every jnp operation is staged, even on a
    constant, so only numpy can look at a concrete value at trace time. (numpy is a
    dependency of jax itself; the estimator layer adds no other.)
    """
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x)
    except Exception:  # an abstract value that is not a Tracer subclass
        return None


def unit_interval(x, like: jax.Array, fn: str, arg: str, like_arg: str = "rewards") -> jax.Array:
    """γ or λ: a scalar or a per-step array shaped like `like`, inside [0, 1].

    Returned in `like`'s dtype so that float64 inputs stay float64 and float32 inputs
    are not promoted by a float64 coefficient.
    """
    concrete = concrete_values(x)
    if concrete is not None and concrete.size and not (
        np.all(concrete >= 0) and np.all(concrete <= 1)
    ):
        raise ValueError(
            f"{_name(fn, arg)} must lie in [0, 1], got values in "
            f"[{concrete.min()}, {concrete.max()}]"
        )
    x = jnp.asarray(x)
    if x.ndim != 0:
        chex.assert_shape(
            x,
            like.shape,
            custom_message=(
                f"{_name(fn, arg)} must be a scalar or per-step with the shape of "
                f"`{like_arg}` {like.shape}, got {x.shape}"
            ),
        )
    if not (jnp.issubdtype(x.dtype, jnp.floating) or jnp.issubdtype(x.dtype, jnp.integer)):
        raise TypeError(f"{_name(fn, arg)} must be a real number, got {x.dtype}")
    return x.astype(like.dtype)


def positive_int(n, fn: str, arg: str) -> int:
    """A static Python integer ≥ 1 (it sets the shape of the computation)."""
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)):
        raise TypeError(f"{_name(fn, arg)} must be a Python int (static), got {n!r}")
    if n < 1:
        raise ValueError(f"{_name(fn, arg)} must be at least 1, got {n}")
    return int(n)


def optional_mask(mask, like: jax.Array, fn: str, arg: str = "mask") -> jax.Array:
    """A validity mask shaped like `like` as booleans; None means every entry is valid."""
    if mask is None:
        return jnp.ones(like.shape, dtype=bool)
    mask = jnp.asarray(mask)
    same_shape(mask, like, fn, arg, "the masked array")
    return mask if mask.dtype == jnp.bool_ else mask != 0


def integer_array(x, fn: str, arg: str, *, size: int | None = None) -> jax.Array:
    """`x` as an array of an integer dtype (actions, indices; booleans are refused).

    With `size`, every value must lie in [0, size); that is checked whenever the values
    are concrete, since under ``jit`` an out-of-range index would silently gather NaN.
    """
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.integer):
        raise TypeError(
            f"{_name(fn, arg)} must have an integer dtype, got {x.dtype}; "
            f"cast it first, e.g. {arg}.astype(jnp.int32)"
        )
    concrete = concrete_values(x) if size is not None else None
    if concrete is not None and concrete.size and (concrete.min() < 0 or concrete.max() >= size):
        raise ValueError(
            f"{_name(fn, arg)} must lie in [0, {size}), got values in "
            f"[{concrete.min()}, {concrete.max()}]"
        )
    return x


def scalar_above(
    x, bound: float, fn: str, arg: str, dtype, *, inclusive: bool = False
) -> jax.Array:
    """A real scalar > `bound` (≥ with `inclusive`), checked when concrete, in `dtype`.

    A traced value (e.g. an annealed clip ε or an adaptive KL coefficient inside a
    training loop) passes unchecked, like γ and λ in :func:`unit_interval`.
    """
    array = jnp.asarray(x)
    if array.ndim != 0:
        raise ValueError(f"{_name(fn, arg)} must be a scalar, got shape {array.shape}")
    if not (jnp.issubdtype(array.dtype, jnp.floating) or jnp.issubdtype(array.dtype, jnp.integer)):
        raise TypeError(f"{_name(fn, arg)} must be a real number, got {array.dtype}")
    concrete = concrete_values(x)
    if concrete is not None and not (concrete >= bound if inclusive else concrete > bound):
        relation = "at least" if inclusive else "greater than"
        raise ValueError(f"{_name(fn, arg)} must be {relation} {bound}, got {concrete}")
    return array.astype(dtype)


def one_of(x, options: tuple, fn: str, arg: str):
    """A static choice among `options` (a string switch such as a reduction rule)."""
    if x not in options:
        raise ValueError(f"{_name(fn, arg)} must be one of {options}, got {x!r}")
    return x
