"""pgjax bench runs a benchmark script; pgjax envs and algos list what exists."""

import json
import pathlib
import re

from pgjax import cli
from pgjax.cli import bench as bench_command
from pgjax.runs import registry

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_bench_runs_a_benchmark_script_with_its_options(tmp_path, capfd):
    out = tmp_path / "population.json"
    assert cli.main(["bench", "population", "--quick", "--json", str(out)]) == 0
    assert "env ceiling steps/s" in capfd.readouterr().out
    assert json.loads(out.read_text())["rows"][0]["members"] == 256


def test_every_benchmark_script_is_offered_by_bench():
    scripts = {path.stem for path in (ROOT / "benchmarks").glob("[!_]*.py")}
    assert scripts == set(bench_command.BENCHMARKS)


def test_envs_lists_every_environment_with_its_action_space_and_algorithms(capsys):
    assert cli.main(["envs"]) == 0
    lines = capsys.readouterr().out.splitlines()
    cartpole = next(line for line in lines if line.startswith("CartPole-v1 "))
    pendulum = next(line for line in lines if line.startswith("Pendulum-v1 "))
    assert "discrete, 2 actions" in cartpole and "offpolicy_ac" in cartpole
    assert "continuous" in pendulum and "offpolicy_ac" not in pendulum and "ppo" in pendulum
    assert any(line.startswith("ShortCorridor ") for line in lines)


def test_algos_lists_what_each_acts_in_and_what_its_steps_count(capsys):
    assert cli.main(["algos"]) == 0
    text = capsys.readouterr().out
    assert "offpolicy_ac" in text and "acts in: discrete action spaces" in text
    assert text.count("--steps counts:") == len(registry.ALGORITHMS) and "masked out" in text
    kinds = {name: algorithm.kind for name, algorithm in registry.ALGORITHMS.items()}
    assert {kinds["es"], kinds["cem"]} == {registry.POPULATION}  # derivative-free
    assert set(kinds.values()) == {registry.GRADIENT, registry.POPULATION}
    for name, kind in kinds.items():
        assert re.search(rf"^{name} .*\n\s+a {kind} loop, acts in", text, re.M), name
    for name in registry.PRESETS:  # one line each: the loop they configure
        assert re.search(rf"^{name} +grpo as .*\(a preset", text, re.M), name
