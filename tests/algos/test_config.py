"""Config parts: every field checked by its own declaration, defaults changed by define."""

import dataclasses
import re

import jax
import jax.numpy as jnp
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


# The off-policy configs' fields in the order saved runs hold them (run.json's config).
# Run identity no longer depends on it (fingerprints are canonical, sorted by name: see
# tests/runs/test_checkpoint.py); the order is kept so that files of 0.2.0 and now diff.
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


# Sweepability, by declaration: every field of every registered config is declared as a
# pytree leaf (may be traced) or static (fixes shapes or control flow, with its reason).
def _registry_configs():
    from pgjax.runs import registry

    return sorted(registry.ALGORITHMS.items())


def _env_for(algorithm):
    import pgjax

    return pgjax.envs.make(
        "ShortCorridor" if "discrete" in algorithm.action_spaces else "Pendulum-v1"
    )


@pytest.mark.parametrize("name, algorithm", _registry_configs(), ids=lambda v: str(v)[:12])
def test_every_field_of_every_registered_config_declares_leaf_or_static(name, algorithm):
    cls = algorithm.config_class
    for field in dataclasses.fields(cls):
        assert {"check", "static"} <= set(field.metadata), (cls.__name__, field.name)
    leaves, static = config.leaf_fields(cls), config.static_fields(cls)
    assert sorted(leaves + static) == sorted(f.name for f in dataclasses.fields(cls))
    hints = __import__("typing").get_type_hints(cls)
    for field in leaves:  # a leaf is a real number (or None): ints, strings, bools fix code
        assert hints[field] in (float, float | None), (cls.__name__, field)
    # the pytree's leaves are exactly the leaf fields that hold a number
    instance = cls()
    flat, _ = jax.tree_util.tree_flatten_with_path(instance)
    assert [path[0].name for path, _ in flat] == [
        f for f in leaves if getattr(instance, f) is not None
    ]


@pytest.mark.parametrize("name, algorithm", _registry_configs(), ids=lambda v: str(v)[:12])
def test_every_leaf_field_traces_through_build_init_and_update_without_changing_shapes(
    name, algorithm
):
    """With every leaf field a traced float32 at once, the loop builds, initialises and
    takes one update, and its state has the same shapes as with the concrete config."""
    env, env_params = _env_for(algorithm)
    cls = algorithm.config_class
    # a number for each leaf that is None by default: 0.5, or 2.0 where its check wants more
    checks = {f.name: f.metadata["check"] for f in dataclasses.fields(cls)}
    concrete = cls(
        **{
            f: 0.5 if checks[f](0.5) else 2.0
            for f in config.leaf_fields(cls)
            if getattr(cls(), f) is None
        }
    )

    def one_update(cfg, key):
        trainer = algorithm.make_train(cfg, env, env_params)
        return trainer.update(trainer.init(key))

    key = jax.random.key(0)
    expected = jax.eval_shape(lambda k: one_update(concrete, k), key)
    traced_leaves = jax.tree.map(lambda v: jax.ShapeDtypeStruct((), jnp.float32), concrete)
    assert len(jax.tree.leaves(traced_leaves)) == len(config.leaf_fields(cls))
    got = jax.eval_shape(one_update, traced_leaves, key)
    assert jax.tree.structure(got) == jax.tree.structure(expected)
    for g, e in zip(jax.tree.leaves(got), jax.tree.leaves(expected), strict=True):
        assert (g.shape, g.dtype) == (e.shape, e.dtype)


@pytest.mark.parametrize("name, algorithm", _registry_configs(), ids=lambda v: str(v)[:12])
def test_every_static_field_is_refused_inside_one_program_with_its_declarations_line(
    name, algorithm
):
    from pgjax.runs import sweep

    cls = algorithm.config_class
    instance = cls()
    for field in config.static_fields(cls):
        reason = config.static_reason(cls, field)
        words = f"{cls.__name__}.{field} is static ({reason}), so it cannot vary inside one"
        with pytest.raises(ValueError) as error:
            sweep.stack([instance, instance], [field])
        assert str(error.value).startswith(words) and "\n" not in str(error.value)
        with pytest.raises(ValueError, match=re.escape(words)):
            sweep.with_leaves(instance, {field: getattr(instance, field)})


def test_the_rule_and_the_declarations_that_override_it():
    from pgjax.algos import cem

    assert config.static_reason(ppo.PPOConfig, "num_envs") == config.SHAPES
    assert config.static_reason(ppo.PPOConfig, "learning_rate") is None
    assert config.static_reason(ppo.PPOConfig, "max_grad_norm") is None  # optional(positive)
    assert "number of elites" in config.static_reason(cem.CEMConfig, "elite_fraction")
    assert "numpy" in config.static_reason(dpg.DPGConfig, "exploration_noise")
    # define() keeps the declaration of the field whose default it changes
    assert config.static_reason(a2c.A2CConfig, "num_envs") == config.SHAPES


def test_a_config_rebuilt_from_its_leaves_skips_the_checks_a_new_one_runs():
    base = ppo.PPOConfig()
    rebuilt = jax.tree.map(lambda v: -1.0, base)  # what JAX may unflatten with
    assert rebuilt.learning_rate == -1.0 and rebuilt.num_envs == base.num_envs
    with pytest.raises(ValueError, match="PPOConfig.ent_coef must be ≥ 0, got -1.0"):
        dataclasses.replace(rebuilt)  # a new config from the same values is checked
    assert jax.tree.unflatten(*reversed(jax.tree.flatten(base))) == base
