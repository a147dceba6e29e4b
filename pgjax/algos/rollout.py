"""Rollouts over vmapped gymnax environments, truncation-correct.

:func:`make_rollout` steps ``num_envs`` environments for ``num_steps`` steps inside one
``lax.scan`` and returns a time-major :class:`Transition` batch ``[T, N]``. Besides the
usual fields it records ``terminated`` and ``truncated`` separately and the value of
the *true* successor state, V(sₜ₊₁) of gymnax's ``info["final_observation"]`` (not of
the auto-reset observation), evaluated in one batched critic pass after the scan. So a
time-limit cut bootstraps from the state the agent really reached.

Episode bookkeeping counts completed episodes only: the return and length of every
episode that ends inside the rollout, never the partial episode still running.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from pgjax.algos import networks


class Transition(NamedTuple):
    """One rollout, every field ``[T, N, ...]`` (step t is (sₜ, aₜ, rₜ, sₜ₊₁))."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    log_prob: jax.Array  # log π_old(aₜ|sₜ) under the policy that acted
    value: jax.Array  # V(sₜ)
    next_value: jax.Array  # V(sₜ₊₁) of the true successor


class EnvState(NamedTuple):
    """The running environments between rollouts, every field ``[N, ...]``."""

    env_state: Any
    obs: jax.Array
    episode_return: jax.Array  # return so far of each running episode
    episode_length: jax.Array


class EpisodeStats(NamedTuple):
    """Completed episodes of one rollout: sums and counts, so means over seeds compose."""

    return_sum: jax.Array
    length_sum: jax.Array
    count: jax.Array

    def mean_return(self) -> jax.Array:
        """Mean return of the completed episodes; NaN when none completed."""
        return jnp.where(self.count > 0, self.return_sum / jnp.maximum(self.count, 1), jnp.nan)

    def mean_length(self) -> jax.Array:
        return jnp.where(self.count > 0, self.length_sum / jnp.maximum(self.count, 1), jnp.nan)


def reset(key: jax.Array, env, env_params, num_envs: int) -> EnvState:
    obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(key, num_envs), env_params
    )
    zeros = jnp.zeros((num_envs,), jnp.float32)
    return EnvState(env_state, obs, zeros, jnp.zeros((num_envs,), jnp.int32))


def make_rollout(
    env, env_params, apply_fn: Callable, num_steps: int
) -> Callable[[Any, EnvState, jax.Array], tuple[EnvState, Transition, EpisodeStats]]:
    """``rollout(params, env_state, key) -> (env_state, transitions, episode_stats)``.

    `apply_fn(params, obs) -> (head, value)` is an actor-critic's forward pass on a
    batch of observations.
    """
    step_envs = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def step(carry, key):
        params, state = carry
        head, value = apply_fn(params, state.obs)
        action_key, step_key = jax.random.split(key)
        action = networks.sample(action_key, head)
        keys = jax.random.split(step_key, state.obs.shape[0])
        obs, env_state, reward, terminated, truncated, info = step_envs(
            keys, state.env_state, action, env_params
        )
        reward = reward.astype(jnp.float32)
        done = terminated | truncated
        episode_return = state.episode_return + reward
        episode_length = state.episode_length + 1
        record = (
            Transition(
                obs=state.obs,
                action=action,
                reward=reward,
                terminated=terminated,
                truncated=truncated,
                log_prob=networks.log_prob(head, action),
                value=value,
                next_value=jnp.zeros_like(value),  # filled in after the scan
            ),
            info["final_observation"],
            jnp.where(done, episode_return, 0.0),
            jnp.where(done, episode_length, 0),
        )
        state = EnvState(
            env_state,
            obs,
            jnp.where(done, 0.0, episode_return),
            jnp.where(done, 0, episode_length),
        )
        return (params, state), record

    def rollout(params, state: EnvState, key: jax.Array):
        (_, state), (transitions, final_obs, ended_returns, ended_lengths) = jax.lax.scan(
            step, (params, state), jax.random.split(key, num_steps)
        )
        _, next_value = apply_fn(params, final_obs)
        transitions = transitions._replace(next_value=next_value)
        done = transitions.terminated | transitions.truncated
        stats = EpisodeStats(
            return_sum=jnp.sum(ended_returns),
            length_sum=jnp.sum(ended_lengths).astype(jnp.float32),
            count=jnp.sum(done).astype(jnp.float32),
        )
        return state, transitions, stats

    return rollout
