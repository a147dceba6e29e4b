"""The lectures' environments as the tests use them, and compiled simulators shared by tests.

One environment instance per world (so that every test reuses the same compiled
functions), a constructor of the environment state behind each row of its tabular MDP,
a batched rollout under table policies, and a sampler of single transitions.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pgjax import envs
from pgjax.envs import aliased_gridworld, one_step_mdp, rock_paper_scissors, short_corridor

NUM_ENVS = 2048
NUM_STEPS = 256
NUM_TRANSITION_SAMPLES = 4000
# The rollouts run long enough that XLA's default code generation (level 2) pays for its
# longer compile, against the suite's level 0 (tests/codegen.py): an AliasedGridworld
# rollout took 1.28 CPU-s to run at level 0 and 0.19 at level 2, for 0.6 CPU-s more compile.
RUN_FAST = {"xla_backend_optimization_level": 2}


class World(NamedTuple):
    env: object
    params: object
    state_at: Callable  # tabular row index ↦ an environment state in that row
    terminating: tuple | None  # (row, action) whose step terminates, if any
    looping_action: int | None  # an action that keeps the start state from terminating


def _corridor_state(index):
    return short_corridor.EnvState(position=jnp.int32(index), time=jnp.int32(0))


def _gridworld_state(index):
    return aliased_gridworld.EnvState(cell=jnp.int32(index), time=jnp.int32(0))


def _rps_state(index):
    return rock_paper_scissors.EnvState(
        previous_opponent_move=jnp.int32(index) - 1,
        agent_frequencies=jnp.full((4, 3), 1.0 / 3.0, jnp.float32),
        time=jnp.int32(0),
    )


def _one_step_state(index):
    return one_step_mdp.EnvState(context=jnp.int32(index), time=jnp.int32(0))


def _world(name, state_at, terminating, looping_action, **overrides) -> World:
    env, params = envs.make(name, **overrides)
    return World(env, params, state_at, terminating, looping_action)


WORLDS = {
    "ShortCorridor": _world(
        "ShortCorridor", _corridor_state, (2, short_corridor.RIGHT), short_corridor.LEFT
    ),
    "AliasedGridworld": _world(
        "AliasedGridworld",
        _gridworld_state,
        (2, aliased_gridworld.SOUTH),
        aliased_gridworld.NORTH,
    ),
    "RockPaperScissors": _world("RockPaperScissors", _rps_state, None, rock_paper_scissors.ROCK),
    "OneStepMDP": _world(
        "OneStepMDP",
        _one_step_state,
        (0, 0),
        None,
        context_probs=[0.2, 0.3, 0.5],
        mean_rewards=[[1.0, -0.5], [0.0, 0.5], [-1.0, 2.0]],
        reward_noise_std=0.5,
    ),
}
BEST_RESPONDING_RPS = WORLDS["RockPaperScissors"].params.replace(best_responds=True)


@functools.cache
def rollout_fn(env):
    """jit(key, params, policies[N, S, A]) ↦ time-major ``[NUM_STEPS, NUM_ENVS]`` arrays.

    Environment n acts by ``a ~ policies[n, tabular_index(state)]``; a policy of
    observations is a table whose rows agree on aliased states. Returns a dict with
    ``index`` (row of sₜ), ``action``, ``reward``, ``terminated``, ``truncated``.
    """

    def rollout(key, params, policies):
        reset_key, steps_key = jax.random.split(key)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(reset_key, NUM_ENVS), params
        )

        def step(state, key):
            action_key, step_key = jax.random.split(key)
            index = jax.vmap(env.tabular_index)(state)
            probabilities = policies[jnp.arange(NUM_ENVS), index]
            action = jax.random.categorical(action_key, jnp.log(probabilities), axis=-1).astype(
                jnp.int32
            )
            _, state, reward, terminated, truncated, _ = jax.vmap(
                env.step, in_axes=(0, 0, 0, None)
            )(jax.random.split(step_key, NUM_ENVS), state, action, params)
            record = {
                "index": index,
                "action": action,
                "reward": reward,
                "terminated": terminated,
                "truncated": truncated,
            }
            return state, record

        _, records = jax.lax.scan(step, state, jax.random.split(steps_key, NUM_STEPS))
        return records

    return jax.jit(rollout, compiler_options=RUN_FAST)


def rollout(world: World, key, policy, params=None) -> dict:
    """`rollout_fn` as numpy arrays; `policy` is ``[S, A]`` (all envs) or ``[N, S, A]``."""
    params = world.params if params is None else params
    policies = jnp.broadcast_to(
        jnp.asarray(policy, jnp.float32), (NUM_ENVS,) + np.shape(policy)[-2:]
    )
    records = rollout_fn(world.env)(key, params, policies)
    return {name: np.asarray(value) for name, value in records.items()}


def first_episodes(records: dict, discount: float) -> dict:
    """Per environment: start row, discounted return, length and ending of its first episode."""
    done = records["terminated"] | records["truncated"]
    in_first = (np.cumsum(done, axis=0) - done) == 0
    weights = discount ** np.arange(NUM_STEPS)[:, None] * in_first
    last = np.argmax(done, axis=0)
    columns = np.arange(done.shape[1])
    return {
        "start": records["index"][0],
        "returns": np.sum(weights * records["reward"], axis=0, dtype=np.float64),
        "length": np.sum(in_first, axis=0),
        "finished": done.any(axis=0),
        "terminated": done.any(axis=0) & records["terminated"][last, columns],
        "final_reward": records["reward"][last, columns],
    }


@functools.cache
def transition_sampler(env, state_at):
    """jit(key, params, rows[M], actions[M]) ↦ NUM_TRANSITION_SAMPLES draws of ``step_env``.

    Returns ``[M, NUM_TRANSITION_SAMPLES]`` next rows (before any reset), rewards and
    terminated flags, and the observations of the next states.
    """

    def sample(key, params, rows, actions):
        def one(key, row, action):
            observation, next_state, reward, terminated, _ = env.step_env(
                key, state_at(row), action, params
            )
            return env.tabular_index(next_state), observation, reward, terminated

        keys = jax.random.split(key, (rows.shape[0], NUM_TRANSITION_SAMPLES))
        per_sample = jax.vmap(one, in_axes=(0, None, None))
        return jax.vmap(per_sample)(keys, rows, actions)

    return jax.jit(sample)


def uniform_policy(mdp) -> np.ndarray:
    num_states, num_actions = np.shape(mdp.rewards)
    return np.full((num_states, num_actions), 1.0 / num_actions, np.float32)
