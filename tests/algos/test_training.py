"""PPO and A2C: many seeds under jit(vmap), learning on a bandit, truncation, configs."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnax.environments.classic_control import cartpole

import pgjax
from pgjax.algos import a2c, networks, ppo, rollout

BANDIT_REWARDS = [[0.0, 1.0]]  # one context; action 1 is better


def _bandit():
    return pgjax.envs.make(
        "OneStepMDP", context_probs=[1.0], mean_rewards=BANDIT_REWARDS, reward_noise_std=0.5
    )


TINY = {
    "ppo": (ppo, ppo.PPOConfig(total_timesteps=2048, num_envs=4, num_steps=32,
                               num_minibatches=2, update_epochs=2, learning_rate=3e-3,
                               anneal_lr=False, hidden=(16,))),
    "a2c": (a2c, a2c.A2CConfig(total_timesteps=2048, num_envs=8, num_steps=8,
                               learning_rate=3e-2, anneal_lr=False, hidden=(16,))),
}


@functools.cache
def _bandit_run(name):
    module, config = TINY[name]
    env, params = _bandit()
    trainer = module.make_train(config, env, params)
    state, metrics = jax.jit(jax.vmap(trainer))(jax.random.split(jax.random.key(0), 2))
    return env, params, config, state, metrics


@pytest.mark.parametrize("name", sorted(TINY))
def test_two_seeds_train_under_jit_vmap_with_finite_metrics(name):
    _, _, config, _, metrics = _bandit_run(name)
    for key, values in metrics.items():
        values = np.asarray(values)
        assert values.shape == (2, config.num_updates), key
        if key in ("episode_return", "episode_length"):
            values = values[np.asarray(metrics["episodes"]) > 0]
        assert np.isfinite(values).all(), key
    assert (np.asarray(metrics["episodes"]) > 0).all()  # one-step episodes end every step


@pytest.mark.parametrize("name", sorted(TINY))
def test_learns_the_better_arm_of_a_bandit(name):
    env, params, config, state, metrics = _bandit_run(name)
    model = networks.for_env(env, params, config)
    obs = jnp.ones((1, 1))  # the one context's observation
    for seed in range(2):
        seed_params = jax.tree.map(lambda x, s=seed: x[s], state.params)
        head, _ = model.apply(seed_params, obs)
        p_better = float(jax.nn.softmax(head.logits)[0, 1])
        assert p_better > 0.9, (name, seed, p_better)
    returns = np.asarray(metrics["episode_return"])
    # mean reward rises from ≈ 0.5 (uniform) towards 1; SE of a 4-update mean ≈ 0.02
    assert (returns[:, -4:].mean(axis=1) > returns[:, :4].mean(axis=1) + 0.2).all()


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
    for t, n in zip(*np.nonzero(truncated), strict=True):
        obs = np.asarray(tr.obs[t, n])
        x, x_dot, theta, theta_dot = (jnp.asarray(v) for v in obs)
        state = cartpole.EnvState(time=2, x=x, x_dot=x_dot, theta=theta, theta_dot=theta_dot)
        true_next, *_ = env.step_env(jax.random.key(0), state, tr.action[t, n], params)
        np.testing.assert_allclose(next_value[t, n], np.asarray(true_next) @ np.arange(1.0, 5.0),
                                   rtol=1e-5)
        if t + 1 < tr.obs.shape[0]:
            assert not np.isclose(next_value[t, n], value[t + 1, n])


def test_completed_episode_returns_only():
    env, params = pgjax.envs.make("CartPole-v1", max_steps_in_episode=5)

    def apply_fn(_, obs):
        return networks.Categorical(jnp.zeros(obs.shape[:-1] + (2,))), jnp.zeros(obs.shape[:-1])

    run = rollout.make_rollout(env, params, apply_fn, num_steps=12)
    _, tr, stats = run(None, rollout.reset(jax.random.key(3), env, params, 3), jax.random.key(4))
    done = np.asarray(tr.terminated | tr.truncated)
    assert stats.count == done.sum()
    # CartPole pays 1 per step, so each completed episode's return is its length ≤ 5;
    # the partial episodes at the rollout's start and end are not counted
    assert stats.return_sum == stats.length_sum
    assert 0 < float(stats.mean_return()) <= 5


def test_gaussian_policies_train_on_pendulum():
    env, params = pgjax.envs.make("Pendulum-v1")
    config = ppo.PPOConfig(total_timesteps=512, num_envs=2, num_steps=64, num_minibatches=2,
                           update_epochs=1, hidden=(8,))
    state, metrics = jax.jit(ppo.make_train(config, env, params))(jax.random.key(0))
    assert np.isfinite(np.asarray(metrics["loss"])).all()
    assert state.params["params"]["_PolicyHead_0"]["log_std"].shape == (1,)


def test_linear_feature_policy_trains():
    env, params = pgjax.envs.make("CartPole-v1")
    config = a2c.A2CConfig(total_timesteps=400, network="linear")
    state, metrics = jax.jit(a2c.make_train(config, env, params))(jax.random.key(0))
    assert state.params["params"]["theta"].shape == (5, 2)
    assert np.isfinite(np.asarray(metrics["loss"])).all()


@pytest.mark.parametrize(
    "config_class,field,value,message",
    [
        (ppo.PPOConfig, "gamma", 1.5, "PPOConfig.gamma must be in"),
        (ppo.PPOConfig, "num_minibatches", 3, "a divisor of"),
        (ppo.PPOConfig, "num_envs", 0, "PPOConfig.num_envs must be a positive int"),
        (ppo.PPOConfig, "network", "cnn", "one of"),
        (ppo.PPOConfig, "total_timesteps", 10, "at least one rollout"),
        (a2c.A2CConfig, "advantage", "td", "A2CConfig.advantage must be one of"),
        (a2c.A2CConfig, "learning_rate", -1.0, "A2CConfig.learning_rate must be > 0"),
    ],
)
def test_bad_config_values_raise_naming_the_field(config_class, field, value, message):
    with pytest.raises(ValueError, match=message):
        config_class(**{field: value})


def test_configs_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        ppo.PPOConfig().gamma = 0.5  # type: ignore[misc]
