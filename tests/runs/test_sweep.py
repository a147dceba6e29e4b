"""Sweeps: the grid, which fields trace, and a grid × seeds equal to its configs run alone."""

import dataclasses

import jax
import numpy as np
import pytest

import pgjax
from pgjax.algos import cem, ppo
from pgjax.runs import sweep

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
# The grid's program differs from each config's own in where the values live (traced
# scalars instead of constants XLA may fold) and in its vmap width, so agreement is to
# float32 rounding of a few updates' worth of operations, not bitwise.
ROUNDING = dict(rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def result():
    return sweep.train("ppo", ENV, ENV_PARAMS, TINY, SWEEPS, SEEDS)


def test_grid_is_every_combination_last_field_fastest():
    assert sweep.grid({"a": [1, 2], "b": ["x", "y", "z"]}) == [
        {"a": a, "b": b} for a in (1, 2) for b in ("x", "y", "z")
    ]


def test_float_fields_that_only_enter_the_arithmetic_are_traced_the_rest_static():
    traced, programs = sweep.plan("ppo", TINY, ENV, ENV_PARAMS, SWEEPS)
    assert traced == ["learning_rate"]
    assert [program.static for program in programs] == [
        {"num_minibatches": 1},
        {"num_minibatches": 2},
    ]
    # CEM turns its elite fraction into a number of elites: a float that changes shapes
    search = cem.CEMConfig(population_size=4, max_episode_steps=8, total_timesteps=96)
    traced, programs = sweep.plan(
        "cem", search, ENV, ENV_PARAMS, {"elite_fraction": [0.25, 0.5], "smoothing": [0.0, 0.5]}
    )
    assert traced == ["smoothing"] and len(programs) == 2


def test_each_grid_point_equals_its_config_trained_alone(result):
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
    ],
)
def test_bad_sweeps_are_refused_naming_the_field(sweeps, words):
    with pytest.raises(ValueError, match=words):
        sweep.train("ppo", ENV, ENV_PARAMS, TINY, sweeps, SEEDS)
