"""Evolution strategies (Salimans et al. 2017) as one compiled training loop.

Each generation perturbs the policy's flat parameters θ with `population_size`
Gaussian directions (antithetic pairs by default), evaluates every θ + σεᵢ on whole
episodes of the environment (:mod:`pgjax.algos.population`, vmapped over members and
episodes), and steps θ with optax's Adam along the ES estimate::

    ĝ = 1/(nσ) Σᵢ Fᵢ εᵢ   (pgjax.es_gradient_from_fitness)

of the gradient of the Gaussian-smoothed return, with centred-rank fitness shaping and
an optional L2 weight decay, as in the paper. No gradient of the policy or of the
environment is ever taken: the policy may as well be non-differentiable. ::

    trainer = make_train(ESConfig(), env, env_params)
    state, metrics = jax.jit(jax.vmap(trainer))(jax.random.split(key, 4))

Under ``pgjax.runs.sharding.train`` the population is evaluated sharded over the
mesh's envs axis, each device simulating its share of the members.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import optax

import pgjax
from pgjax.algos import config, population, trainer

if TYPE_CHECKING:
    from gymnax.environments import environment

from pgjax.estimators import derivative_free


@config.define()
class ESConfig(population.SearchConfig):
    """ES settings on top of :class:`~pgjax.algos.population.SearchConfig`."""

    sigma: float = config.declare(0.1, config.positive)
    learning_rate: float = config.declare(0.05, config.positive)
    weight_decay: float = config.declare(0.0, config.nonnegative)
    antithetic: bool = config.declare(True, config.boolean)
    fitness_shaping: str = config.declare(
        "centered_ranks", config.one_of(*derivative_free.FITNESS_SHAPINGS)
    )
    common_random_numbers: bool = config.declare(True, config.boolean)

    def validate(self) -> None:
        config.require(
            not self.antithetic or self.population_size % 2 == 0,
            self,
            "population_size",
            "even with antithetic pairs",
        )


class ESSearch(NamedTuple):
    params: jax.Array  # flat θ [D]
    opt_state: optax.OptState


def make_train(
    config: ESConfig, env: environment.Environment, env_params: environment.EnvParams
) -> trainer.Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for ES on `env`."""
    tx = optax.adamw(config.learning_rate, weight_decay=config.weight_decay)
    n = config.population_size

    def init(problem, key):
        params = problem.init(key)
        return ESSearch(params, tx.init(params))

    def generation(problem, search: ESSearch, noise_key, eval_key):
        members = pgjax.es_population(
            noise_key,
            search.params,
            sigma=config.sigma,
            num_samples=n,
            antithetic=config.antithetic,
        )
        keys = pgjax.es_evaluation_keys(
            eval_key,
            num_samples=n,
            antithetic=config.antithetic,
            common_random_numbers=config.common_random_numbers,
        )
        evaluated = problem.evaluate(keys, members.points)
        gradient = pgjax.es_gradient_from_fitness(
            members, evaluated.mean, sigma=config.sigma, fitness_shaping=config.fitness_shaping
        )
        updates, opt_state = tx.update(-gradient, search.opt_state, search.params)  # ascent
        return (
            ESSearch(optax.apply_updates(search.params, updates), opt_state),
            evaluated,
            {"grad_norm": jnp.linalg.norm(gradient)},
        )

    return population.search_loop(
        config,
        env,
        env_params,
        init=init,
        generation=generation,
        policy_of=lambda search: search.params,
    )
