"""Bandits the loops must learn: one context for PPO and A2C, two for ES and CEM."""

import functools

import jax
import jax.numpy as jnp
import numpy as np

import pgjax
from pgjax.algos import networks

BANDIT_REWARDS = [[0.0, 1.0]]  # one context; action 1 is better


def _bandit():
    return pgjax.envs.make(
        "OneStepMDP", context_probs=[1.0], mean_rewards=BANDIT_REWARDS, reward_noise_std=0.5
    )


@functools.cache
def run(module, config):
    """Two seeds of `module`'s loop under jit(vmap) on the bandit."""
    env, params = _bandit()
    trainer = module.make_train(config, env, params)
    state, metrics = jax.jit(jax.vmap(trainer))(jax.random.split(jax.random.key(0), 2))
    return env, params, state, metrics


def check_finite_metrics(module, config):
    _, _, _, metrics = run(module, config)
    for key, values in metrics.items():
        values = np.asarray(values)
        assert values.shape == (2, config.num_updates), key
        if key in ("episode_return", "episode_length"):
            values = values[np.asarray(metrics["episodes"]) > 0]
        assert np.isfinite(values).all(), key
    assert (np.asarray(metrics["episodes"]) > 0).all()  # one-step episodes end every step


def check_learns_the_better_arm(module, config):
    env, params, state, metrics = run(module, config)
    model = networks.for_env(env, params, config)
    obs = jnp.ones((1, 1))  # the one context's observation
    for seed in range(2):
        seed_params = jax.tree.map(lambda x, s=seed: x[s], state.params)
        head, _ = model.apply(seed_params, obs)
        p_better = float(jax.nn.softmax(head.logits)[0, 1])
        assert p_better > 0.9, (seed, p_better)
    returns = np.asarray(metrics["episode_return"])
    # mean reward rises from ≈ 0.5 (uniform) towards 1; SE of a 4-update mean ≈ 0.02
    assert (returns[:, -4:].mean(axis=1) > returns[:, :4].mean(axis=1) + 0.2).all()


CONTEXTS = dict(context_probs=[0.5, 0.5], mean_rewards=[[0.0, 1.0], [1.0, 0.0]])


@functools.cache
def search_run(module, config, seed=0):
    """Two seeds of a derivative-free loop under jit(vmap) on a two-context bandit, where
    the greedy policy earns 1 only if it picks the right arm in both contexts."""
    env, params = pgjax.envs.make("OneStepMDP", **CONTEXTS)
    trainer = module.make_train(config, env, params)
    return jax.jit(jax.vmap(trainer))(jax.random.split(jax.random.key(seed), 2))


def check_search_learns_both_contexts(module, config, seed=0):
    _, metrics = search_run(module, config, seed)
    for key, values in metrics.items():
        assert np.isfinite(np.asarray(values)).all(), key
    returns = np.asarray(metrics["episode_return"])
    assert returns.shape == (2, 30)
    np.testing.assert_allclose(returns[:, -5:], 1.0)
    assert returns[:, 0].mean() < 1.0
