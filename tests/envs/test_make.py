"""pgjax.envs.make: ours by name with parameter overrides, gymnax's as a fallback."""

import socket
import urllib.error

import gymnax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pgjax import envs


@pytest.mark.parametrize(
    "name, cls",
    [
        ("ShortCorridor", envs.ShortCorridor),
        ("AliasedGridworld", envs.AliasedGridworld),
        ("RockPaperScissors", envs.RockPaperScissors),
        ("OneStepMDP", envs.OneStepMDP),
    ],
)
def test_make_builds_ours_with_default_params(name, cls):
    env, params = envs.make(name)
    assert isinstance(env, cls) and isinstance(env, gymnax.environments.environment.Environment)
    assert env.name == name
    same = jax.tree.map(np.array_equal, params, env.default_params)
    assert all(jax.tree.leaves(same))


def test_overrides_replace_params_fields():
    _, params = envs.make("AliasedGridworld", max_steps_in_episode=7, discount=0.5)
    assert params.max_steps_in_episode == 7 and params.discount == 0.5
    _, params = envs.make("RockPaperScissors", opponent_strategy=[1, 0, 0], best_responds=True)
    assert params.opponent_strategy.dtype == jnp.float32 and params.best_responds


def test_one_step_mdp_takes_its_shape_from_the_tables():
    env, params = envs.make("OneStepMDP", mean_rewards=np.zeros((4, 3)))
    assert (env.num_contexts, env.num_actions) == (4, 3)
    np.testing.assert_allclose(params.context_probs, 0.25)
    with pytest.raises(ValueError, match="context_probs"):
        envs.make("OneStepMDP", mean_rewards=np.zeros((4, 3)), context_probs=[0.5, 0.5])
    with pytest.raises(ValueError, match="mean_rewards"):
        envs.make("OneStepMDP", mean_rewards=np.zeros(4))


def test_unknown_override_lists_the_valid_fields():
    with pytest.raises(TypeError, match="max_steps_in_episode") as error:
        envs.make("ShortCorridor", max_steps=10)
    assert "max_steps" in str(error.value) and "discount" in str(error.value)


def test_gymnax_names_fall_back_to_gymnax_make():
    env, params = envs.make("CartPole-v1", max_steps_in_episode=200)
    assert env.name == "CartPole-v1" and params.max_steps_in_episode == 200
    with pytest.raises(TypeError, match="gravity"):
        envs.make("CartPole-v1", gravty=1.0)


def test_unknown_name_suggests_close_names_and_the_listing():
    with pytest.raises(ValueError, match="did you mean 'ShortCorridor'") as error:
        envs.make("Corridor")
    assert "`pgjax envs` lists them all" in str(error.value)
    assert set(envs.names()) >= {"ShortCorridor", "OneStepMDP", "CartPole-v1"}


@pytest.mark.parametrize(
    "failure, cause",
    [
        (
            urllib.error.URLError(socket.gaierror(-2, "Name or service not known")),
            "the download failed ([Errno -2] Name or service not known)",
        ),
        (PermissionError(13, "Permission denied"), "reading its data failed (Permission denied)"),
    ],
)
def test_an_env_that_cannot_be_built_here_names_itself_and_the_cause(monkeypatch, failure, cause):
    # MNISTBandit-bsuite downloads MNIST when made: offline that was a urllib traceback
    def fails(name, **kwargs):
        raise failure

    monkeypatch.setattr(gymnax, "make", fails)
    with pytest.raises(envs.EnvUnavailableError) as error:
        envs.make("MNISTBandit-bsuite")
    message = str(error.value)
    assert message.startswith("environment 'MNISTBandit-bsuite' cannot be built here: ")
    assert message.endswith(cause) and "\n" not in message
    assert isinstance(error.value, ValueError) and error.value.cause is failure
