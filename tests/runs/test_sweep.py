"""Sweeps: the grid, which fields trace, and a grid × seeds equal to its configs run alone."""

import dataclasses

import jax
import numpy as np
import pytest

import pgjax
from pgjax.algos import cem, ppo
from pgjax.algos.layout import SEED_AXIS
from pgjax.runs import checkpoint, sweep

ENV, ENV_PARAMS = pgjax.envs.make("ShortCorridor")
TINY = ppo.PPOConfig(
    total_timesteps=5 * 16,
    num_envs=2,
    num_steps=8,
    network="linear",
    num_minibatches=1,
    update_epochs=1,
)
SEEDS = [3, 4]
SWEEPS = {"learning_rate": [3e-2, 1e-3], "num_minibatches": [1, 2]}
# Against jax.jit(jax.vmap(trainer)) every chunked run agrees to float rounding only (the
# initial state is a program of its own there, see pgjax.runs.checkpoint).
ROUNDING = dict(rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def result():
    return sweep.train("ppo", ENV, ENV_PARAMS, TINY, SWEEPS, SEEDS)


@pytest.fixture(scope="module")
def alone(result):
    """Each grid point's config trained alone as pgjax train trains it: (trainer, result)."""
    keys = jax.vmap(jax.random.key)(np.asarray(SEEDS))
    runs = []
    for config in result.configs:
        trainer = ppo.make_train(config, ENV, ENV_PARAMS)
        runs.append(
            (
                trainer,
                checkpoint.train_resumable(
                    trainer, keys, None, trainer.num_updates, seed_axis=SEED_AXIS
                ),
            )
        )
    return runs


def test_grid_is_every_combination_last_field_fastest():
    assert sweep.grid({"a": [1, 2], "b": ["x", "y", "z"]}) == [
        {"a": a, "b": b} for a in (1, 2) for b in ("x", "y", "z")
    ]


def test_float_fields_that_only_enter_the_arithmetic_are_traced_the_rest_static():
    traced, programs = sweep.plan(TINY, SWEEPS)
    assert traced == ["learning_rate"]
    assert [program.static for program in programs] == [
        {"num_minibatches": 1},
        {"num_minibatches": 2},
    ]
    # CEM turns its elite fraction into a number of elites: a float that changes shapes
    search = cem.CEMConfig(population_size=4, max_episode_steps=8, total_timesteps=96)
    traced, programs = sweep.plan(search, {"elite_fraction": [0.25, 0.5], "smoothing": [0.0, 0.5]})
    assert traced == ["smoothing"] and len(programs) == 2
    # a leaf swept with None among its values: None selects other code, so it is static
    traced, programs = sweep.plan(TINY, {"max_grad_norm": [None, 0.5], "clip_eps": [0.1, 0.2]})
    assert traced == ["clip_eps"] and [p.static for p in programs] == [
        {"max_grad_norm": None},
        {"max_grad_norm": 0.5},
    ]


def test_each_grid_point_equals_its_config_trained_alone_as_pgjax_train_does_bitwise(result, alone):
    """The traced learning rate gives the same bits as the constant of a run of its own
    (both through checkpoint.train_resumable, as pgjax train runs every run)."""
    for point, metrics, config, (_, run) in zip(
        result.points, result.metrics, result.configs, alone, strict=True
    ):
        assert config == dataclasses.replace(TINY, **point)
        expected = run.metrics
        assert sorted(metrics) == sorted(expected)
        for name, values in expected.items():
            np.testing.assert_array_equal(metrics[name], np.asarray(values), f"{point} {name}")


def test_each_grid_point_keeps_its_final_policy_as_its_config_alone_ends(result, alone):
    for params, (trainer, run) in zip(result.policies, alone, strict=True):
        expected = jax.vmap(trainer.policy.params_of)(run.state)
        assert jax.tree.structure(params) == jax.tree.structure(expected)
        for got, want in zip(jax.tree.leaves(params), jax.tree.leaves(expected), strict=True):
            assert got.shape[0] == len(SEEDS)
            np.testing.assert_array_equal(got, np.asarray(want))


def test_stack_lays_the_swept_leaves_of_checked_configs_into_arrays():
    configs = [dataclasses.replace(TINY, learning_rate=rate) for rate in (0.1, 0.2, 0.3)]
    stacked = sweep.stack(configs, ["learning_rate"])
    np.testing.assert_array_equal(stacked.learning_rate, np.float32([0.1, 0.2, 0.3]))
    assert stacked.gamma == TINY.gamma and stacked.num_envs == TINY.num_envs
    with pytest.raises(ValueError, match="PPOConfig.gamma differs among the configs but is"):
        sweep.stack([TINY, dataclasses.replace(TINY, gamma=0.5)], ["learning_rate"])
    with pytest.raises(ValueError, match="PPOConfig.num_envs is static .an int: it sets"):
        sweep.stack([TINY, dataclasses.replace(TINY, num_envs=4)], [])
    no_clip = dataclasses.replace(TINY, max_grad_norm=None)
    with pytest.raises(ValueError, match="PPOConfig.max_grad_norm: None selects other code"):
        sweep.stack([TINY, no_clip], ["max_grad_norm"])


def test_each_grid_point_equals_its_config_under_jit_vmap_to_rounding(result):
    assert result.points == sweep.grid(SWEEPS)
    keys = jax.vmap(jax.random.key)(np.asarray(SEEDS))
    for point, metrics in zip(result.points, result.metrics, strict=True):
        alone = ppo.make_train(dataclasses.replace(TINY, **point), ENV, ENV_PARAMS)
        _, expected = jax.jit(jax.vmap(alone))(keys)
        assert sorted(metrics) == sorted(expected)
        for name, values in expected.items():
            np.testing.assert_allclose(
                metrics[name], np.asarray(values), err_msg=f"{point} {name}", **ROUNDING
            )


def test_the_learning_rates_really_differ(result):
    by_rate = {
        point["learning_rate"]: metrics["loss"]
        for point, metrics in zip(result.points, result.metrics, strict=True)
        if point["num_minibatches"] == 1
    }
    assert not np.allclose(by_rate[3e-2], by_rate[1e-3])


def test_summary_ranks_configs_by_mean_final_return_over_seeds(result):
    summary = result.summary()
    means = [row["final_return_mean"] for row in summary]
    assert means == sorted(means, reverse=True)
    for row in summary:
        metrics = result.metrics[row["point"]]
        finals = [
            sweep.final_and_best(r, e)[0]
            for r, e in zip(metrics["episode_return"], metrics["episodes"], strict=True)
        ]
        assert row["final_return_mean"] == pytest.approx(np.mean(finals))
        assert row["final_return_std"] == pytest.approx(np.std(finals))


@pytest.mark.parametrize(
    "sweeps, words",
    [
        ({"learning_rat": [1e-3]}, "no field 'learning_rat'"),
        ({"learning_rate": []}, "no values for learning_rate"),
        ({"learning_rate": [1e-3, -1.0]}, "PPOConfig.learning_rate must be > 0"),
        ({"learning_rate": [1e-3, 0.001]}, "learning_rate=0.001 is given twice"),
        ({"hidden": [(8,), (4,), (8,)]}, r"hidden=\(8,\) is given twice"),
    ],
)
def test_bad_sweeps_are_refused_naming_the_field(sweeps, words):
    with pytest.raises(ValueError, match=words):
        sweep.train("ppo", ENV, ENV_PARAMS, TINY, sweeps, SEEDS)
