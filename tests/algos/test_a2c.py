"""A2C: many seeds under jit(vmap), learning a bandit, linear-feature policies, its config."""

import jax
import numpy as np
import pytest

import pgjax
from pgjax.algos import a2c, networks
from tests.algos import bandit

BANDIT_CONFIG = a2c.A2CConfig(
    total_timesteps=2048, num_envs=8, num_steps=8, learning_rate=3e-2, anneal_lr=False, hidden=(16,)
)


def test_two_seeds_train_under_jit_vmap_with_finite_metrics():
    bandit.check_finite_metrics(a2c, BANDIT_CONFIG)


def test_learns_the_better_arm_of_a_bandit():
    bandit.check_learns_the_better_arm(a2c, BANDIT_CONFIG)


def test_linear_feature_policy_trains():
    env, params = pgjax.envs.make("CartPole-v1")
    config = a2c.A2CConfig(total_timesteps=400, network="linear")
    state, metrics = jax.jit(a2c.make_train(config, env, params))(jax.random.key(0))
    assert networks.by_role(state.params).policy.theta.shape == (5, 2)
    assert np.isfinite(np.asarray(metrics["loss"])).all()


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("advantage", "td", "A2CConfig.advantage must be one of"),
        ("learning_rate", -1.0, "A2CConfig.learning_rate must be > 0"),
    ],
)
def test_bad_config_values_raise_naming_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        a2c.A2CConfig(**{field: value})
