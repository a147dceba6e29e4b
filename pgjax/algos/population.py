"""Evaluating a population of policies on a gymnax environment, vmapped on device.

The derivative-free loops (:mod:`pgjax.algos.es`, :mod:`pgjax.algos.cem`) need J(θᵢ)
for hundreds or thousands of parameter vectors θᵢ at once. :func:`make_evaluate` builds
``evaluate(key, points) -> returns``: for each member (a row of ``points``, the flat
parameter vector) ``num_episodes`` episodes, each one ``lax.scan`` to the time limit
with the rewards masked after the episode ends (gymnax auto-resets the env, the steps
after the end are simulated and ignored), and the member's mean undiscounted return.
Members and episodes are vmapped together, so each step of the scan is one batched
policy evaluation and one batched env step over ``members × episodes``.

Many devices: the population axis plays the part of the other loops' env axis. Under a
:mod:`pgjax.runs.sharding` mesh (``sharding.train``) it is laid out over the mesh's
envs axis (``layout.shard_envs``), so each device simulates its own members; the
result is the same as on one device, since every member's episodes depend only on its
own key.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from pgjax.algos import config, layout, networks, rollout
from pgjax.algos.trainer import Policy, Trainer

if TYPE_CHECKING:
    from gymnax.environments import environment


class Returns(NamedTuple):
    """What :func:`make_evaluate`'s evaluation measured, per member."""

    mean: jax.Array  # [M] mean undiscounted return of the member's episodes
    transitions: jax.Array  # [M] env transitions inside its episodes (not the masked ones)


class _Actor(Protocol):
    """What :func:`make_evaluate` needs of a policy: a flax module's ``apply``."""

    def apply(self, variables: Any, obs: jax.Array, /) -> networks.Head: ...


def make_evaluate(
    env: environment.Environment,
    env_params: environment.EnvParams,
    policy: _Actor,
    unravel: Callable,
    *,
    num_episodes: int = 1,
    max_steps: int | None = None,
    deterministic: bool = True,
) -> Callable:
    """``evaluate(keys [M], points [M, D]) -> Returns`` (mean return per member [M]).

    Member i's episodes depend on ``keys[i]`` only (its initial states and any noise of
    the env or the policy), so two members given the same key face the same episodes:
    common random numbers, as antithetic ES pairs want.

    Args:
      env, env_params: a gymnax environment.
      policy: a flax module mapping observations to a head (networks.policy_for_env).
      unravel: flat parameter vector ``[D]`` -> the module's parameter pytree.
      num_episodes: episodes per member, averaged.
      max_steps: the episode length cap; defaults to the env's time limit.
      deterministic: act greedily (argmax / Gaussian mean), the usual choice for ES and
        CEM; otherwise sample from the policy.
    """
    num_steps = rollout.max_episode_steps(env_params, max_steps)
    step_envs = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    fold_in = jax.vmap(jax.random.fold_in, in_axes=(0, None))

    def act(points, obs, keys):
        """Actions ``[M·E, ...]`` for observations ``[M, E, ...]``; `keys` ``[M·E]``."""
        heads = jax.vmap(lambda p, o: policy.apply(unravel(p), o))(points, obs)
        heads = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), heads)
        if deterministic:
            return networks.greedy(heads)
        return jax.vmap(networks.sample)(keys, heads)

    def evaluate(keys, points):
        members = points.shape[0]
        if keys.shape != (members,):
            raise ValueError(
                f"evaluate: `keys` must be one key per member, shaped "
                f"({members},), got {keys.shape}"
            )
        if members > 1:  # the current policy's own evaluation (one member) stays whole
            points, keys = layout.shard_envs((points, keys))
        batch = (members, num_episodes)
        episode_keys = jax.vmap(lambda k: jax.random.split(k, num_episodes))(keys).reshape(-1)
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(episode_keys, env_params)

        def as_batch(x):
            return x.reshape(batch + x.shape[1:])

        def step(carry, t):
            obs, state, alive, total, length = carry
            env_keys = fold_in(episode_keys, t + 1)
            action_keys = None
            if not deterministic:
                env_keys, action_keys = jnp.moveaxis(jax.vmap(jax.random.split)(env_keys), 1, 0)
            action = act(points, as_batch(obs), action_keys)
            obs, state, reward, terminated, truncated, _ = step_envs(
                env_keys, state, action, env_params
            )
            total = total + jnp.where(alive, as_batch(reward), 0.0)
            length = length + alive
            alive = alive & ~as_batch(terminated | truncated)
            return (obs, state, alive, total, length), None

        carry = (
            obs,
            state,
            jnp.ones(batch, bool),
            jnp.zeros(batch, jnp.float32),
            jnp.zeros(batch, jnp.int32),
        )
        (_, _, _, total, length), _ = jax.lax.scan(step, carry, jnp.arange(num_steps))
        return Returns(jnp.mean(total, axis=1), jnp.sum(length, axis=1))

    return evaluate


@config.define(network="linear", hidden=(16,))
class SearchConfig(config.Network):
    """What the derivative-free loops share: the population, its episodes, the policy.

    One generation simulates ``population_size × num_episodes × T`` env steps (T the
    time limit or `max_episode_steps`), plus ``num_episodes × T`` for the evaluation of
    the current policy itself, which the metrics report.
    """

    total_timesteps: int = config.declare(3_200_000, config.positive_int)
    population_size: int = config.declare(64, config.positive_int)
    num_episodes: int = config.declare(1, config.positive_int)
    max_episode_steps: int | None = config.declare(None, config.optional(config.positive_int))
    deterministic: bool = config.declare(True, config.boolean)


class SearchProblem(NamedTuple):
    """A policy for `env` as a flat vector, and the population evaluation of such vectors."""

    module: Any  # the policy's flax module: obs -> head
    init: Callable  # key -> flat initial parameters [D]
    unravel: Callable  # [D] -> the policy's parameter pytree
    evaluate: Callable  # (keys [M], points [M, D]) -> returns [M]
    steps_per_generation: int


def search_problem(
    config: SearchConfig, env: environment.Environment, env_params: environment.EnvParams
) -> SearchProblem:
    policy = networks.policy_for_env(
        env, env_params, config.network, config.hidden, config.activation
    )
    example_obs = jnp.zeros(env.observation_space(env_params).shape, jnp.float32)
    _, unravel = ravel_pytree(policy.init(jax.random.key(0), example_obs))

    def init(key):
        return ravel_pytree(policy.init(key, example_obs))[0]

    evaluate = make_evaluate(
        env,
        env_params,
        policy,
        unravel,
        num_episodes=config.num_episodes,
        max_steps=config.max_episode_steps,
        deterministic=config.deterministic,
    )
    steps = rollout.max_episode_steps(env_params, config.max_episode_steps)
    return SearchProblem(
        policy, init, unravel, evaluate, config.population_size * config.num_episodes * steps
    )


def generation_metrics(
    population: Returns, policy: Returns, num_episodes: int
) -> dict[str, jax.Array]:
    """A generation's metrics: the current policy's return (``episode_return``, as the
    other loops report it), the population's spread, and ``transitions``: the env steps
    of the population's episodes that really happened (the masked steps after an
    episode ended not counted), the steps the ``total_timesteps`` budget is spent on.
    The current policy's own evaluation is not part of the budget, nor of the count."""
    fitness = population.mean
    return {
        "episode_return": policy.mean[0],
        "episodes": jnp.float32(num_episodes),
        "population_mean_return": jnp.mean(fitness),
        "population_max_return": jnp.max(fitness),
        "population_std_return": jnp.std(fitness),
        "transitions": jnp.sum(population.transitions).astype(jnp.float32),
    }


class SearchState(NamedTuple):
    """A derivative-free loop's state: the method's search state and the key."""

    search: Any  # ES: θ and its optimiser state; CEM: μ and σ
    key: jax.Array


def search_loop(
    config: SearchConfig,
    env: environment.Environment,
    env_params: environment.EnvParams,
    *,
    init: Callable,
    generation: Callable,
    policy_of: Callable,
) -> Trainer:
    """The loop ES and CEM specialise: each update is one generation, then the
    evaluation of the policy it leaves.

    ``init(problem, key) -> search`` starts the search and ``generation(problem, search,
    propose_key, evaluate_key) -> (search, population_returns, metrics)`` proposes a
    population, evaluates it with ``problem.evaluate`` and moves the search;
    ``policy_of(search)`` is the flat θ the search stands for (the policy that is
    evaluated, reported and saved).
    """
    problem = search_problem(config, env, env_params)

    def init_state(key):
        init_key, key = jax.random.split(key)
        return SearchState(init(problem, init_key), key)

    def update(state: SearchState):
        key, propose_key, evaluate_key, policy_key = jax.random.split(state.key, 4)
        search, evaluated, metrics = generation(problem, state.search, propose_key, evaluate_key)
        policy = problem.evaluate(policy_key[None], policy_of(search)[None])
        return SearchState(search, key), {
            **generation_metrics(evaluated, policy, config.num_episodes),
            **metrics,
        }

    num_generations = max(1, config.total_timesteps // problem.steps_per_generation)
    return Trainer(
        init_state,
        update,
        num_generations,
        problem.steps_per_generation,
        Policy(
            problem.module, lambda state: problem.unravel(policy_of(state.search)), has_critic=False
        ),
    )
