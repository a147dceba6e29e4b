"""Rollouts: truncation bootstraps from the final observation, completed-episode stats, and
the whole-episode rollout (one complete episode per env, masked after it ends)."""

import jax
import jax.numpy as jnp
import numpy as np
from gymnax.environments.classic_control import cartpole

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
    net = jax.jit(model.init)(jax.random.key(0), jnp.zeros((4,)))  # one program, not op by op
    run = rollout.make_episode_rollout(env, params, model.apply, 6, num_steps)
    return jax.jit(run)(net, jax.random.key(1))


def test_every_env_contributes_exactly_one_whole_episode():
    batch, stats = _cartpole_batch(rollout.max_episode_steps(pgjax.envs.make("CartPole-v1")[1]))
    tr, mask = batch.transitions, np.asarray(batch.mask)
    done = np.asarray(tr.terminated | tr.truncated)
    assert (np.sum(done & mask, axis=0) == 1).all()  # each kept episode ends inside
    lengths = mask.sum(axis=0)
    assert (mask[0]).all() and (lengths >= 1).all()
    np.testing.assert_allclose(float(stats.count), 6)
    np.testing.assert_allclose(float(stats.length_sum), lengths.sum())
    np.testing.assert_allclose(
        float(stats.return_sum), np.sum(np.where(mask, np.asarray(tr.reward), 0.0))
    )


def test_a_shorter_rollout_cuts_the_episode_at_its_last_step():
    batch, stats = _cartpole_batch(5)  # CartPole episodes last far longer than 5 steps at first
    mask = np.asarray(batch.mask)
    assert mask.all()
    assert float(stats.count) == 6  # cut at the last step: still one episode each


def test_max_episode_steps_is_the_time_limit_or_the_smaller_cap():
    _, params = pgjax.envs.make("CartPole-v1")
    assert rollout.max_episode_steps(params) == 500
    assert rollout.max_episode_steps(params, 100) == 100
    assert rollout.max_episode_steps(params, 10_000) == 500


def test_rollout_bootstraps_truncation_from_the_final_observation():
    env, params = pgjax.envs.make("CartPole-v1", max_steps_in_episode=3)

    def apply_fn(_, obs):  # a "critic" whose value identifies the observation
        return networks.Categorical(jnp.zeros(obs.shape[:-1] + (2,))), obs @ jnp.arange(1.0, 5.0)

    run = jax.jit(rollout.make_rollout(env, params, apply_fn, num_steps=8))
    start = rollout.reset(jax.random.key(1), env, params, num_envs=2)
    _, tr, _ = run(None, start, jax.random.key(2))
    truncated = np.asarray(tr.truncated)
    assert truncated.any() and not np.asarray(tr.terminated)[truncated].any()
    value, next_value = np.asarray(tr.value), np.asarray(tr.next_value)
    done = truncated | np.asarray(tr.terminated)
    # inside an episode the successor is the next step's state
    np.testing.assert_allclose(next_value[:-1][~done[:-1]], value[1:][~done[:-1]], rtol=1e-6)
    # at a time limit it is the state the agent reached, recomputed here from the dynamics
    # (CartPole's state is its observation), not the auto-reset state the next step sees
    step_env = jax.jit(env.step_env)  # every cut below one program, not op by op
    for t, n in zip(*np.nonzero(truncated), strict=True):
        obs = np.asarray(tr.obs[t, n])
        x, x_dot, theta, theta_dot = (jnp.asarray(v) for v in obs)
        state = cartpole.EnvState(time=2, x=x, x_dot=x_dot, theta=theta, theta_dot=theta_dot)
        true_next, *_ = step_env(jax.random.key(0), state, tr.action[t, n], params)
        np.testing.assert_allclose(
            next_value[t, n], np.asarray(true_next) @ np.arange(1.0, 5.0), rtol=1e-5
        )
        if t + 1 < tr.obs.shape[0]:
            assert not np.isclose(next_value[t, n], value[t + 1, n])


def test_completed_episode_returns_only():
    env, params = pgjax.envs.make("CartPole-v1", max_steps_in_episode=5)

    def apply_fn(_, obs):
        return networks.Categorical(jnp.zeros(obs.shape[:-1] + (2,))), jnp.zeros(obs.shape[:-1])

    run = jax.jit(rollout.make_rollout(env, params, apply_fn, num_steps=12))  # one program
    _, tr, stats = run(None, rollout.reset(jax.random.key(3), env, params, 3), jax.random.key(4))
    done = np.asarray(tr.terminated | tr.truncated)
    assert stats.count == done.sum()
    # CartPole pays 1 per step, so each completed episode's return is its length ≤ 5;
    # the partial episodes at the rollout's start and end are not counted
    assert stats.return_sum == stats.length_sum
    assert 0 < float(stats.mean_return()) <= 5
