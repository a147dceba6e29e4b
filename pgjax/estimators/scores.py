"""Score functions ∇θ log πθ(a|s) and the score-function (likelihood-ratio) gradient estimator.

- Closed forms for the two linear-feature policies of Silver's lecture 7: the softmax policy
  πθ(a|s) ∝ exp(φ(s, a)ᵀθ), whose score is φ(s, a) − E_πθ[φ(s, ·)], and the Gaussian
  policy a ~ N(φ(s)ᵀθ, σ²), whose score is (a − μ(s))φ(s)/σ².
- Per-sample scores of any log-probability by autodiff, for any parameter pytree (the
  input of Fisher matrices, optimal baselines and per-sample variance estimates).
- The generic estimator ∇θ E_{x∼p(x;θ)}[f(x)] = E[(f(x) − b)∇θ log p(x; θ)] for a
  black-box f, usable outside RL.

References: Williams (1992), "Simple statistical gradient-following algorithms for
connectionist reinforcement learning" (REINFORCE, the likelihood-ratio estimator and its
baseline); Sutton & Barto (2018), 13.2–13.4 and 13.7; Silver, UCL RL course (2015),
lecture 7 "Policy Gradient" ("Softmax Policy", "Gaussian Policy": their scores);
Mohamed, Rosca, Figurnov & Mnih (2020), "Monte Carlo Gradient Estimation in Machine
Learning", section 4 (score-function estimator, control variates); Kool, van Hoof &
Welling (2019), "Buy 4 REINFORCE Samples, Get a Baseline for Free!"
(leave-one-out baseline).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from pgjax._typing import PyTree
from pgjax.estimators import checks

__all__ = [
    "GaussianLinearScore",
    "ScoreFunctionEstimate",
    "gaussian_linear_score",
    "per_sample_scores",
    "score_function_gradient",
    "softmax_linear_score",
]


def _shape(shape: tuple[int, ...]) -> jax.ShapeDtypeStruct:
    """A stand-in with just a shape, for the shape checks of `checks.same_shape`."""
    return jax.ShapeDtypeStruct(shape, jnp.float32)


def softmax_linear_score(theta: ArrayLike, features: ArrayLike, actions: ArrayLike) -> jax.Array:
    """∇θ log πθ(a|s) = φ(s, a) − Σ_b πθ(b|s) φ(s, b) for πθ(a|s) ∝ exp(φ(s, a)ᵀθ).

    Args:
      theta: ``[D]`` floats, θ.
      features: ``[*batch, A, D]`` floats, φ(s, b) for every action b of each state.
      actions: ``[*batch]`` integers in [0, A) (checked when concrete), the actions a.

    Returns:
      The scores, ``[*batch, D]`` in the common floating dtype.
    """
    fn = "softmax_linear_score"
    features = checks.float_array(features, fn, "features", min_rank=2, layout="[*batch, A, D]")
    theta = checks.float_array(theta, fn, "theta")
    checks.same_shape(theta, _shape(features.shape[-1:]), fn, "theta", "features[..., 0, :]")
    actions = checks.integer_array(actions, fn, "actions", size=features.shape[-2])
    checks.same_shape(actions, _shape(features.shape[:-2]), fn, "actions", "features[..., 0, 0]")
    dtype = jnp.result_type(theta, features)
    theta, features = theta.astype(dtype), features.astype(dtype)
    probs = jax.nn.softmax(features @ theta, axis=-1)
    expected = jnp.einsum("...b,...bd->...d", probs, features)
    taken = jnp.take_along_axis(features, actions[..., None, None], axis=-2)[..., 0, :]
    return taken - expected


class GaussianLinearScore(NamedTuple):
    """The two parts of ∇ log π for a linear-Gaussian policy."""

    theta: jax.Array  # ∇θ log π, [*batch, *theta.shape]
    log_std: jax.Array  # ∂ log π / ∂ log σ, [*batch, *log_std.shape]


def gaussian_linear_score(
    theta: ArrayLike, log_std: ArrayLike, features: ArrayLike, actions: ArrayLike
) -> GaussianLinearScore:
    """Scores of the linear-Gaussian policy a ~ N(μ(s), σ²) with μ(s) = φ(s)ᵀθ.

    ∇θ log π(a|s) = (a − μ(s)) φ(s) / σ²  (Silver's lecture 7 score, module docstring;
    for a fixed σ it is the whole score), and for a learned σ parameterized by log σ,
    ∂ log π(a|s) / ∂ log σ = (a − μ(s))²/σ² − 1.

    Scalar or vector actions, told apart by θ's rank:

    - θ ``[D]``: scalar actions ``[*batch]``, μ = φᵀθ, `log_std` a scalar.
    - θ ``[D, K]``: K-dimensional actions ``[*batch, K]``, μₖ = Σ_d φ_d θ_dk with
      independent dimensions, `log_std` ``[K]`` (one σₖ per dimension) or a scalar
      (one σ shared by all K, whose score sums the K terms). Then
      ∂ log π / ∂θ_dk = φ_d (aₖ − μₖ)/σₖ².

    For a fixed σ pass ``log_std = log σ`` and use the ``theta`` field.

    Args:
      theta: ``[D]`` or ``[D, K]`` floats.
      log_std: scalar, or ``[K]`` when θ is ``[D, K]``.
      features: ``[*batch, D]`` floats, φ(s).
      actions: ``[*batch]`` (θ ``[D]``) or ``[*batch, K]`` (θ ``[D, K]``) floats.

    Returns:
      :class:`GaussianLinearScore` with ``theta`` ``[*batch, *theta.shape]`` and
      ``log_std`` ``[*batch, *log_std.shape]``.
    """
    fn = "gaussian_linear_score"
    features = checks.float_array(features, fn, "features", min_rank=1, layout="[*batch, D]")
    theta = checks.float_array(theta, fn, "theta", min_rank=1, layout="[D] or [D, K]")
    if theta.ndim > 2 or theta.shape[0] != features.shape[-1]:
        raise checks.error(
            fn,
            "theta",
            f"must be [D] or [D, K] with D = features.shape[-1] = "
            f"{features.shape[-1]}, got shape {theta.shape}",
        )
    log_std = checks.float_array(log_std, fn, "log_std")
    allowed = ((), theta.shape[1:])
    if log_std.shape not in allowed:
        raise checks.error(
            fn,
            "log_std",
            f"must have shape {' or '.join(map(str, sorted(set(allowed))))} "
            f"for `theta` of shape {theta.shape}, got {log_std.shape}",
        )
    actions = checks.float_array(actions, fn, "actions")
    action_shape = features.shape[:-1] + theta.shape[1:]
    checks.same_shape(actions, _shape(action_shape), fn, "actions", "features @ theta")
    dtype = jnp.result_type(theta, log_std, features, actions)
    theta, log_std, features, actions = (
        x.astype(dtype) for x in (theta, log_std, features, actions)
    )
    inv_std = jnp.exp(-log_std)
    z = (actions - features @ theta) * inv_std
    residual_over_var = z * inv_std
    if theta.ndim == 1:
        theta_score = features * residual_over_var[..., None]
    else:
        theta_score = features[..., :, None] * residual_over_var[..., None, :]
    log_std_score = jnp.square(z) - 1.0
    if theta.ndim == 2 and log_std.ndim == 0:
        log_std_score = jnp.sum(log_std_score, axis=-1)
    return GaussianLinearScore(theta=theta_score, log_std=log_std_score)


def per_sample_scores(
    log_prob_fn: Callable[..., ArrayLike], params: PyTree, *samples: PyTree, sample_ndim: int = 1
) -> PyTree:
    """Per-sample scores gᵢ = ∇θ log p(xᵢ; θ) by autodiff, for any parameter pytree.

    ``jax.grad(log_prob_fn)`` vmapped over the leading `sample_ndim` axes of every
    sample leaf: one gradient per sample, not their sum (which ``jax.grad`` of a summed
    log-likelihood would give).

    Args:
      log_prob_fn: ``log_prob_fn(params, *one_sample) -> scalar`` float, log p(x; θ) of
        one sample (e.g. one (state, action) pair), with one positional argument per
        pytree in `samples`. One that cannot be called so is an
        :class:`~pgjax.InputError` naming it, raised before anything is traced.
      params: a pytree of float arrays, θ.
      *samples: one or more pytrees of arrays whose leaves all start with the same
        sample shape ``[*sample]`` (``sample_ndim`` axes, e.g. ``[T, B]``).
      sample_ndim: the number of leading sample axes (static int ≥ 1).

    Returns:
      A pytree shaped like `params` whose leaves are ``[*sample, *leaf.shape]``.
    """
    fn = "per_sample_scores"
    sample_ndim = checks.positive_int(sample_ndim, fn, "sample_ndim")
    if not samples:
        raise checks.error(fn, "samples", "must be at least one array, passed after `params`")
    checks.callable_taking(
        log_prob_fn,
        1 + len(samples),
        fn,
        "log_prob_fn",
        f"log_prob_fn(params, {', '.join(f'samples[{i}]' for i in range(len(samples)))}) -> scalar",
    )
    for leaf in jax.tree_util.tree_leaves(params):
        checks.float_array(leaf, fn, "params")
    sample_shape = _sample_shape(samples, sample_ndim, fn)
    one_sample = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(jnp.shape(x)[sample_ndim:], jnp.result_type(x)), samples
    )
    out = jax.eval_shape(log_prob_fn, params, *one_sample)
    if not (
        isinstance(out, jax.ShapeDtypeStruct)
        and out.shape == ()
        and jnp.issubdtype(out.dtype, jnp.floating)
    ):
        raise checks.error(
            fn,
            "log_prob_fn",
            f"must return one float scalar per sample of shape {sample_shape}, got {out}",
        )
    score = jax.grad(log_prob_fn)

    def one(*sample):
        return score(params, *sample)

    for _ in range(sample_ndim):
        one = jax.vmap(one)
    return one(*samples)


def _sample_shape(samples: tuple[PyTree, ...], sample_ndim: int, fn: str) -> tuple[int, ...]:
    shapes = {jnp.shape(leaf) for leaf in jax.tree_util.tree_leaves(samples)}
    if not shapes:
        raise checks.error(fn, "samples", "hold no arrays")
    leading = {shape[:sample_ndim] for shape in shapes if len(shape) >= sample_ndim}
    if len(leading) != 1 or any(len(shape) < sample_ndim for shape in shapes):
        raise checks.error(
            fn,
            "samples",
            f"every leaf must start with the same {sample_ndim} sample "
            f"axes (`sample_ndim`), got leaf shapes {sorted(shapes)}",
        )
    return leading.pop()


class ScoreFunctionEstimate(NamedTuple):
    """A score-function gradient estimate and the per-sample terms it averages.

    The standard error of each component is
    ``jnp.std(per_sample, axis=0, ddof=1) / sqrt(N)`` (leaf by leaf).
    """

    gradient: PyTree  # pytree like params: the mean of `per_sample`
    per_sample: PyTree  # pytree like params, leaves [N, *leaf.shape]: (f(xᵢ) − bᵢ)∇θ log p(xᵢ; θ)


def score_function_gradient(
    key: ArrayLike,
    f: Callable[[PyTree], ArrayLike],
    sample_fn: Callable[[PyTree, jax.Array], PyTree],
    log_prob_fn: Callable[[PyTree, PyTree], ArrayLike],
    params: PyTree,
    *,
    num_samples: int,
    baseline: ArrayLike | str | None = None,
) -> ScoreFunctionEstimate:
    """The likelihood-ratio estimator of ∇θ E_{x∼p(x;θ)}[f(x)] for a black-box f.

    ∇θ E[f(x)] = E[(f(x) − b)∇θ log p(x; θ)] ≈ (1/N) Σᵢ (f(xᵢ) − bᵢ)∇θ log p(xᵢ; θ),
    xᵢ ~ p(·; θ) i.i.d. Only log p is differentiated: f may be non-differentiable,
    discrete or a simulator, and the samples are held under ``stop_gradient``.

    The baseline (control variate) b leaves the mean unchanged whenever bᵢ does not
    depend on xᵢ, because E[∇θ log p(x; θ)] = 0:

    - ``None``: b = 0, plain REINFORCE.
    - a scalar: a constant fixed before sampling (e.g. a running mean of f).
    - ``"leave_one_out"``: bᵢ = (1/(N−1)) Σ_{j≠i} f(xⱼ) (Kool et al. 2019); unbiased, and
      needs N ≥ 2. Its per-sample terms are then dependent, so the standard error
      computed from them is approximate.

    This is an ascent direction for E[f]; descend it to minimize E[f]. Under ``jit``,
    close over (or mark static) the three functions, `num_samples` and a string
    `baseline`.

    The callables take the parameters first, ``sample_fn(params, key)`` and
    ``log_prob_fn(params, x)``. One that cannot be called so (not callable, or a
    signature that cannot take those arguments) is an :class:`~pgjax.InputError`
    naming it, raised before anything is traced; a callable whose signature cannot be
    read (some builtins) is accepted. Only the number of arguments can be checked: a
    ``sample_fn(key, params)`` written for pgjax 0.1's order has the right arity and
    is not detected (it would receive θ as its key), so reorder its arguments.

    Args:
      key: a PRNG key, the only source of randomness; it is split into `num_samples`.
      f: ``f(x) -> scalar`` float for one sample.
      sample_fn: ``sample_fn(params, key) -> x``, one sample of p(·; θ) (a pytree).
      log_prob_fn: ``log_prob_fn(params, x) -> scalar`` float, log p(x; θ).
      params: a pytree of float arrays, θ.
      num_samples: N, a static Python int ≥ 1.
      baseline: ``None``, a scalar, or ``"leave_one_out"``.

    Returns:
      :class:`ScoreFunctionEstimate`: the ``gradient`` (a pytree like `params`) and the
      ``per_sample`` terms whose mean it is.
    """
    fn = "score_function_gradient"
    checks.callable_taking(f, 1, fn, "f", "f(x) -> scalar")
    checks.callable_taking(sample_fn, 2, fn, "sample_fn", "sample_fn(params, key) -> x")
    checks.callable_taking(log_prob_fn, 2, fn, "log_prob_fn", "log_prob_fn(params, x) -> log p(x)")
    num_samples = checks.positive_int(num_samples, fn, "num_samples")
    keys = jax.random.split(key, num_samples)
    samples = jax.vmap(sample_fn, in_axes=(None, 0))(params, keys)
    samples = jax.lax.stop_gradient(samples)
    values = cast(jax.Array, jax.vmap(f)(samples))  # an array, whatever `f`'s type says
    if jnp.shape(values) != (num_samples,) or not jnp.issubdtype(
        jnp.result_type(values), jnp.floating
    ):
        raise checks.error(
            fn,
            "f",
            f"must return one float scalar per sample, got "
            f"{jax.ShapeDtypeStruct(jnp.shape(values), jnp.result_type(values))} for "
            f"{num_samples} samples",
        )
    weights = values - _baseline(baseline, values, fn)
    scores = per_sample_scores(log_prob_fn, params, samples)

    def weigh(score):
        return score * weights.astype(score.dtype).reshape((num_samples,) + (1,) * (score.ndim - 1))

    per_sample = jax.tree_util.tree_map(weigh, scores)
    gradient = jax.tree_util.tree_map(lambda terms: jnp.mean(terms, axis=0), per_sample)
    return ScoreFunctionEstimate(gradient=gradient, per_sample=per_sample)


def _baseline(baseline: ArrayLike | str | None, values: jax.Array, fn: str) -> jax.Array:
    if baseline is None:
        return jnp.zeros((), values.dtype)
    if isinstance(baseline, str):
        if baseline != "leave_one_out":
            raise checks.error(
                fn, "baseline", f"must be None, a scalar or 'leave_one_out', got {baseline!r}"
            )
        n = values.shape[0]
        if n < 2:
            raise checks.error(fn, "baseline", "'leave_one_out' needs `num_samples` ≥ 2")
        return (jnp.sum(values) - values) / (n - 1)
    baseline = checks.float_array(baseline, fn, "baseline")
    if baseline.ndim != 0:
        raise checks.error(fn, "baseline", f"must be a scalar, got shape {baseline.shape}")
    return baseline.astype(values.dtype)
