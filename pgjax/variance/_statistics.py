"""Comparing gradient estimators: bias, variance, signal-to-noise and alignment, with errors.

An estimator is a function ``estimate(key, θ, n) -> gradient pytree`` built from n
episodes (or n state-action samples); `n` is a static Python int. :func:`compare` draws
``repeats`` independent estimates of each estimator at each sample size n — vmapped over
the repeats and jitted — and summarises them against a reference gradient g* (exact,
from :mod:`pgjax.exact`, or a very-large-sample mean):

=====================  =====================================================================
``mean``               ḡ = (1/R) Σᵣ gᵣ, per component
``bias``, ``bias_norm``  ḡ − g* and ‖ḡ − g*‖
``variance``           per-component sample variance (1/(R − 1)) Σᵣ (gᵣ − ḡ)²
``trace``              tr Cov[g] = Σₖ varianceₖ = E‖g − E g‖²
``snr``                ‖ḡ‖ / √tr Cov[g] — the signal-to-noise ratio of Roberts & Tedrake
                       (2009), the mean's length in units of the noise
``cosine``             mean over repeats of cos(gᵣ, g*) — Ilyas et al. (2020), "A Closer
                       Look at Deep Policy Gradients"
``cosine_between``     mean over pairs r ≠ r′ of cos(gᵣ, gᵣ′): how well two independent
                       estimates agree, needing no reference
``mse``                (1/R) Σᵣ ‖gᵣ − g*‖² = ‖bias‖² + trace (up to the 1/R vs 1/(R−1))
=====================  =====================================================================

Every scalar and per-component figure comes with a standard error (``<name>_se``): from
the sample itself where the statistic is a mean over repeats (cosine, trace, mse), and
otherwise by the bootstrap over repeats (``bootstrap`` resamples with a fixed key, leaving
out the resamples that drew a single repeat, which have no spread). Two repeats give no
error of a spread: at R = 2 the errors of ``variance``, ``trace``, ``snr``,
``cosine_between`` and ``bias_norm`` are NaN (they would be 0); three repeats are the
fewest for all of them.
Without a reference the reference-based figures are omitted.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from pgjax._typing import PyTree

__all__ = ["Family", "compare", "estimate_repeats", "large_sample_reference", "statistics"]

_TINY = 1e-30
REPEAT_BATCH_SAMPLES = 1024
BOOTSTRAP_BATCH_ELEMENTS = 1 << 24
# figures whose standard error two repeats cannot give (NaN at R = 2); the others, means
# over repeats of independent values (mean, bias, cosine, mse), have theirs from R = 2
_NO_ERROR_FROM_TWO = ("variance", "trace", "snr", "cosine_between", "bias_norm")


class Family(NamedTuple):
    """Several estimators computed from the same samples in one call.

    ``estimate(key, θ, n) -> {name: gradient}`` for every name in `names`: the samples
    are drawn once per repeat and shared, which is both cheaper and a comparison under
    common random numbers.
    """

    estimate: Callable
    names: tuple[str, ...]


def _cosine_rows(a: jax.Array, b: jax.Array) -> jax.Array:
    """cos between each row of `a` and the vector (or matching row of) `b`."""
    dot = jnp.sum(a * b, axis=-1)
    norms = jnp.linalg.norm(a, axis=-1) * jnp.linalg.norm(b, axis=-1)
    return dot / jnp.maximum(norms, _TINY)


def _point_statistics(estimates: jax.Array, reference: jax.Array | None) -> dict:
    """The statistics of one set of repeats ``[R, D]`` (no errors).

    Counts enter as Python floats, never as integers: R(R − 1) overflows int32 from
    R = 46 341 (and a Python int above 2³¹ cannot even be passed to a float32
    computation), and a float keeps the estimates' dtype in float64 mode too.
    """
    r = float(estimates.shape[0])
    mean = jnp.mean(estimates, axis=0)
    centred = estimates - mean
    variance = jnp.sum(centred**2, axis=0) / (r - 1.0)
    trace = jnp.sum(variance)
    units = estimates / jnp.maximum(jnp.linalg.norm(estimates, axis=1, keepdims=True), _TINY)
    # mean over ordered pairs r ≠ r′ of uᵣ·uᵣ′ = (‖Σ uᵣ‖² − Σ ‖uᵣ‖²) / (R(R − 1)), written
    # with means so that nothing grows with R: (R‖ū‖² − mean ‖uᵣ‖²) / (R − 1)
    mean_unit = jnp.mean(units, axis=0)
    mean_square = jnp.mean(jnp.sum(units * units, axis=1))
    out = {
        "mean": mean,
        "variance": variance,
        "trace": trace,
        "snr": jnp.linalg.norm(mean) / jnp.sqrt(jnp.maximum(trace, _TINY)),
        "cosine_between": (r * (mean_unit @ mean_unit) - mean_square) / (r - 1.0),
    }
    if reference is not None:
        bias = mean - reference
        out.update(
            bias=bias,
            bias_norm=jnp.linalg.norm(bias),
            cosine=jnp.mean(_cosine_rows(estimates, reference)),
            mse=jnp.mean(jnp.sum((estimates - reference) ** 2, axis=1)),
        )
    return out


def statistics(
    estimates: jax.typing.ArrayLike,
    reference: jax.typing.ArrayLike | None = None,
    *,
    bootstrap: int = 200,
    key: jax.Array | None = None,
) -> dict[str, jax.Array]:
    """Every figure of the module table, and its standard error, from repeats ``[R, D]``.

    Args:
      estimates: R ≥ 2 independent estimates, flat ``[R, D]`` (R ≥ 3 for every error).
      reference: optional g*, ``[D]``.
      bootstrap: resamples for the bootstrap errors.
      key: the bootstrap's PRNG key (fixed by default, so reports are reproducible).

    Returns:
      A dict of arrays: each statistic, and ``<name>_se`` for each.
    """
    estimates = jnp.asarray(estimates)
    if estimates.ndim != 2 or estimates.shape[0] < 2:
        raise ValueError(
            f"statistics: `estimates` must be [R, D] with R ≥ 2 repeats, got "
            f"shape {estimates.shape}"
        )
    if not jnp.issubdtype(estimates.dtype, jnp.floating):
        raise TypeError(f"statistics: `estimates` must be floating, got {estimates.dtype}")
    if reference is not None:
        reference = jnp.asarray(reference, estimates.dtype)
        if reference.shape != estimates.shape[1:]:
            raise ValueError(
                f"statistics: `reference` must be shaped [D] = "
                f"{estimates.shape[1:]}, got {reference.shape}"
            )
    key = jax.random.key(0) if key is None else key
    return _statistics_with_errors(estimates, reference, key, bootstrap)


@functools.partial(jax.jit, static_argnums=3)
def _statistics_with_errors(
    estimates: jax.Array, reference: jax.Array | None, key: jax.Array, bootstrap: int
) -> dict:
    """:func:`statistics` after its checks: one compiled program, not op-by-op dispatch."""
    r, dim = estimates.shape
    out = _point_statistics(estimates, reference)
    resamples = jax.random.randint(key, (bootstrap, r), 0, r)
    # resamples in batches of about BOOTSTRAP_BATCH_ELEMENTS gathered entries, so that
    # memory stays bounded however many repeats (vmapping all of them gathers B·R·D)
    batch = max(1, min(bootstrap, BOOTSTRAP_BATCH_ELEMENTS // max(1, r * dim)))
    boot = jax.lax.map(
        lambda idx: _point_statistics(estimates[idx], reference), resamples, batch_size=batch
    )
    # A resample that drew one repeat R times has no spread: its trace is 0 and its SNR
    # ‖ḡ‖/√0 is no number (with few repeats, R = 4, one resample in 64). Such resamples
    # are left out of every bootstrap error: the bootstrap conditioned on ≥ 2 distinct
    # repeats. With R ≥ 10 none is drawn in practice: the plain bootstrap, to rounding.
    spread = jnp.any(resamples != resamples[:, :1], axis=1)
    kept = jnp.maximum(jnp.sum(spread), 2).astype(estimates.dtype)
    for name, values in boot.items():
        weight = spread.reshape((-1,) + (1,) * (values.ndim - 1))
        centre = jnp.sum(jnp.where(weight, values, 0.0), axis=0) / kept
        squares = jnp.where(weight, (values - centre) ** 2, 0.0)
        out[f"{name}_se"] = jnp.sqrt(jnp.sum(squares, axis=0) / (kept - 1.0))
    # means over repeats: the plain standard error of a mean is exact and cheaper
    root_r = math.sqrt(r)  # a Python float: no integer to overflow, no float64 upcast
    out["mean_se"] = jnp.std(estimates, axis=0, ddof=1) / root_r
    centred_sq = jnp.sum((estimates - out["mean"]) ** 2, axis=1)
    out["trace_se"] = jnp.std(centred_sq, ddof=1) / root_r
    if reference is not None:
        out["bias_se"] = out["mean_se"]
        out["cosine_se"] = jnp.std(_cosine_rows(estimates, reference), ddof=1) / root_r
        out["mse_se"] = jnp.std(jnp.sum((estimates - reference) ** 2, axis=1), ddof=1) / root_r
    if r == 2:
        # Two repeats have one degree of freedom, spent on the variance itself: every
        # resample with spread holds the same two repeats, and both centred squares are
        # ‖g₁ − g₂‖²/4, so these errors would come out 0 — a claim of certainty. No number.
        for name in _NO_ERROR_FROM_TWO:
            if f"{name}_se" in out:
                out[f"{name}_se"] = jnp.full_like(out[f"{name}_se"], jnp.nan)
    return out


def _flat_repeats(
    estimate: Callable,
    params: PyTree,
    num_samples: int,
    repeats: int,
    key: jax.Array,
    names: tuple[str, ...] | None,
) -> dict:
    """{name: [repeats, D]} of `estimate` (one name, or a family's names), vmapped, jitted."""
    flat_params, _ = ravel_pytree(params)

    def flat(gradient):
        vector, _ = ravel_pytree(gradient)
        if vector.shape != flat_params.shape:
            raise ValueError(
                f"an estimator returned {vector.size} gradient components for "
                f"{flat_params.size} parameters; it must return a pytree shaped like θ"
            )
        return vector

    def one(k):
        out = estimate(k, params, num_samples)
        if names is None:
            return {None: flat(out)}
        missing = set(names) - set(out)
        if missing:
            raise ValueError(f"a Family's estimate returned no {sorted(missing)}")
        return {name: flat(out[name]) for name in names}

    # Repeats in batches of about REPEAT_BATCH_SAMPLES samples: all repeats at once make
    # arrays of repeats × n × T that spill out of cache; one at a time pays per-op
    # overhead on small n (see benchmarks/variance.py).
    batch = max(1, min(repeats, REPEAT_BATCH_SAMPLES // num_samples))
    return jax.jit(lambda keys: jax.lax.map(one, keys, batch_size=batch))(
        jax.random.split(key, repeats)
    )


def estimate_repeats(
    estimate: Callable, params: PyTree, num_samples: int, repeats: int, key: jax.Array
) -> jax.Array:
    """``[repeats, D]``: independent flat estimates ``estimate(keyᵣ, θ, n)``, vmapped, jitted."""
    return _flat_repeats(estimate, params, num_samples, repeats, key, None)[None]


def large_sample_reference(
    estimate: Callable, params: PyTree, *, num_samples: int, repeats: int, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """``(mean, standard error)`` of `repeats` estimates from `num_samples` samples each.

    With an unbiased estimator this is the reference of Ilyas et al. (2020) for
    environments without an exact gradient: the mean of repeats × num_samples samples
    (millions), flat ``[D]``. Its standard error says how far from the truth it may be.
    """
    estimates = estimate_repeats(estimate, params, num_samples, repeats, key)
    return (jnp.mean(estimates, axis=0), jnp.std(estimates, axis=0, ddof=1) / math.sqrt(repeats))


def compare(
    estimators: Mapping[str, Callable | Family],
    params: PyTree,
    *,
    num_samples: int | Sequence[int],
    repeats: int,
    key: jax.Array,
    reference: PyTree = None,
    bootstrap: int = 200,
    on_progress: Callable[[str, int], None] | None = None,
) -> dict:
    """Statistics of every estimator at every sample size.

    Args:
      estimators: name -> ``estimate(key, θ, n) -> gradient pytree``, or -> a
        :class:`Family` (reported under its members' names).
      params: θ, the point where the gradients are compared.
      num_samples: one n or several (a curve over sample sizes).
      repeats: R independent estimates per estimator and n.
      key: PRNG key; every estimator gets the same repeat keys (common random numbers,
        so differences between estimators are not sampling luck of different keys).
      reference: optional g* as a pytree like θ (or flat ``[D]``).
      bootstrap: resamples for the bootstrap errors.
      on_progress: called as ``on_progress(name, n)`` on the host after each estimator
        (or family) is done at each n, e.g. to report progress of a long comparison.

    Returns:
      ``{name: {"num_samples": [n…], "<statistic>": [value at each n], …}}`` with numpy
      arrays, the per-n values stacked along the first axis.
    """
    sizes = [num_samples] if isinstance(num_samples, int) else list(num_samples)
    if not sizes or any(not isinstance(n, int) or n < 1 for n in sizes):
        raise ValueError(f"compare: `num_samples` must be positive ints, got {num_samples!r}")
    if repeats < 2:
        raise ValueError(f"compare: `repeats` must be at least 2, got {repeats}")
    flat_reference = None if reference is None else ravel_pytree(reference)[0]
    rows: dict[str, list] = {}
    for name, estimate in estimators.items():
        for n in sizes:
            if isinstance(estimate, Family):
                repeated = _flat_repeats(estimate.estimate, params, n, repeats, key, estimate.names)
            else:
                repeated = {name: estimate_repeats(estimate, params, n, repeats, key)}
            for member, estimates in repeated.items():
                rows.setdefault(member, []).append(
                    statistics(estimates, flat_reference, bootstrap=bootstrap)
                )
            if on_progress is not None:
                on_progress(name, n)
    return {
        member: {
            "num_samples": np.asarray(sizes),
            **{
                stat: np.stack([np.asarray(row[stat]) for row in member_rows])
                for stat in member_rows[0]
            },
        }
        for member, member_rows in rows.items()
    }
