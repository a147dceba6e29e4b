"""Derivative-free estimators: evolution strategies, the cross-entropy method, finite differences.

When J(θ) is a black box — a policy that is not differentiable, a simulator without
gradients — the gradient is estimated from values of J alone. Every function here takes
the objective as ``objective(key, θ) -> scalar`` (θ any pytree of float arrays; the key
is the evaluation's randomness, e.g. the episodes of a rollout) and evaluates it at all
its points at once with ``jax.vmap``, so a population runs in one batched call.

- **Evolution strategies** (Salimans et al. 2017, "Evolution Strategies as a Scalable
  Alternative to Reinforcement Learning"): θᵢ = θ + σεᵢ, εᵢ ∼ N(0, I), ::

      ĝ = 1/(nσ) Σᵢ Fᵢ εᵢ,

  an unbiased estimate of ∇θ E_ε[J(θ + σε)], the gradient of J smoothed by a Gaussian
  of width σ (for a quadratic J smoothing shifts J by a constant, so ĝ is unbiased for
  ∇J itself). Fᵢ is the fitness: J(θᵢ) itself, J minus the population mean, or centered
  ranks in [−½, ½]. Antithetic (mirrored) sampling evaluates θ ± σεⱼ in pairs, ĝ =
  1/(2mσ) Σⱼ (J(θ + σεⱼ) − J(θ − σεⱼ)) εⱼ over m pairs, which cancels every even term of
  J's expansion (all of a quadratic's curvature) from the estimate; with common random
  numbers a pair shares its evaluation key.
- **Cross-entropy method** (Rubinstein 1999; Szita & Lőrincz 2006 for the noise floor):
  sample θᵢ ∼ N(μ, diag σ²), keep the elite — the top fraction by J — and refit μ and σ
  by maximum likelihood on it, optionally smoothed toward the old values, σ kept above a
  floor so the search does not collapse early.
- **Finite differences** (n evaluations for n dimensions, as in the UCLA course notes,
  Week 5 "Policy Optimization I: Policy Gradient and Actor-Critic", "Approximate
  Gradients by Finite Difference", which also present ES and CEM): forward
  (J(θ + εeₖ) − J(θ))/ε or central (J(θ + εeₖ) − J(θ − εeₖ))/(2ε) per dimension k,
  and the random-direction SPSA variant (Spall 1992): Δ with independent ±1 entries,
  ĝₖ = (J(θ + εΔ) − J(θ − εΔ))/(2εΔₖ), averaged over directions — two evaluations per
  direction whatever the dimension. Common random numbers (one evaluation key for all
  points) are the default here: with a noisy J they make the difference measure the
  change in θ instead of the noise.

The population pieces of ES and CEM are exposed separately (``es_population`` /
``es_gradient_from_fitness``, ``cem_population`` / ``cem_refit``) for loops that
evaluate the population themselves, e.g. sharded across devices.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree
from jax.typing import ArrayLike

from pgjax._typing import PyTree
from pgjax.estimators import checks

__all__ = [
    "CEMState",
    "ESPopulation",
    "cem_population",
    "cem_refit",
    "cem_update",
    "centered_ranks",
    "es_evaluation_keys",
    "es_gradient",
    "es_gradient_from_fitness",
    "es_population",
    "finite_difference_gradient",
    "spsa_gradient",
]

FITNESS_SHAPINGS = ("none", "mean", "centered_ranks")


def _flat(fn: str, params: PyTree) -> tuple[jax.Array, Callable[[jax.Array], PyTree]]:
    flat, unravel = ravel_pytree(params)
    if flat.size == 0:
        raise checks.error(fn, "params", "has no parameters")
    if not jnp.issubdtype(flat.dtype, jnp.floating):
        raise checks.error(fn, "params", f"must hold floating arrays, got {flat.dtype}")
    return flat, unravel


def _objective(fn: str, objective: object) -> None:
    """An InputError naming `objective` unless it can be called as objective(key, params)."""
    checks.callable_taking(objective, 2, fn, "objective", "objective(key, params)")


def _evaluate(
    fn: str,
    objective: Callable[[jax.Array, PyTree], ArrayLike],
    keys: jax.Array,
    points: jax.Array,
    unravel: Callable[[jax.Array], PyTree],
) -> jax.Array:
    # vmap returns arrays, whatever the type of `objective`'s return
    values = cast(jax.Array, jax.vmap(lambda k, p: objective(k, unravel(p)))(keys, points))
    if values.shape != (points.shape[0],):
        raise checks.error(
            fn, "objective", f"(key, params) must return a scalar, got shape {values.shape[1:]}"
        )
    return values.astype(points.dtype)


def centered_ranks(values: ArrayLike) -> jax.Array:
    """The ranks of `values` (``[n]``) scaled to [−½, ½]: Salimans et al.'s fitness shaping.

    The smallest value gets −½, the largest ½, ties are broken by position. Invariant to
    any increasing transformation of J, so one outlier episode cannot dominate a step.
    """
    values = checks.float_array(values, "centered_ranks", "values")
    if values.ndim != 1:
        raise checks.error("centered_ranks", "values", f"must be shaped [n], got {values.shape}")
    return _centered_ranks(values)


# The arithmetic after the checks is jitted (the shape-setting options static) wherever
# it does not call the user's objective: an eager call compiles one program per shape,
# not one per operation; under an outer jit it is inlined.
@jax.jit
def _centered_ranks(values: jax.Array) -> jax.Array:
    n = values.shape[0]
    order = jnp.argsort(values)
    ranks = jnp.zeros(n, values.dtype).at[order].set(jnp.arange(n, dtype=values.dtype))
    return ranks / max(n - 1, 1) - 0.5


class ESPopulation(NamedTuple):
    """Perturbed parameters of one ES step: ``points`` = θ + σ·``noise``, both ``[n, D]``."""

    noise: jax.Array  # [n, D] the εᵢ; antithetic pairs are rows 2j and 2j + 1 (= −row 2j)
    points: jax.Array  # [n, D] flat θᵢ
    unravel: Callable[[jax.Array], PyTree]  # flat vector -> params pytree


def es_population(
    key: ArrayLike, params: PyTree, *, sigma: ArrayLike, num_samples: int, antithetic: bool = True
) -> ESPopulation:
    """The `num_samples` perturbations θᵢ = θ + σεᵢ of one ES step (flattened).

    With `antithetic`, `num_samples` must be even and the rows come in pairs ε, −ε.
    """
    fn = "es_population"
    flat, unravel = _flat(fn, params)
    n = checks.positive_int(num_samples, fn, "num_samples")
    sigma = checks.scalar_above(sigma, 0.0, fn, "sigma", flat.dtype)
    if antithetic and n % 2:
        raise checks.error(fn, "num_samples", f"must be even with antithetic pairs, got {n}")
    noise, points = _es_points(key, flat, sigma, n, bool(antithetic))
    return ESPopulation(noise, points, unravel)


@functools.partial(jax.jit, static_argnums=(3, 4))
def _es_points(
    key: ArrayLike, flat: jax.Array, sigma: jax.Array, n: int, antithetic: bool
) -> tuple[jax.Array, jax.Array]:
    if antithetic:
        half = jax.random.normal(key, (n // 2, flat.size), flat.dtype)
        noise = jnp.stack([half, -half], axis=1).reshape(n, flat.size)
    else:
        noise = jax.random.normal(key, (n, flat.size), flat.dtype)
    return noise, flat + sigma * noise


def _shape_fitness(values: jax.Array, fitness_shaping: str) -> jax.Array:
    if fitness_shaping == "centered_ranks":
        return _centered_ranks(values)
    if fitness_shaping == "mean":
        return values - jnp.mean(values)
    return values


@functools.partial(jax.jit, static_argnums=3)
def _es_step(
    noise: jax.Array, fitness: jax.Array, sigma: jax.Array, fitness_shaping: str
) -> jax.Array:
    shaped = _shape_fitness(fitness.astype(noise.dtype), fitness_shaping)
    return shaped @ noise / (noise.shape[0] * sigma)


def es_gradient_from_fitness(
    population: ESPopulation, fitness: ArrayLike, *, sigma: ArrayLike, fitness_shaping: str = "none"
) -> PyTree:
    """ĝ = 1/(nσ) Σᵢ Fᵢεᵢ from the population's evaluated J(θᵢ) (``fitness``, ``[n]``).

    `fitness_shaping`: ``"none"`` (Fᵢ = J(θᵢ)), ``"mean"`` (J minus the population mean,
    a baseline: still unbiased in expectation up to O(1/n), lower variance), or
    ``"centered_ranks"``. Returns the gradient as a pytree shaped like the parameters.
    """
    fn = "es_gradient_from_fitness"
    noise = population.noise
    fitness = checks.float_array(fitness, fn, "fitness", min_rank=1, layout="[n]")
    if fitness.shape != noise.shape[:1]:
        raise checks.error(
            fn,
            "fitness",
            f"must be shaped [n] = {noise.shape[:1]} (one value per "
            f"population member), got {fitness.shape}",
        )
    sigma = checks.scalar_above(sigma, 0.0, fn, "sigma", noise.dtype)
    checks.one_of(fitness_shaping, FITNESS_SHAPINGS, fn, "fitness_shaping")
    return population.unravel(_es_step(noise, fitness, sigma, fitness_shaping))


def es_evaluation_keys(
    key: ArrayLike, *, num_samples: int, antithetic: bool, common_random_numbers: bool
) -> jax.Array:
    """One evaluation key per population member, ``[n]``: the two members of an
    antithetic pair share theirs with `common_random_numbers`, otherwise all differ.

    `num_samples` is n, even when `antithetic` (the pairs of :func:`es_population`).
    """
    fn = "es_evaluation_keys"
    n = checks.positive_int(num_samples, fn, "num_samples")
    if antithetic and n % 2:
        raise checks.error(fn, "num_samples", f"must be even with antithetic pairs, got {n}")
    if common_random_numbers and antithetic:
        return jnp.repeat(jax.random.split(key, n // 2), 2, axis=0)
    return jax.random.split(key, n)


def es_gradient(
    key: ArrayLike,
    objective: Callable[[jax.Array, PyTree], ArrayLike],
    params: PyTree,
    *,
    sigma: ArrayLike,
    num_samples: int,
    antithetic: bool = True,
    fitness_shaping: str = "none",
    common_random_numbers: bool = False,
) -> tuple[PyTree, jax.Array]:
    """The ES estimate of ∇θ E_ε[J(θ + σε)] from `num_samples` evaluations of `objective`.

    Args:
      key: PRNG key for the perturbations and the evaluations.
      objective: ``objective(key, params) -> scalar`` J, evaluated under ``jax.vmap``.
      params: θ, a pytree of float arrays.
      sigma: σ > 0, the perturbation scale.
      num_samples: n evaluations (even when `antithetic`: n/2 mirrored pairs).
      antithetic: evaluate θ ± σε in pairs.
      fitness_shaping: ``"none"``, ``"mean"`` or ``"centered_ranks"``
        (:func:`es_gradient_from_fitness`).
      common_random_numbers: both members of an antithetic pair get the same
        evaluation key (without `antithetic`, every member gets its own key regardless).

    Returns:
      ``(gradient, fitness)``: the estimate shaped like `params`, and J at each
      perturbation, ``[n]``.
    """
    fn = "es_gradient"
    _objective(fn, objective)
    noise_key, eval_key = jax.random.split(key)
    population = es_population(
        noise_key, params, sigma=sigma, num_samples=num_samples, antithetic=antithetic
    )
    keys = es_evaluation_keys(
        eval_key,
        num_samples=population.noise.shape[0],
        antithetic=antithetic,
        common_random_numbers=common_random_numbers,
    )
    fitness = _evaluate(fn, objective, keys, population.points, population.unravel)
    gradient = es_gradient_from_fitness(
        population, fitness, sigma=sigma, fitness_shaping=fitness_shaping
    )
    return gradient, fitness


class CEMState(NamedTuple):
    """The search distribution N(μ, diag σ²) of the cross-entropy method, flat ``[D]``."""

    mean: jax.Array
    std: jax.Array


def _cem_state(
    fn: str, mean: PyTree, std: PyTree
) -> tuple[CEMState, Callable[[jax.Array], PyTree]]:
    flat_mean, unravel = _flat(fn, mean)
    if not isinstance(std, (dict, list, tuple)) and jnp.ndim(std) == 0:
        flat_std = jnp.full(flat_mean.shape, std, flat_mean.dtype)
    # mypy cannot compare PyTreeDefs (a compiled class without type stubs)
    elif jax.tree.structure(std) == jax.tree.structure(mean):  # type: ignore[operator]
        flat_std = ravel_pytree(std)[0]
    else:
        flat_std = None
    if flat_std is None or flat_std.shape != flat_mean.shape:
        raise checks.error(
            fn,
            "std",
            f"must be a scalar or a pytree shaped like `mean` ({flat_mean.size} parameters)",
        )
    checks.float_array(flat_std, fn, "std")
    return CEMState(flat_mean, flat_std.astype(flat_mean.dtype)), unravel


def cem_population(
    key: ArrayLike, mean: PyTree, std: PyTree, *, num_samples: int
) -> tuple[jax.Array, Callable[[jax.Array], PyTree]]:
    """``(points [n, D], unravel)``: θᵢ ∼ N(μ, diag σ²); `std` a scalar or a pytree like `mean`."""
    fn = "cem_population"
    n = checks.positive_int(num_samples, fn, "num_samples")
    state, unravel = _cem_state(fn, mean, std)
    noise = jax.random.normal(key, (n, state.mean.size), state.mean.dtype)
    return state.mean + state.std * noise, unravel


def _elite_count(fn: str, n: int, elite_fraction: float) -> int:
    if not 0.0 < float(elite_fraction) <= 1.0:
        raise checks.error(fn, "elite_fraction", f"must be in (0, 1], got {elite_fraction}")
    return max(1, round(float(elite_fraction) * n))


def cem_refit(
    old: CEMState,
    points: ArrayLike,
    fitness: ArrayLike,
    *,
    elite_fraction: float = 0.1,
    smoothing: ArrayLike = 0.0,
    noise_floor: ArrayLike = 0.0,
) -> CEMState:
    """The CEM refit: μ, σ of the top `elite_fraction` of `points` (``[n, D]``) by `fitness`.

    μ' = mean of the elite, σ' = its (maximum-likelihood, 1/k) standard deviation; then
    μ ← α μ_old + (1 − α) μ' and σ ← max(α σ_old + (1 − α) σ', floor) with α =
    `smoothing` in [0, 1) and floor = `noise_floor` ≥ 0. The elite size is
    round(elite_fraction · n), at least 1.

    Args:
      old: the search distribution refitted, a :class:`CEMState` of flat ``[D]`` arrays.
      points: ``[n, D]`` the samples θᵢ (:func:`cem_population`).
      fitness: ``[n]`` J(θᵢ).
      elite_fraction: the fraction of the samples kept, in (0, 1].
      smoothing: α in [0, 1) (checked when concrete; a traced α outside makes μ, σ NaN).
      noise_floor: the floor of σ, ≥ 0.

    Returns:
      The new :class:`CEMState`.
    """
    fn = "cem_refit"
    if not isinstance(old, CEMState):
        raise checks.error(
            fn, "old", f"must be a CEMState(mean, std) of [D] arrays, got {type(old).__name__}"
        )
    points = checks.float_array(points, fn, "points", min_rank=2, layout="[n, D]")
    fitness = checks.float_array(fitness, fn, "fitness", min_rank=1, layout="[n]")
    if points.ndim != 2 or fitness.shape != points.shape[:1]:
        raise checks.error(
            fn,
            "points",
            f"must be [n, D] and `fitness` [n], got {points.shape} and {fitness.shape}",
        )
    if old.mean.shape != points.shape[1:] or old.std.shape != points.shape[1:]:
        raise checks.error(fn, "old", f"must hold [D] = {points.shape[1:]} mean and std")
    alpha = checks.scalar_above(smoothing, 0.0, fn, "smoothing", points.dtype, inclusive=True)
    concrete = checks.concrete_values(smoothing)
    if concrete is not None and not concrete < 1.0:
        raise checks.error(fn, "smoothing", f"must be below 1, got {concrete}")
    if concrete is None:  # traced: α ≥ 1 is NaN, as α < 0 already is
        alpha = checks.poison_if_outside(alpha, alpha < 1)
    floor = checks.scalar_above(noise_floor, 0.0, fn, "noise_floor", points.dtype, inclusive=True)
    k = _elite_count(fn, points.shape[0], elite_fraction)
    return _cem_refit(old, points, fitness, alpha, floor, k)


@functools.partial(jax.jit, static_argnums=5)
def _cem_refit(
    old: CEMState,
    points: jax.Array,
    fitness: jax.Array,
    alpha: jax.Array,
    floor: jax.Array,
    k: int,
) -> CEMState:
    _, elite_index = jax.lax.top_k(fitness, k)
    elite = points[elite_index]
    mean = jnp.mean(elite, axis=0)
    std = jnp.sqrt(jnp.mean(jnp.square(elite - mean), axis=0))
    return CEMState(
        alpha * old.mean + (1 - alpha) * mean,
        jnp.maximum(alpha * old.std + (1 - alpha) * std, floor),
    )


def cem_update(
    key: ArrayLike,
    objective: Callable[[jax.Array, PyTree], ArrayLike],
    mean: PyTree,
    std: PyTree,
    *,
    num_samples: int,
    elite_fraction: float = 0.1,
    smoothing: ArrayLike = 0.0,
    noise_floor: ArrayLike = 0.0,
) -> tuple[PyTree, PyTree, jax.Array]:
    """One CEM iteration: sample, evaluate `objective` at every sample, refit.

    Args:
      key: PRNG key for the samples and the evaluations (each sample its own key).
      objective: ``objective(key, params) -> scalar``.
      mean: μ, a pytree of float arrays (the parameters' shape).
      std: σ, a scalar or a pytree like `mean`.
      num_samples, elite_fraction, smoothing, noise_floor: see :func:`cem_refit`.

    Returns:
      ``(mean, std, fitness)``: the new μ and σ as pytrees like `mean`, and J of every
      sample, ``[n]``.
    """
    fn = "cem_update"
    _objective(fn, objective)
    sample_key, eval_key = jax.random.split(key)
    old, unravel = _cem_state(fn, mean, std)
    points, _ = cem_population(sample_key, mean, std, num_samples=num_samples)
    fitness = _evaluate(fn, objective, jax.random.split(eval_key, points.shape[0]), points, unravel)
    new = cem_refit(
        old,
        points,
        fitness,
        elite_fraction=elite_fraction,
        smoothing=smoothing,
        noise_floor=noise_floor,
    )
    return unravel(new.mean), unravel(new.std), fitness


def _evaluation_keys(key: ArrayLike, n: int, common_random_numbers: bool) -> jax.Array:
    return (
        jnp.broadcast_to(key, (n, *jnp.shape(key)))
        if common_random_numbers
        else jax.random.split(key, n)
    )


def finite_difference_gradient(
    key: ArrayLike,
    objective: Callable[[jax.Array, PyTree], ArrayLike],
    params: PyTree,
    *,
    epsilon: ArrayLike,
    scheme: str = "central",
    common_random_numbers: bool = True,
) -> PyTree:
    """∇J by finite differences along each of the D coordinates.

    ``"forward"``: ĝₖ = (J(θ + εeₖ) − J(θ))/ε, D + 1 evaluations, bias ½εJ''ₖₖ + O(ε²);
    ``"central"``: ĝₖ = (J(θ + εeₖ) − J(θ − εeₖ))/(2ε), 2D evaluations, bias O(ε²) (none
    for a quadratic). With `common_random_numbers` every evaluation uses `key`;
    otherwise each its own split of it.

    Returns the gradient as a pytree shaped like `params`.
    """
    fn = "finite_difference_gradient"
    _objective(fn, objective)
    checks.one_of(scheme, ("forward", "central"), fn, "scheme")
    flat, unravel = _flat(fn, params)
    epsilon = checks.scalar_above(epsilon, 0.0, fn, "epsilon", flat.dtype)
    steps = epsilon * jnp.eye(flat.size, dtype=flat.dtype)
    if scheme == "forward":
        points = jnp.concatenate([flat[None], flat + steps])
        values = _evaluate(
            fn,
            objective,
            _evaluation_keys(key, flat.size + 1, common_random_numbers),
            points,
            unravel,
        )
        return unravel((values[1:] - values[0]) / epsilon)
    points = jnp.concatenate([flat + steps, flat - steps])
    values = _evaluate(
        fn, objective, _evaluation_keys(key, 2 * flat.size, common_random_numbers), points, unravel
    )
    return unravel((values[: flat.size] - values[flat.size :]) / (2 * epsilon))


def spsa_gradient(
    key: ArrayLike,
    objective: Callable[[jax.Array, PyTree], ArrayLike],
    params: PyTree,
    *,
    epsilon: ArrayLike,
    num_directions: int = 1,
    common_random_numbers: bool = True,
) -> PyTree:
    """Simultaneous-perturbation (random-direction) finite differences, Spall (1992).

    ĝₖ = mean over directions of (J(θ + εΔ) − J(θ − εΔ)) / (2εΔₖ), Δ with independent
    ±1 entries: 2·`num_directions` evaluations whatever the dimension, unbiased for a
    quadratic J. With `common_random_numbers` both evaluations of a direction share a
    key (directions differ).
    """
    fn = "spsa_gradient"
    _objective(fn, objective)
    flat, unravel = _flat(fn, params)
    epsilon = checks.scalar_above(epsilon, 0.0, fn, "epsilon", flat.dtype)
    m = checks.positive_int(num_directions, fn, "num_directions")
    direction_key, eval_key = jax.random.split(key)
    delta = jax.random.rademacher(direction_key, (m, flat.size), flat.dtype)
    points = jnp.concatenate([flat + epsilon * delta, flat - epsilon * delta])
    pair_keys = jax.random.split(eval_key, m)
    keys = (
        jnp.concatenate([pair_keys, pair_keys])
        if common_random_numbers
        else jax.random.split(eval_key, 2 * m)
    )
    values = _evaluate(fn, objective, keys, points, unravel)
    differences = (values[:m] - values[m:]) / (2 * epsilon)
    return unravel(jnp.mean(differences[:, None] / delta, axis=0))
