"""Evolution strategies (Salimans et al. 2017) as one compiled training loop.

Each generation perturbs the policy's flat parameters θ with `population_size`
Gaussian directions (antithetic pairs by default), evaluates every θ + σεᵢ on whole
episodes of the environment (:mod:`pgjax.algos.population`, vmapped over members and
episodes), and steps θ with optax's Adam along the ES estimate

    ĝ = 1/(nσ) Σᵢ Fᵢ εᵢ   (pgjax.es_gradient_from_fitness)

of the gradient of the Gaussian-smoothed return, with centred-rank fitness shaping and
an optional L2 weight decay, as in the paper. No gradient of the policy or of the
environment is ever taken: the policy may as well be non-differentiable.

    trainer = make_train(ESConfig(), env, env_params)
    state, metrics = jax.jit(jax.vmap(trainer))(jax.random.split(key, 4))

Under ``pgjax.algos.sharding.train`` the population is evaluated sharded over the
mesh's envs axis, each device simulating its share of the members.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

import pgjax
from pgjax.algos import config, population, trainer
from pgjax.estimators import derivative_free


@config.define()
class ESConfig(population.SearchConfig):
    """ES settings on top of :class:`~pgjax.algos.population.SearchConfig`."""

    sigma: float = config.declare(0.1, config.positive)
    learning_rate: float = config.declare(0.05, config.positive)
    weight_decay: float = config.declare(0.0, config.nonnegative)
    antithetic: bool = config.declare(True, config.boolean)
    fitness_shaping: str = config.declare("centered_ranks",
                                          config.one_of(*derivative_free.FITNESS_SHAPINGS))
    common_random_numbers: bool = config.declare(True, config.boolean)

    def validate(self):
        config.require(not self.antithetic or self.population_size % 2 == 0, self,
                       "population_size", "even with antithetic pairs")


class ESState(NamedTuple):
    params: jax.Array  # flat θ [D]
    opt_state: optax.OptState
    key: jax.Array


def make_train(config: ESConfig, env, env_params) -> trainer.Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for ES on `env`."""
    problem = population.search_problem(config, env, env_params)
    tx = optax.adamw(config.learning_rate, weight_decay=config.weight_decay)
    num_generations = max(1, config.total_timesteps // problem.steps_per_generation)
    n = config.population_size

    def init(key):
        init_key, key = jax.random.split(key)
        params = problem.init(init_key)
        return ESState(params, tx.init(params), key)

    def update(state: ESState):
        key, noise_key, eval_key, policy_key = jax.random.split(state.key, 4)
        members = pgjax.es_population(noise_key, state.params, sigma=config.sigma,
                                      num_samples=n, antithetic=config.antithetic)
        keys = pgjax.es_evaluation_keys(eval_key, n, antithetic=config.antithetic,
                                        common_random_numbers=config.common_random_numbers)
        evaluated = problem.evaluate(keys, members.points)
        fitness = evaluated.mean
        gradient = pgjax.es_gradient_from_fitness(members, fitness, sigma=config.sigma,
                                                  fitness_shaping=config.fitness_shaping)
        updates, opt_state = tx.update(-gradient, state.opt_state, state.params)  # ascent
        params = optax.apply_updates(state.params, updates)
        policy = problem.evaluate(policy_key[None], params[None])
        metrics = {**population.generation_metrics(evaluated, policy, config.num_episodes),
                   "grad_norm": jnp.linalg.norm(gradient)}
        return ESState(params, opt_state, key), metrics

    policy = trainer.Policy(problem.module, lambda state: problem.unravel(state.params),
                            has_critic=False)
    return trainer.Trainer(init, update, num_generations, problem.steps_per_generation, policy)
