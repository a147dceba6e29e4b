"""Smoke tests of the throughput and scaling benchmarks: small, in-process, a few seconds."""

import dataclasses
import json
import pathlib

import pytest

from pgjax.runs import registry

BENCHMARKS = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def bench_modules(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))  # the scripts import their helpers
    import scaling
    import throughput

    return throughput, scaling


def test_throughput_covers_every_training_loop(bench_modules):
    throughput, _ = bench_modules
    assert set(throughput.LOOPS) == set(registry.ALGORITHMS) == set(throughput.COUNTED)


def test_throughput_loop_against_its_ceiling(bench_modules, tmp_path, capsys):
    throughput, _ = bench_modules
    out, figure = tmp_path / "throughput.json", tmp_path / "throughput.png"
    throughput.main(
        ["--quick", "--parts", "loops", "--loops", "a2c", "--json", str(out), "--plot", str(figure)]
    )
    assert "ceiling steps/s" in capsys.readouterr().out
    results = json.loads(out.read_text())
    (row,) = results["every_loop"]["rows"]
    assert (row["algo"], row["num_envs"], row["num_steps"]) == ("a2c", 8, 5)
    assert row["steps"] == row["updates"] * 40 and row["loop_steps_per_s"] > 0
    assert row["ratio"] == pytest.approx(row["ceiling_s"] / row["loop_s"])
    assert set(results["load_average"]) == {"start", "end"} and figure.stat().st_size > 0


def test_scaling_end_to_end_on_one_point(bench_modules, tmp_path, monkeypatch, capsys):
    _, scaling = bench_modules
    monkeypatch.setattr(
        scaling, "QUICK_AXES", (scaling.Axis("num_envs", (4,), {"num_steps": 8, "seeds": 1}),)
    )
    out, figure = tmp_path / "scaling.json", tmp_path / "scaling.png"
    scaling.main(["--quick", "--json", str(out), "--plot", str(figure)])
    assert "PPO steps/s" in capsys.readouterr().out
    results = json.loads(out.read_text())
    (row,) = results["rows"]
    assert (row["batch"], row["steps"]) == (32, 32 * row["updates"])
    assert (
        row["memory"]["total"] == sum(row["memory"][k] for k in ("argument", "output", "temp")) > 0
    )
    assert row["rss_peak"] >= row["rss_start"] > 0 and figure.stat().st_size > 0


def test_scaling_growth_and_memory_fit(bench_modules):
    _, scaling = bench_modules
    rows = [
        {
            "num_envs": n,
            "num_steps": 8,
            "seeds": 1,
            "batch": 8 * n,
            "ppo_steps_per_s": 100.0 * n,
            "ceiling_steps_per_s": 1000.0,
            "memory": {"total": 1000 + 50 * 8 * n},
        }
        for n in (8, 4)
    ]
    axis = dataclasses.asdict(scaling.Axis("num_envs", (4, 8), {"num_steps": 8, "seeds": 1}))
    (step,) = scaling.growth(rows, axis)
    assert (step["from"], step["to"], step["ppo_gain"], step["ceiling_gain"]) == (4, 8, 2, 1)
    fit = scaling.memory_per_step(rows)
    assert fit["bytes_per_env_step"] == pytest.approx(50)
    assert fit["fixed_bytes"] == pytest.approx(1000)
    assert scaling.memory_per_step(rows[:1]) is None


def test_scaling_points_share_the_base_point(bench_modules):
    _, scaling = bench_modules
    points = scaling.points(scaling.AXES)
    assert len(points) == len({tuple(p.values()) for p in points})
    assert {"num_envs": 16, "num_steps": 128, "seeds": 1} in points
    assert len(points) == sum(len(a.values) for a in scaling.AXES) - 1  # 16 × 128 shared


def test_devices_benchmark_on_the_devices_there_are(monkeypatch, tmp_path, capsys):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import devices

    out, figure = tmp_path / "devices.json", tmp_path / "devices.png"
    devices.main(["--quick", "--algos", "es", "--json", str(out), "--plot", str(figure)])
    assert "collectives in the program" in capsys.readouterr().out
    rows = json.loads(out.read_text())["rows"]
    assert rows[0]["devices"] == 1 and rows[0]["collectives"]["all-reduce"] == 0
    assert all(row["steps_per_s"] > 0 for row in rows) and figure.stat().st_size > 0


def test_every_learning_task_builds_its_trainer(monkeypatch):
    # each task's loop, config and env as learning.py builds them, traced and not run:
    # a task that can no longer be built fails here, not 50 minutes into the benchmark
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import jax
    import learning

    import pgjax

    for name, task in learning.TASKS.items():
        env, env_params = pgjax.envs.make(task.env)
        trainer = task.algo.make_train(task.config, env, env_params)
        state = jax.eval_shape(trainer.init, jax.random.key(0))
        assert jax.tree.leaves(state), name


@pytest.fixture
def learning_module(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import learning

    return learning


def test_binomial_tail_is_scipys(learning_module):
    from scipy import stats

    for n in (1, 8, 16):
        for p in (0.0, 0.05, 0.5, 17 / 18, 1.0):
            for k in range(n + 2):
                assert learning_module.binomial_tail(k, n, p) == pytest.approx(
                    stats.binom.sf(k - 1, n, p), abs=1e-12
                ), (k, n, p)


def test_each_bar_is_the_highest_its_false_alarm_rate_allows(learning_module):
    # the rule of learning.py's docstring, recomputed with scipy for every task and for
    # other judged seed counts, and the Bonferroni claim: with every rate at p̂, a run of
    # every task fails somewhere with probability at most α
    from scipy import stats

    tasks = learning_module.TASKS
    counted = [t for t in tasks.values() if t.calibrated]
    floor = 1 - learning_module.FAMILY_ALPHA / len(counted)
    for seeds in (4, 8, 16):
        all_pass = 1.0
        for name, task in tasks.items():
            k = learning_module.need(task, seeds)
            assert task.calibrated is None or 0 <= task.calibrated <= 16, name
            if not task.calibrated:
                assert k == 0, name
                continue
            p = (task.calibrated + 1) / 18
            assert stats.binom.sf(k - 1, seeds, p) >= floor, (name, seeds)
            assert k == seeds or stats.binom.sf(k, seeds, p) < floor, (name, seeds)
            all_pass *= stats.binom.sf(k - 1, seeds, p)
        assert 1 - all_pass <= learning_module.FAMILY_ALPHA


def test_calibration_bars_use_the_new_count_and_keep_unmeasured_tasks(learning_module):
    import calibrate_learning

    bars = calibrate_learning.bars({"trpo-cartpole": 16, "apg-pendulum": 16})
    assert bars["trpo-cartpole"]["need"] == learning_module.need(
        learning_module.TASKS["ppo-cartpole"]
    )  # now as a 16/16 task
    assert bars["apg-pendulum"]["need"] == 0  # its bar does not measure it
    assert 0 < bars["trpo-cartpole"]["false_alarm"] < learning_module.FAMILY_ALPHA
