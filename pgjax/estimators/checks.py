"""Trace-time argument checks shared by every estimator.

Each check names the offending argument, so a wrong call fails before anything is
computed instead of broadcasting to a wrong answer. Every failure is one
:class:`InputError`, one line of the form ::

    pgjax.gae: `values` must have the shape of `rewards` [T, *batch] = (128, 4), got (128,)

that is, ``<function>: `<argument>` <requirement>, got <what was passed>``.

What is checked when, so that a call gives the same answer or the same error eagerly,
under ``jit`` and under ``vmap``:

- shapes, ranks and dtypes are static, so they are checked in every mode, at trace time,
  before anything is compiled. Episode flags and masks must be boolean arrays: a bool
  dtype means the same thing when traced, where a float array's values (a 0.99 discount,
  gymnax's inverted ``info["discount"]``) could not be checked.
- values (γ, λ in [0, 1]; indices in range; positive step sizes) are checked whenever
  they are concrete — Python numbers, numpy arrays, JAX arrays passed to an eager call
  or closed over by a jitted function. A traced value (an argument of a jitted or
  vmapped function, such as an annealed γ) is unknown until run time: where it breaks
  its rule, the outputs it enters are NaN, never a silently wrong number.
"""

from __future__ import annotations

import inspect
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike

_T = TypeVar("_T")


class InputError(ValueError, TypeError):
    """A bad argument to a pgjax estimator: one line naming the function and argument.

    The message reads ``pgjax.<function>: `<argument>` <requirement>, got <value>``; the
    parts are also attributes (``function``, ``argument``, ``problem``). It subclasses
    both ValueError and TypeError, so code that catches either (a wrong shape or value
    is a ValueError by convention, a wrong dtype a TypeError) keeps working.
    """

    def __init__(self, function: str, argument: str | None, problem: str) -> None:
        self.function = function
        self.argument = argument
        self.problem = " ".join(problem.split())  # one line, whatever was passed in
        subject = f"{function}: `{argument}`" if argument else f"{function}:"
        super().__init__(f"{subject} {self.problem}")

    # picklable, e.g. across multiprocessing workers
    def __reduce__(self) -> tuple[type[InputError], tuple[str, str | None, str]]:
        return type(self), (self.function, self.argument, self.problem)


InputError.__module__ = "pgjax"  # tracebacks read "pgjax.InputError: pgjax.gae: …"


def qualified(fn: str) -> str:
    """``pgjax.<fn>`` for a function exported by :mod:`pgjax.estimators`, else `fn`.

    The estimators pass their bare public name (``"gae"``); a name that is not one of
    theirs is kept as it is passed.
    """
    if fn.startswith("pgjax."):
        return fn
    from pgjax.estimators import __all__ as public  # at raise time: no import cycle

    return f"pgjax.{fn}" if fn in public else fn


def error(fn: str, arg: str | None, problem: str) -> InputError:
    """The :class:`InputError` for `arg` of `fn`; ``raise checks.error(...)``."""
    return InputError(qualified(fn), arg, problem)


def _shape_text(shape: tuple[int, ...], layout: str | None) -> str:
    return f"{layout} = {tuple(shape)}" if layout else f"{tuple(shape)}"


def as_array(x: Any, fn: str, arg: str) -> jax.Array:
    """`x` as a JAX array; anything that is not array-like (None, a string, a dict) is
    an :class:`InputError` instead of JAX's message, which names no argument."""
    if x is None or isinstance(x, (str, bytes, dict)):
        raise error(fn, arg, f"must be an array, got {_describe(x)}")
    try:
        if isinstance(x, (np.ndarray, np.generic, bool, int, float, complex)):
            # what jnp.asarray gives (dtype, weak type, uncommitted), without the program
            # jnp.asarray compiles for each new shape and dtype of a numpy input
            return jax.device_put(x)
        return jnp.asarray(x)
    except (TypeError, ValueError) as failure:
        raise error(fn, arg, f"must be an array, got {_describe(x)}") from failure


def _describe(x: object) -> str:
    """`x` for a message, read the same eagerly, under ``jit`` and under ``vmap``: an array
    (a traced one too) by its dtype and shape, as JAX sees them, never by its values or
    its tracer; a container of arrays by its type."""
    if x is None:
        return "None"
    if hasattr(x, "shape") and hasattr(x, "dtype"):
        dtype = jnp.result_type(x)
        return f"{'an' if str(dtype)[0] in 'aeiou' else 'a'} {dtype}{list(x.shape)} array"
    if any(hasattr(leaf, "shape") for leaf in jax.tree_util.tree_leaves(x)):
        return f"a {type(x).__name__}"
    text = repr(x)
    return text if len(text) <= 40 else f"a {type(x).__name__}"


def float_array(
    x: Any, fn: str, arg: str, *, min_rank: int = 0, layout: str | None = None
) -> jax.Array:
    """`x` as an array of a floating dtype with at least `min_rank` axes.

    `layout` (e.g. ``"[*batch, A]"``) names the expected axes in the rank error for
    arrays that are not time-major; by default the message asks for ``[T, *batch]``.
    """
    x = as_array(x, fn, arg)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise error(
            fn,
            arg,
            f"must have a floating dtype, got {x.dtype}; cast it first, e.g. "
            f"{arg}.astype(jnp.float32)",
        )
    if x.ndim < min_rank:
        expected = f"shaped {layout}" if layout else "time-major [T, *batch]"
        axes = "axis" if min_rank == 1 else "axes"
        raise error(
            fn, arg, f"must be {expected} (at least {min_rank} {axes}), got shape {x.shape}"
        )
    return x


def same_shape(
    x: Any,
    like: jax.Array | jax.ShapeDtypeStruct,
    fn: str,
    arg: str,
    like_arg: str,
    *,
    layout: str | None = None,
) -> None:
    """`x` has exactly the shape of `like` (no broadcasting); `layout` names its axes."""
    if tuple(jnp.shape(x)) != tuple(like.shape):
        raise error(
            fn,
            arg,
            f"must have the shape of `{like_arg}` {_shape_text(like.shape, layout)}, got "
            f"{tuple(jnp.shape(x))}",
        )


def concrete_values(x: Any) -> np.ndarray | None:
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


def _boolean(x: jax.Array, fn: str, arg: str, hint: str) -> jax.Array:
    """`x` (already an array) if its dtype is bool, else an :class:`InputError` with `hint`."""
    if x.dtype != jnp.bool_:
        raise error(fn, arg, f"must be a boolean array, got dtype {x.dtype}; {hint}")
    return x


FLAG_HINT = "for an array x of 0/1 numbers pass {arg}=x.astype(bool)"
DISCOUNT_HINT = (
    "; for rlax-style or gymnax discounts (0 at a terminal) pass terminated=(discount == 0) "
    "and gamma=the non-zero discount"
)


def flag_array(
    x: Any, like: jax.Array | jax.ShapeDtypeStruct, fn: str, arg: str, like_arg: str = "rewards"
) -> jax.Array:
    """Per-step episode flags (`terminated`, `truncated`) shaped like `like`, as booleans.

    None means no step is flagged (an all-False array, built here). Anything else must be
    a boolean array of `like`'s shape: a number array is refused in every mode, since
    under ``jit`` its values (0.99, or a discount that is 1 where the episode goes on)
    could not be checked. The hint on `terminated` also says how to translate a discount
    array, the number array most often passed in its place.
    """
    if x is None:
        return jnp.zeros(like.shape, bool)
    array = as_array(x, fn, arg)
    same_shape(array, like, fn, arg, like_arg, layout="[T, *batch]")
    hint = FLAG_HINT.format(arg=arg) + (DISCOUNT_HINT if arg == "terminated" else "")
    return _boolean(array, fn, arg, hint)


def poison_if_outside(x: jax.Array, inside: jax.Array) -> jax.Array:
    """`x` where `inside`, NaN elsewhere: a traced value that breaks its rule."""
    return jnp.where(inside, x, jnp.array(jnp.nan, x.dtype))


def unit_interval(
    x: Any, like: jax.Array | jax.ShapeDtypeStruct, fn: str, arg: str, like_arg: str = "rewards"
) -> jax.Array:
    """γ or λ: a scalar or a per-step array shaped like `like`, inside [0, 1].

    Returned in `like`'s dtype so that float64 inputs stay float64 and float32 inputs
    are not promoted by a float64 coefficient.
    """
    array = as_array(x, fn, arg)
    if array.ndim != 0 and array.shape != like.shape:
        raise error(
            fn,
            arg,
            f"must be a scalar or per-step with the shape of `{like_arg}` "
            f"{_shape_text(like.shape, '[T, *batch]')}, got {array.shape}",
        )
    if not (jnp.issubdtype(array.dtype, jnp.floating) or jnp.issubdtype(array.dtype, jnp.integer)):
        raise error(fn, arg, f"must be a real number, got dtype {array.dtype}")
    concrete = concrete_values(x)
    if (
        concrete is not None
        and concrete.size
        and not (np.all(concrete >= 0) and np.all(concrete <= 1))
    ):
        got = (
            f"{concrete.item():g}"
            if concrete.size == 1
            else f"values in [{concrete.min():g}, {concrete.max():g}]"
        )
        raise error(fn, arg, f"must lie in [0, 1], got {got}")
    array = array.astype(like.dtype)
    if concrete is None:
        array = poison_if_outside(array, (array >= 0) & (array <= 1))
    return array


def positive_int(n: Any, fn: str, arg: str) -> int:
    """A static Python integer ≥ 1 (it sets the shape of the computation)."""
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)):
        raise error(fn, arg, f"must be a Python int (static), got {_describe(n)}")
    if n < 1:
        raise error(fn, arg, f"must be at least 1, got {n}")
    return int(n)


def optional_mask(
    mask: Any,
    like: jax.Array | jax.ShapeDtypeStruct,
    fn: str,
    arg: str = "mask",
    *,
    like_arg: str | None = None,
) -> jax.Array:
    """A validity mask shaped like `like`, a boolean array; None means every entry is valid.

    `like_arg` names the masked argument in the shape error (``returns``); without it the
    message says "the masked array".

    Like the episode flags, a number array is refused in every mode: masks select, they
    do not weigh, and a traced 0.5 could not be told from a 1.
    """
    if mask is None:
        return jnp.ones(like.shape, dtype=bool)
    array = as_array(mask, fn, arg)
    if tuple(array.shape) != tuple(like.shape):
        named = f"`{like_arg}`" if like_arg else "the masked array"
        raise error(
            fn, arg, f"must have the shape of {named} {tuple(like.shape)}, got {tuple(array.shape)}"
        )
    return _boolean(array, fn, arg, FLAG_HINT.format(arg=arg))


def integer_array(x: Any, fn: str, arg: str, *, size: int | None = None) -> jax.Array:
    """`x` as an array of an integer dtype (actions, indices; booleans are refused).

    With `size`, every value must lie in [0, size); that is checked whenever the values
    are concrete, since under ``jit`` an out-of-range index would silently gather NaN.
    """
    array = as_array(x, fn, arg)
    if not jnp.issubdtype(array.dtype, jnp.integer):
        raise error(
            fn,
            arg,
            f"must have an integer dtype, got {array.dtype}; cast it first, e.g. "
            f"{arg}.astype(jnp.int32)",
        )
    concrete = concrete_values(x) if size is not None else None
    if concrete is not None and concrete.size and (concrete.min() < 0 or concrete.max() >= size):
        raise error(
            fn, arg, f"must lie in [0, {size}), got values in [{concrete.min()}, {concrete.max()}]"
        )
    return array


def scalar_above(
    x: Any, bound: float, fn: str, arg: str, dtype: DTypeLike, *, inclusive: bool = False
) -> jax.Array:
    """A real scalar > `bound` (≥ with `inclusive`), checked when concrete, in `dtype`.

    A traced value (e.g. an annealed clip ε or an adaptive KL coefficient inside a
    training loop) is checked at run time like γ and λ in :func:`unit_interval`: outside
    its bound it is NaN.
    """
    array = as_array(x, fn, arg)
    if array.ndim != 0:
        raise error(fn, arg, f"must be a scalar, got shape {array.shape}")
    if not (jnp.issubdtype(array.dtype, jnp.floating) or jnp.issubdtype(array.dtype, jnp.integer)):
        raise error(fn, arg, f"must be a real number, got dtype {array.dtype}")
    concrete = concrete_values(x)
    if concrete is not None and not (concrete >= bound if inclusive else concrete > bound):
        relation = "at least" if inclusive else "greater than"
        raise error(fn, arg, f"must be {relation} {bound}, got {concrete}")
    array = array.astype(dtype)
    if concrete is None:
        array = poison_if_outside(array, array >= bound if inclusive else array > bound)
    return array


def scalar_between(
    x: Any, low: float, high: float, fn: str, arg: str, dtype: DTypeLike
) -> jax.Array:
    """A real scalar in the open interval (`low`, `high`), checked when concrete, in `dtype`.

    A traced value outside it is NaN, as in :func:`scalar_above`.
    """
    array = as_array(x, fn, arg)
    if array.ndim != 0:
        raise error(fn, arg, f"must be a scalar, got shape {array.shape}")
    if not (jnp.issubdtype(array.dtype, jnp.floating) or jnp.issubdtype(array.dtype, jnp.integer)):
        raise error(fn, arg, f"must be a real number, got dtype {array.dtype}")
    concrete = concrete_values(x)
    if concrete is not None and not (low < concrete < high):
        raise error(fn, arg, f"must lie in ({low:g}, {high:g}), got {concrete}")
    array = array.astype(dtype)
    if concrete is None:
        array = poison_if_outside(array, (array > low) & (array < high))
    return array


def one_of(x: _T, options: tuple[_T, ...], fn: str, arg: str) -> _T:
    """A static choice among `options` (a string switch such as a reduction rule)."""
    if x not in options:
        raise error(fn, arg, f"must be one of {options}, got {x!r}")
    return x


def callable_taking(f: object, num_args: int, fn: str, arg: str, call: str) -> None:
    """`f` must be callable with `num_args` positional arguments, as `call` shows.

    Checked before `f` is ever called or traced: with ``inspect.signature(f).bind`` on
    `num_args` placeholders, so a missing or extra parameter, or one that is
    keyword-only, is an :class:`InputError` naming `arg` and the expected call. A
    callable whose signature cannot be read (some builtins and C extensions) is
    accepted. Arity is all it can see: a function of the right arity that reads its
    arguments in another order is not detected.
    """
    if not callable(f):
        raise error(fn, arg, f"must be callable as {call}, got {_describe(f)}")
    try:
        signature = inspect.signature(f)
    except (TypeError, ValueError):
        return
    try:
        signature.bind(*range(num_args))
    except TypeError:
        raise error(
            fn, arg, f"must be callable as {call}, got a callable of signature {signature}"
        ) from None
