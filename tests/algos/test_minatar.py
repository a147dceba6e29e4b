"""MinAtar's image observations: the networks flatten each [10, 10, C] frame themselves."""

import jax
import numpy as np
import pytest

import pgjax
from pgjax.algos import actor_critic, ppo


def test_ppo_trains_on_breakout_minatar_frames():
    env, env_params = pgjax.envs.make("Breakout-MinAtar")
    assert env.observation_space(env_params).shape == (10, 10, 4)
    config = ppo.PPOConfig(
        total_timesteps=2 * 4 * 16,
        num_envs=4,
        num_steps=16,
        num_minibatches=1,
        update_epochs=1,
        hidden=(16,),
        activation="relu",
    )
    state, metrics = jax.jit(ppo.make_train(config, env, env_params))(jax.random.key(0))
    # the first layers see the 10 × 10 × 4 frame as one 400-vector
    kernels = [
        leaf.shape
        for path, leaf in jax.tree_util.tree_leaves_with_path(state.params)
        if "Dense_0" in jax.tree_util.keystr(path) and leaf.ndim == 2
    ]
    assert (400, 16) in kernels
    assert state.env.obs.shape == (4, 10, 10, 4)
    for name, value in metrics.items():
        if name not in ("episode_return", "episode_length"):  # NaN without a finished episode
            assert np.all(np.isfinite(np.asarray(value))), name


def test_actor_critic_takes_frames_with_its_network_critic_and_refuses_a_linear_one():
    env, env_params = pgjax.envs.make("Breakout-MinAtar")
    network_critic = actor_critic.ActorCriticVariantConfig(num_envs=2, hidden=(8,))
    trainer = actor_critic.make_train(network_critic, env, env_params)
    assert jax.eval_shape(trainer.init, jax.random.key(0)).env.obs.shape == (2, 10, 10, 4)
    for linear in (dict(value_critic="linear"), dict(actor_weight="q", network="linear")):
        with pytest.raises(ValueError, match="linear critics need flat observations"):
            actor_critic.make_train(
                actor_critic.ActorCriticVariantConfig(**linear), env, env_params
            )
