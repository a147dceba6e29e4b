"""The replay buffer: ring-buffer order, sampling only filled slots, uniformity, vmap;
the off-policy learner around it: its slots' shapes, when and how often it steps."""

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import pgjax
from pgjax.algos import config, learner, networks, replay, rollout


def _example():
    return {"obs": jnp.zeros((2,)), "id": jnp.zeros((), jnp.int32)}


def _batch(ids):
    ids = jnp.asarray(ids, jnp.int32)
    return {"obs": jnp.stack([ids, -ids], axis=-1).astype(jnp.float32), "id": ids}


def test_init_is_empty_with_the_example_shapes():
    buffer = replay.init(_example(), capacity=5)
    assert buffer.capacity == 5 and int(buffer.size) == 0 and int(buffer.insert_index) == 0
    assert buffer.data["obs"].shape == (5, 2) and buffer.data["id"].dtype == jnp.int32


def test_wraps_around_keeping_exactly_the_newest_capacity_in_their_slots():
    capacity = 5
    buffer = replay.init(_example(), capacity)
    add = jax.jit(replay.add)
    for first in range(0, 12, 3):  # ids 0..11 in batches of 3
        buffer = add(buffer, _batch(np.arange(first, first + 3)))
    # id i went to slot i mod 5; the newest five, 7..11, survive
    expected = np.array([10, 11, 7, 8, 9])
    np.testing.assert_array_equal(buffer.data["id"], expected)
    np.testing.assert_array_equal(buffer.data["obs"], np.stack([expected, -expected], -1))
    assert int(buffer.size) == capacity and int(buffer.insert_index) == 12 % capacity


def test_a_batch_larger_than_the_capacity_keeps_its_newest():
    add = jax.jit(replay.add)  # one program per batch size, not op by op
    buffer = add(replay.init(_example(), 4), _batch([100]))
    buffer = add(buffer, _batch(np.arange(10)))  # ids 0..9 after one: slots 1..
    # id i of the big batch would land in slot (1 + i) mod 4; 6..9 are the newest
    np.testing.assert_array_equal(buffer.data["id"], [7, 8, 9, 6])
    assert int(buffer.size) == 4 and int(buffer.insert_index) == 11 % 4


def test_sampling_never_returns_unfilled_slots():
    buffer = replay.init(_example(), capacity=64)
    # ids 1..5 in slots 0..4; 0 = empty (one program, not op by op)
    buffer = jax.jit(replay.add)(buffer, _batch(np.arange(1, 6)))
    sample = jax.jit(replay.sample, static_argnums=2)(buffer, jax.random.key(0), 5000)
    ids = np.asarray(sample["id"])
    assert set(ids) == {1, 2, 3, 4, 5}
    np.testing.assert_array_equal(sample["obs"][:, 1], -ids)  # fields stay aligned


def test_sampling_is_uniform_over_the_filled_slots():
    filled, draws = 10, 20_000
    buffer = jax.jit(replay.add)(replay.init(_example(), capacity=16), _batch(np.arange(filled)))
    sample = jax.jit(replay.sample, static_argnums=2)  # one program each, not op by op
    ids = np.asarray(sample(buffer, jax.random.key(1), draws)["id"])
    counts = np.bincount(ids, minlength=filled)
    assert counts.size == filled
    # each count is Binomial(n, 1/k): standard error √(n p (1 − p)) ≈ 42 around 2000;
    # the chi-square statistic Σ (c − n/k)² / (n/k) has mean k − 1 = 9 and sd √(2(k − 1))
    expected = draws / filled
    se = np.sqrt(draws * (1 / filled) * (1 - 1 / filled))
    assert np.abs(counts - expected).max() < 4 * se
    chi2 = np.sum((counts - expected) ** 2 / expected)
    assert chi2 < (filled - 1) + 5 * np.sqrt(2 * (filled - 1))


def test_per_seed_buffers_under_vmap():
    capacity, seeds = 4, 3

    def fill_and_sample(key, offset):
        buffer = replay.init(_example(), capacity)
        buffer = replay.add(buffer, _batch(offset + jnp.arange(6)))  # wraps once
        return buffer, replay.sample(buffer, key, 32)

    offsets = jnp.array([0, 100, 200])
    buffers, samples = jax.jit(jax.vmap(fill_and_sample))(
        jax.random.split(jax.random.key(2), seeds), offsets
    )
    assert buffers.data["id"].shape == (seeds, capacity)
    for s, offset in enumerate([0, 100, 200]):
        np.testing.assert_array_equal(buffers.data["id"][s], offset + np.array([4, 5, 2, 3]))
        assert set(np.asarray(samples["id"][s])) <= set(offset + np.arange(2, 6))
    np.testing.assert_array_equal(buffers.size, [capacity] * seeds)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="capacity must be a positive int"):
        replay.init(_example(), 0)
    with pytest.raises(ValueError, match="same leading size"):
        replay.add(replay.init(_example(), 3), {"obs": jnp.zeros((2, 2)), "id": jnp.zeros(3)})


@pytest.mark.parametrize("env_name", ["CartPole-v1", "Pendulum-v1"])
def test_the_example_transition_is_shaped_like_what_the_replay_rollout_collects(env_name):
    env, params = pgjax.envs.make(env_name)
    num_envs, num_steps = 3, 2
    actor = networks.policy_for_env(env, params, hidden=(4,))
    collect = rollout.make_replay_rollout(env, params, actor, num_steps)

    def collected_and_example(key):  # shapes only: nothing runs
        start = rollout.reset(key, env, params, num_envs)
        _, transitions, _ = collect(actor.init(key, start.obs), start, key)
        return transitions, rollout.example_transition(env, params, start.obs[0])

    collected, example = jax.eval_shape(collected_and_example, jax.random.key(0))
    for got, one in zip(jax.tree.leaves(collected), jax.tree.leaves(example), strict=True):
        assert got.shape == (num_steps * num_envs,) + one.shape and got.dtype == one.dtype


@config.define(
    total_timesteps=5 * 6,
    num_envs=2,
    num_steps=3,
    buffer_size=12,
    learning_starts=9,
    gradient_steps=3,
    minibatch_size=4,
)
class _CountingConfig(config.Replay, config.Rollout):
    pass


class _CountingState(NamedTuple):
    actor_params: Any
    steps: jax.Array
    buffer: replay.ReplayBuffer
    env: rollout.EnvState
    key: jax.Array


@pytest.fixture(scope="module")
def counting_run():
    """``learner.off_policy`` with a step that learns nothing: it counts itself and says
    whether each minibatch row is one of the buffer's filled slots."""
    cfg = _CountingConfig()
    env, params = pgjax.envs.make("CartPole-v1")
    actor = networks.policy_for_env(env, params, hidden=(4,))

    def init(actor_key, critic_key, env_state, buffer, key):
        return _CountingState(
            actor.init(actor_key, env_state.obs), jnp.int32(0), buffer, env_state, key
        )

    def gradient_step(state, batch):
        filled = jnp.arange(state.buffer.capacity) < state.buffer.size
        same = jnp.all(batch.obs[:, None] == state.buffer.data.obs[None], axis=-1)
        stored = jnp.any(same & filled[None], axis=1)
        return state._replace(steps=state.steps + 1), {
            "stored": jnp.mean(stored),
            "step": state.steps.astype(jnp.float32),
        }

    trainer = learner.off_policy(cfg, env, params, actor, init, gradient_step)
    return cfg, trainer, jax.jit(trainer)(jax.random.key(0))


def test_the_off_policy_learner_steps_gradient_steps_times_once_the_buffer_is_warm(counting_run):
    cfg, trainer, (state, metrics) = counting_run
    metrics = jax.tree.map(np.asarray, metrics)
    assert trainer.num_updates == 5 and trainer.steps_per_update == 6
    # the rules of the docstring in plain numpy: B transitions per update, a buffer of C
    updates = np.arange(1, trainer.num_updates + 1)
    size = np.minimum(updates * cfg.batch_size, cfg.buffer_size)
    warm = size >= cfg.learning_starts
    steps_before = cfg.gradient_steps * np.concatenate([[0], np.cumsum(warm)[:-1]])
    np.testing.assert_array_equal(metrics["buffer_size"], size)
    assert int(state.steps) == cfg.gradient_steps * warm.sum() and warm.sum() == 4
    assert np.isnan(metrics["step"][~warm]).all() and np.isnan(metrics["stored"][~warm]).all()
    # the reported metric is the mean over the update's steps n, n + 1, …, n + S − 1
    np.testing.assert_array_equal(
        metrics["step"][warm], steps_before[warm] + (cfg.gradient_steps - 1) / 2
    )
    np.testing.assert_array_equal(metrics["stored"][warm], 1.0)


class _ScalarLearner(NamedTuple):
    actor_params: jax.Array
    critic_params: jax.Array
    actor_opt_state: Any
    critic_opt_state: Any
    targets: tuple[jax.Array, jax.Array]  # (θ̄, φ̄)


def test_the_critic_actor_step_steps_the_critic_then_the_actor_at_it_then_the_targets():
    # scalar θ, φ, SGD at rate η: the step's three stages in closed form, checked by hand
    rate, tau, batch = 0.5, 0.25, jnp.float32(3.0)
    tx = optax.sgd(rate)

    def critic_loss(phi, targets, theta, b):  # ∇φ = φ − (b + φ̄ + θ)
        return 0.5 * (phi - (b + targets[1] + theta)) ** 2, phi

    def actor_loss(theta, phi, b):  # ∇θ = θ − φ′ − b
        return 0.5 * (theta - phi - b) ** 2, None

    theta, phi, targets = jnp.float32(1.0), jnp.float32(2.0), (jnp.float32(-1.0), jnp.float32(4.0))
    state = _ScalarLearner(theta, phi, tx.init(theta), tx.init(phi), targets)
    step = learner.critic_actor_step(
        critic_loss, tx, actor_loss, tx, tau=tau, online_of=lambda actor, critic: (actor, critic)
    )
    stepped = jax.jit(step)(state, state.targets, batch)
    new_phi = 2.0 - rate * (2.0 - (3.0 + 4.0 + 1.0))  # 5
    new_theta = 1.0 - rate * (1.0 - new_phi - 3.0)  # 4.5: the actor saw φ′, not φ
    assert float(stepped.critic.params) == new_phi and float(stepped.actor.params) == new_theta
    assert float(stepped.critic.grad_norm) == 6.0 and float(stepped.actor.grad_norm) == 7.0
    assert float(stepped.critic.aux) == 2.0  # the loss's aux at the parameters it stepped from
    want = (tau * new_theta + (1 - tau) * -1.0, tau * new_phi + (1 - tau) * 4.0)
    assert tuple(map(float, stepped.targets)) == want
    applied = stepped.applied_to(state)
    assert (float(applied.actor_params), float(applied.critic_params)) == (new_theta, new_phi)
    assert applied.targets is state.targets  # the targets' field is the caller's to set
