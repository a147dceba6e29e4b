"""The cross-entropy method (Rubinstein 1999; Szita & Lőrincz 2006) as one compiled loop.

Each generation samples `population_size` flat policy parameter vectors
θᵢ ∼ N(μ, diag σ²), evaluates each on whole episodes (:mod:`pgjax.algos.population`),
keeps the top `elite_fraction` by return and refits::

    μ ← α μ + (1 − α) mean(elite),   σ ← max(α σ + (1 − α) std(elite), σ_min)

(pgjax.cem_refit: α = `smoothing`, σ_min = `noise_floor`, which keeps the search from
collapsing onto a lucky elite). The policy it reports is the mean μ. ::

    trainer = make_train(CEMConfig(), env, env_params)
    state, metrics = jax.jit(jax.vmap(trainer))(jax.random.split(key, 4))
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

import pgjax
from pgjax.algos import config, population, trainer

if TYPE_CHECKING:
    from gymnax.environments import environment


@config.define()
class CEMConfig(population.SearchConfig):
    """CEM settings on top of :class:`~pgjax.algos.population.SearchConfig`."""

    elite_fraction: float = config.declare(
        0.2,
        config.open_interval(0, 1, closed_high=True),
        static="it sets the number of elites, a shape",
    )
    initial_std: float = config.declare(1.0, config.positive)
    smoothing: float = config.declare(
        0.0, config.Check(lambda v: config.nonnegative(v) and v < 1, "in [0, 1)")
    )
    noise_floor: float = config.declare(0.05, config.nonnegative)


def make_train(
    config: CEMConfig, env: environment.Environment, env_params: environment.EnvParams
) -> trainer.Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for CEM on `env`."""

    def init(problem, key):
        mean = problem.init(key)
        return pgjax.CEMState(mean, jnp.full_like(mean, config.initial_std))

    def generation(problem, old: pgjax.CEMState, sample_key, eval_key):
        points, _ = pgjax.cem_population(
            sample_key, old.mean, old.std, num_samples=config.population_size
        )
        evaluated = problem.evaluate(jax.random.split(eval_key, config.population_size), points)
        search = pgjax.cem_refit(
            old,
            points,
            evaluated.mean,
            elite_fraction=config.elite_fraction,
            smoothing=config.smoothing,
            noise_floor=config.noise_floor,
        )
        return search, evaluated, {"mean_std": jnp.mean(search.std)}

    return population.search_loop(
        config,
        env,
        env_params,
        init=init,
        generation=generation,
        policy_of=lambda search: search.mean,
    )
