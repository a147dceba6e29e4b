"""The whole-episode rollout: one complete episode per env, masked after it ends."""

import jax
import jax.numpy as jnp
import numpy as np

import pgjax
from pgjax.algos import networks, ppo, rollout


def test_first_episode_mask_against_a_loop():
    rng = np.random.default_rng(0)
    terminated = rng.random((12, 5)) < 0.2
    truncated = (rng.random((12, 5)) < 0.1) & ~terminated
    expected = np.zeros((12, 5), bool)
    for env in range(5):
        for t in range(12):
            expected[t, env] = True
            if terminated[t, env] or truncated[t, env]:
                break
    actual = rollout.first_episode_mask(jnp.asarray(terminated), jnp.asarray(truncated))
    np.testing.assert_array_equal(np.asarray(actual), expected)


def _cartpole_batch(num_steps):
    env, params = pgjax.envs.make("CartPole-v1")
    model = networks.for_env(env, params, ppo.PPOConfig(hidden=(8,)))
    net = model.init(jax.random.key(0), jnp.zeros((4,)))
    run = rollout.make_episode_rollout(env, params, model.apply, 6, num_steps)
    return jax.jit(run)(net, jax.random.key(1))


def test_every_env_contributes_exactly_one_whole_episode():
    batch = _cartpole_batch(rollout.max_episode_steps(pgjax.envs.make("CartPole-v1")[1]))
    tr, mask = batch.transitions, np.asarray(batch.mask)
    done = np.asarray(tr.terminated | tr.truncated)
    assert (np.sum(done & mask, axis=0) == 1).all()  # each kept episode ends inside
    lengths = mask.sum(axis=0)
    assert (mask[0]).all() and (lengths >= 1).all()
    np.testing.assert_allclose(float(batch.stats.count), 6)
    np.testing.assert_allclose(float(batch.stats.length_sum), lengths.sum())
    np.testing.assert_allclose(float(batch.stats.return_sum),
                               np.sum(np.where(mask, np.asarray(tr.reward), 0.0)))


def test_a_shorter_rollout_cuts_the_episode_at_its_last_step():
    batch = _cartpole_batch(5)  # CartPole episodes last far longer than 5 steps at first
    mask = np.asarray(batch.mask)
    assert mask.all()
    assert float(batch.stats.count) == 6  # cut at the last step: still one episode each


def test_max_episode_steps_is_the_time_limit_or_the_smaller_cap():
    _, params = pgjax.envs.make("CartPole-v1")
    assert rollout.max_episode_steps(params) == 500
    assert rollout.max_episode_steps(params, 100) == 100
    assert rollout.max_episode_steps(params, 10_000) == 500
