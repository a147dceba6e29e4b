"""Networks name their parameters by role; heads sample, score and rank actions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pgjax.algos import networks


@pytest.mark.parametrize("network", ["mlp", "linear"])
def test_actor_critic_parameters_are_policy_and_value(network):
    model = networks.ActorCritic(3, True, network, (8,))
    params = model.init(jax.random.key(0), jnp.zeros((2, 4)))
    assert set(params["params"]) == {"policy", "value"}
    roles = networks.ActorCriticParams.of(params)
    assert roles.merged() == params
    policy = networks.PolicyNet(3, True, network, (8,))
    value = networks.ValueNet(network, (8,))
    obs = jax.random.normal(jax.random.key(1), (5, 4))
    head, v = model.apply(params, obs)
    np.testing.assert_array_equal(head.logits, policy.apply({"params": roles.policy}, obs).logits)
    np.testing.assert_array_equal(v, value.apply({"params": roles.value}, obs))


def test_a_shared_torso_cannot_be_split_by_role():
    model = networks.ActorCritic(2, False, "mlp", (8,), shared_torso=True)
    params = model.init(jax.random.key(0), jnp.zeros((1, 3)))
    assert set(params["params"]) == {"torso", "policy", "value"}
    assert params["params"]["policy"]["log_std"].shape == (2,)
    with pytest.raises(ValueError, match="shared torso"):
        networks.ActorCriticParams.of(params)
