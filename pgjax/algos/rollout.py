"""Rollouts over vmapped gymnax environments, truncation-correct.

:func:`make_rollout` steps ``num_envs`` environments for ``num_steps`` steps inside one
``lax.scan`` and returns a time-major :class:`Transition` batch ``[T, N]``. Besides the
usual fields it records ``terminated`` and ``truncated`` separately and the value of
the *true* successor state, V(sₜ₊₁) of gymnax's ``info["final_observation"]`` (not of
the auto-reset observation). So a time-limit cut bootstraps from the state the agent
really reached.

Inside the scan only the policy runs (its head, to sample the action); the parameters
are fixed for the whole rollout, so V(sₜ), log π(aₜ|sₜ) and V(sₜ₊₁) are evaluated
afterwards in two batched passes over all ``T × N`` observations and final
observations, and the random keys of every step are split in one call before it: fewer,
larger operations than the same work done step by step.

Episode bookkeeping counts completed episodes only: the return and length of every
episode that ends inside the rollout, never the partial episode still running.

The off-policy loops store what they collect: :func:`make_replay_rollout` is the same
rollout of an actor alone, flattened into ``[T·N]`` :class:`ReplayTransition` s for
:mod:`pgjax.algos.replay`, and :func:`example_transition` is one of them, the shape of a
buffer's slots.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

from pgjax.algos import layout, networks

if TYPE_CHECKING:
    import flax.linen as nn
    from gymnax.environments import environment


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
    next_obs: jax.Array  # sₜ₊₁ itself: gymnax's final observation where an episode ended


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
    # the field `count` shadows tuple.count (a method): the field is the API
    count: jax.Array  # type: ignore[assignment]

    def mean_return(self) -> jax.Array:
        """Mean return of the completed episodes; NaN when none completed."""
        return jnp.where(self.count > 0, self.return_sum / jnp.maximum(self.count, 1), jnp.nan)

    def mean_length(self) -> jax.Array:
        return jnp.where(self.count > 0, self.length_sum / jnp.maximum(self.count, 1), jnp.nan)


def reset(
    key: jax.Array,
    env: environment.Environment,
    env_params: environment.EnvParams,
    num_envs: int,
    group_size: int = 1,
) -> EnvState:
    """`num_envs` environments reset, in groups of `group_size` consecutive ones that
    share their reset key, and so their start state (a prompt shared by a group's
    completions: :mod:`pgjax.algos.group`)."""
    keys = jax.random.split(key, num_envs // group_size)
    if group_size > 1:
        keys = jnp.repeat(keys, group_size, axis=0)
    obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(keys, env_params)
    zeros = jnp.zeros((num_envs,), jnp.float32)
    return layout.shard_envs(EnvState(env_state, obs, zeros, jnp.zeros((num_envs,), jnp.int32)))


def make_rollout(
    env: environment.Environment,
    env_params: environment.EnvParams,
    apply_fn: Callable,
    num_steps: int,
) -> Callable[[Any, EnvState, jax.Array], tuple[EnvState, Transition, EpisodeStats]]:
    """``rollout(params, env_state, key) -> (env_state, transitions, episode_stats)``.

    `apply_fn(params, obs) -> (head, value)` is an actor-critic's forward pass on
    observations with leading batch axes: ``[N, ...]`` at each step, ``[T, N, ...]`` for
    the passes after the scan.
    """
    step_envs = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def step(carry, keys):
        params, state = carry
        action_key, env_keys = keys
        head, _ = apply_fn(params, state.obs)  # the unused value is dead code, compiled away
        action = networks.sample(action_key, head)
        obs, env_state, reward, terminated, truncated, info = step_envs(
            env_keys, state.env_state, action, env_params
        )
        reward = reward.astype(jnp.float32)
        done = terminated | truncated
        episode_return = state.episode_return + reward
        episode_length = state.episode_length + 1
        record = (
            state.obs,
            action,
            reward,
            terminated,
            truncated,
            info["final_observation"],
            jnp.where(done, episode_return, 0.0),
            jnp.where(done, episode_length, 0),
        )
        state = layout.shard_envs(
            EnvState(
                env_state,
                obs,
                jnp.where(done, 0.0, episode_return),
                jnp.where(done, 0, episode_length),
            )
        )
        return (params, state), record

    def rollout(params, state: EnvState, key: jax.Array):
        action_key, env_key = jax.random.split(key)
        keys = (
            jax.random.split(action_key, num_steps),
            jax.random.split(env_key, (num_steps, state.obs.shape[0])),
        )
        (
            (_, state),
            (obs, action, reward, terminated, truncated, final_obs, ended_returns, ended_lengths),
        ) = jax.lax.scan(step, (params, state), keys)
        head, value = apply_fn(params, obs)
        _, next_value = apply_fn(params, final_obs)  # the unused head is compiled away
        transitions = layout.shard_envs(
            Transition(
                obs,
                action,
                reward,
                terminated,
                truncated,
                networks.log_prob(head, action),
                value,
                next_value,
                final_obs,
            ),
            axis=1,
        )
        stats = EpisodeStats(
            return_sum=jnp.sum(ended_returns),
            length_sum=jnp.sum(ended_lengths).astype(jnp.float32),
            count=jnp.sum(terminated | truncated).astype(jnp.float32),
        )
        return state, transitions, stats

    return rollout


def first_episode_mask(terminated: jax.Array, truncated: jax.Array) -> jax.Array:
    """``[T, N]`` True up to and including the step where each env's first episode ends.

    The steps an environment takes after its first episode ended (gymnax auto-resets it)
    are False: the episode rollout keeps whole episodes only.
    """
    done = (terminated | truncated).astype(jnp.int32)
    ended_before = jnp.cumsum(done, axis=0) - done
    return ended_before == 0


class Batch(NamedTuple):
    """What a sampler collected for one update, time-major ``[T, N]``."""

    transitions: Transition
    mask: jax.Array | None  # [T, N] bool: the steps that belong to the batch; None: all


def max_episode_steps(env_params: environment.EnvParams, limit: int | None = None) -> int:
    """The rollout length of whole episodes: the env's time limit, or `limit` if smaller."""
    time_limit = int(env_params.max_steps_in_episode)
    return time_limit if limit is None else min(time_limit, int(limit))


def make_episode_rollout(
    env: environment.Environment,
    env_params: environment.EnvParams,
    apply_fn: Callable,
    num_envs: int,
    num_steps: int,
    group_size: int = 1,
) -> Callable[[Any, jax.Array], tuple[Batch, EpisodeStats]]:
    """``rollout(params, key) -> (batch, episode_stats)``: `num_envs` fresh episodes, whole,
    each run of `group_size` consecutive envs from one start (:func:`reset`).

    Each environment is reset and stepped `num_steps` times (normally the time limit,
    :func:`max_episode_steps`, so every episode ends inside: terminated, or truncated
    by the limit). Only each env's first episode is kept (``mask``). If `num_steps` is
    below the time limit, an episode still running at the last step is cut there like a
    truncation. This is the Monte-Carlo sampler of REINFORCE: returns of whole episodes,
    no bootstrap needed, no selection bias toward short episodes (every env contributes
    exactly one episode, however long). The cost is the steps after an episode ends,
    simulated and masked out; the stats count the kept episodes only.
    """
    run = make_rollout(env, env_params, apply_fn, num_steps)

    def rollout(params, key: jax.Array) -> tuple[Batch, EpisodeStats]:
        reset_key, rollout_key = jax.random.split(key)
        start = reset(reset_key, env, env_params, num_envs, group_size)
        _, tr, _ = run(params, start, rollout_key)
        mask = first_episode_mask(tr.terminated, tr.truncated)
        cut = jnp.zeros_like(tr.truncated).at[-1].set(True)
        ended = mask & (tr.terminated | tr.truncated | cut)
        stats = EpisodeStats(
            return_sum=jnp.sum(jnp.where(mask, tr.reward, 0.0)),
            length_sum=jnp.sum(mask).astype(jnp.float32),
            count=jnp.sum(ended).astype(jnp.float32),
        )
        return Batch(tr, mask), stats

    return rollout


class Sampler(NamedTuple):
    """How an on-policy loop gets its data: ``reset(key) -> env_state`` once, then each
    update ``collect(params, env_state, key) -> (env_state, batch, episode_stats)``."""

    reset: Callable[[jax.Array], Any]
    collect: Callable[[Any, Any, jax.Array], tuple[Any, Batch, EpisodeStats]]
    steps_per_update: int  # the env steps one collect simulates


def continuing(
    env: environment.Environment,
    env_params: environment.EnvParams,
    apply_fn: Callable,
    num_envs: int,
    num_steps: int,
) -> Sampler:
    """``num_steps`` steps of ``num_envs`` environments that keep running between updates."""
    run = make_rollout(env, env_params, apply_fn, num_steps)

    def collect(params, env_state: EnvState, key):
        env_state, tr, stats = run(params, env_state, key)
        return env_state, Batch(tr, None), stats

    return Sampler(lambda key: reset(key, env, env_params, num_envs), collect, num_envs * num_steps)


def episodes(
    env: environment.Environment,
    env_params: environment.EnvParams,
    apply_fn: Callable,
    num_envs: int,
    num_steps: int,
    group_size: int = 1,
) -> Sampler:
    """``num_envs`` fresh whole episodes per update (:func:`make_episode_rollout`), in
    groups of `group_size` from one start; no env state is kept between updates."""
    run = make_episode_rollout(env, env_params, apply_fn, num_envs, num_steps, group_size)

    def collect(params, env_state: None, key):
        batch, stats = run(params, key)
        return None, batch, stats

    return Sampler(lambda key: None, collect, num_envs * num_steps)


class ReplayTransition(NamedTuple):
    """What an off-policy loop's replay buffer stores per transition (s, a, r, s′)."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    terminated: jax.Array  # float: 1 where s′ is terminal (only this stops the bootstrap)
    next_obs: jax.Array  # the true successor (the final observation at a time limit)
    log_prob: jax.Array  # log β(a|s), the behavior policy's


def make_replay_rollout(
    env: environment.Environment,
    env_params: environment.EnvParams,
    actor: nn.Module,
    num_steps: int,
) -> Callable[[Any, EnvState, jax.Array], tuple[EnvState, ReplayTransition, EpisodeStats]]:
    """``rollout(actor_params, env_state, key) -> (env_state, transitions, episode_stats)``:
    one :func:`make_rollout` rollout of `actor` (a module ``obs -> head``, no critic),
    flattened to ``[T·N]`` :class:`ReplayTransition` s, step-major (row t·N + n is env n's
    step t).

    s′ is the rollout's ``next_obs``: the true successor, gymnax's final observation where
    an episode ended (a time-limit cut included).
    """

    def policy_only(params, obs):
        return actor.apply(params, obs), jnp.zeros(obs.shape[:-1])  # no critic: compiled away

    run = make_rollout(env, env_params, policy_only, num_steps)

    def rollout(actor_params, env_state: EnvState, key: jax.Array):
        env_state, tr, stats = run(actor_params, env_state, key)
        transitions = ReplayTransition(
            tr.obs,
            tr.action,
            tr.reward,
            tr.terminated.astype(jnp.float32),
            tr.next_obs,
            tr.log_prob,
        )
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), transitions)
        return env_state, flat, stats

    return rollout


def example_transition(
    env: environment.Environment, env_params: environment.EnvParams, obs: jax.Array
) -> ReplayTransition:
    """One :class:`ReplayTransition` shaped like those :func:`make_replay_rollout`
    collects in `env` (`obs` one observation; zeros elsewhere): the example of
    :func:`pgjax.algos.replay.init`. The action is an int32 scalar for a Discrete space,
    a float32 vector of the Box's size otherwise."""
    action_dim, discrete = networks.action_space_of(env, env_params)
    action = jnp.zeros((), jnp.int32) if discrete else jnp.zeros((action_dim,), jnp.float32)
    zero = jnp.float32(0)
    return ReplayTransition(obs, action, zero, zero, obs, zero)
