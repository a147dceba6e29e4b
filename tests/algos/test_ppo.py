"""PPO: many seeds under jit(vmap), learning a bandit, Gaussian heads, its config."""

import dataclasses

import jax
import numpy as np
import pytest

import pgjax
from pgjax.algos import networks, ppo
from tests.algos import bandit

BANDIT_CONFIG = ppo.PPOConfig(
    total_timesteps=2048,
    num_envs=4,
    num_steps=32,
    num_minibatches=2,
    update_epochs=2,
    learning_rate=3e-3,
    anneal_lr=False,
    hidden=(16,),
)


def test_two_seeds_train_under_jit_vmap_with_finite_metrics():
    bandit.check_finite_metrics(ppo, BANDIT_CONFIG)


def test_learns_the_better_arm_of_a_bandit():
    bandit.check_learns_the_better_arm(ppo, BANDIT_CONFIG)


def test_gaussian_policies_train_on_pendulum():
    env, params = pgjax.envs.make("Pendulum-v1")
    config = ppo.PPOConfig(
        total_timesteps=512,
        num_envs=2,
        num_steps=64,
        num_minibatches=2,
        update_epochs=1,
        hidden=(8,),
    )
    state, metrics = jax.jit(ppo.make_train(config, env, params))(jax.random.key(0))
    assert np.isfinite(np.asarray(metrics["loss"])).all()
    assert networks.by_role(state.params).policy.log_std.shape == (1,)


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("gamma", 1.5, "PPOConfig.gamma must be in"),
        ("num_minibatches", 3, "a divisor of"),
        ("num_envs", 0, "PPOConfig.num_envs must be a positive int"),
        ("network", "cnn", "one of"),
        ("total_timesteps", 10, "at least one rollout"),
    ],
)
def test_bad_config_values_raise_naming_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        ppo.PPOConfig(**{field: value})


def test_configs_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        ppo.PPOConfig().gamma = 0.5  # type: ignore[misc]
