"""Config parts: every field checked by its own declaration, defaults changed by define."""

import dataclasses

import pytest

from pgjax.algos import a2c, a3c, config, dpg, offpolicy_ac, ppo
from pgjax.runs import registry


@pytest.mark.parametrize(
    "check, good, bad",
    [
        (config.positive_int, [1, 10**9], [0, -1, 1.0, True, "2", None]),
        (config.nonnegative_int, [0, 3], [-1, 0.5, False]),
        (config.positive, [1e-9, 2], [0, -1.0, True, "1", None, float("nan")]),
        (config.nonnegative, [0, 0.0, 5], [-1e-9, "0"]),
        (config.unit_interval, [0, 0.5, 1], [-0.1, 1.1, True]),
        (config.boolean, [True, False], [0, 1, "true"]),
        (config.widths, [(), (8,), (64, 64)], [[64], (0,), (8.0,), "64"]),
        (config.open_interval(0, 1), [0.5], [0, 1]),
        (config.open_interval(0, 1, closed_high=True), [1, 0.2], [0, 1.5]),
        (config.one_of("a", "b"), ["a"], ["c", None]),
        (config.optional(config.positive_int), [None, 3], [0, "3"]),
    ],
)
def test_checks_accept_exactly_their_values(check, good, bad):
    assert all(check(value) for value in good)
    assert not any(check(value) for value in bad)


def test_define_changes_defaults_and_keeps_each_fields_check():
    assert a2c.A2CConfig().num_envs == 8 and ppo.PPOConfig().num_envs == 4
    assert a3c.A3CConfig().num_envs == 2 and a3c.A3CConfig().learning_rate == 7e-4
    with pytest.raises(ValueError, match="A2CConfig.num_envs must be a positive int, got 0"):
        a2c.A2CConfig(num_envs=0)
    with pytest.raises(TypeError, match="no part declares a field 'num_env'"):
        config.define(num_env=3)(type("Broken", (config.Rollout,), {}))


@pytest.mark.parametrize("name", registry.names())
def test_every_field_of_every_registered_loops_config_has_a_check(name):
    cls = registry.config_class(name)
    unchecked = [f.name for f in dataclasses.fields(cls) if "check" not in f.metadata]
    assert not unchecked, (cls.__name__, unchecked)


def test_part_conditions_run_after_the_field_checks():
    with pytest.raises(ValueError, match="PPOConfig.total_timesteps must be at least one rollout"):
        ppo.PPOConfig(total_timesteps=10)
    with pytest.raises(ValueError, match="PPOConfig.num_minibatches must be a divisor"):
        ppo.PPOConfig(num_minibatches=3)


# The off-policy configs' fields in the order saved runs hold them: run.json's config, and
# the repr of it that a checkpoint's fingerprint compares, so a reorder stops their
# checkpoints from resuming (the shared parts keep these places, see config.py).
ROLLOUT_FIELDS = [
    "learning_rate",
    "anneal_lr",
    "max_grad_norm",
    "network",
    "hidden",
    "activation",
    "total_timesteps",
    "num_envs",
    "num_steps",
    "buffer_size",
    "learning_starts",
    "gradient_steps",
    "minibatch_size",
    "critic_learning_rate",
    "gamma",
    "tau",
]


@pytest.mark.parametrize(
    "cls, own",
    [
        (offpolicy_ac.OffPolicyACConfig, ["ent_coef", "actor_update", "max_ratio"]),
        (dpg.DPGConfig, ["exploration_noise"]),
    ],
)
def test_the_off_policy_configs_keep_their_saved_field_order(cls, own):
    assert [f.name for f in dataclasses.fields(cls)] == ROLLOUT_FIELDS + own
    assert [f.name for f in dataclasses.fields(config.Discounting)] == ["gamma", "gae_lambda"]


def test_the_replay_part_checks_its_fields_in_every_loop_that_uses_it():
    for cls in (offpolicy_ac.OffPolicyACConfig, dpg.DPGConfig):
        name = cls.__name__
        with pytest.raises(ValueError, match=f"{name}.minibatch_size must be a positive int"):
            cls(minibatch_size=0)
        with pytest.raises(ValueError, match=f"{name}.critic_learning_rate must be > 0"):
            cls(critic_learning_rate=0.0)
        with pytest.raises(ValueError, match=f"{name}.learning_starts must be an int in"):
            cls(buffer_size=64, learning_starts=65)
        with pytest.raises(ValueError, match=f"{name}.tau must be in"):
            cls(tau=-0.1)
        cls(buffer_size=64, learning_starts=64, num_envs=4, num_steps=16)  # the edge holds
        with pytest.raises(ValueError, match=f"{name}.buffer_size must be at least one"):
            cls(buffer_size=64, learning_starts=0, num_envs=5, num_steps=13)
