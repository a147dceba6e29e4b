"""The pgjax command line: a tiny run's files, resuming, one-line usage errors, --help."""

import csv
import json
import os
import pathlib
import re
import subprocess
import sys

import pytest

from pgjax import cli

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = ["--steps", "80", "--set", "num_envs=2", "--set", "num_steps=8", "--set",
        "network=linear", "--set", "num_minibatches=1", "--set", "update_epochs=1"]
NUM_UPDATES = 5  # 80 steps / (2 envs × 8 steps)


def _train(out, *extra):
    return cli.main(["train", "ppo", "ShortCorridor", "--seeds", "2", "--seed", "3", *TINY,
                     "--out", str(out), "--checkpoint-every", "2", *extra])


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One tiny checkpointed 2-seed run with progress on: its folder and console output."""
    out = tmp_path_factory.mktemp("run")
    reports = []
    with_progress = cli.progress.with_progress

    def with_recorded_progress(trainer, every, **kwargs):
        return with_progress(trainer, every, reports.append, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(cli.progress, "with_progress", with_recorded_progress)
        assert _train(out) == 0
    return out, reports


def test_metrics_json_holds_every_update_of_every_seed(run):
    out, _ = run
    contents = json.loads((out / "metrics.json").read_text())
    assert (contents["algo"], contents["env"], contents["seeds"]) == ("ppo", "ShortCorridor",
                                                                      [3, 4])
    assert contents["config"]["network"] == "linear"
    assert contents["num_updates"] == NUM_UPDATES
    for name in ("episode_return", "episodes", "loss", "approx_kl"):
        values = contents["metrics"][name]
        assert len(values) == 2 and all(len(row) == NUM_UPDATES for row in values), name
    assert [row["seed"] for row in contents["summary"]] == [3, 4]


def test_metrics_csv_is_long_format_one_row_per_seed_and_update(run):
    out, _ = run
    with (out / "metrics.csv").open() as file:
        rows = list(csv.DictReader(file))
    assert len(rows) == 2 * NUM_UPDATES
    assert [(row["seed"], row["update"]) for row in rows[:2]] == [("3", "1"), ("3", "2")]
    assert rows[-1]["env_steps"] == str(NUM_UPDATES * 16)
    for row in rows:
        if row["episode_return"]:  # empty where no episode completed that update
            float(row["episode_return"])


def test_learning_curve_png_is_written(run):
    out, _ = run
    png = (out / "learning_curve.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 1000


def test_progress_is_reported_from_the_checkpointed_loop(run):
    _, reports = run
    assert [r.update for r in reports] == list(range(1, NUM_UPDATES + 1))
    assert {r.num_seeds for r in reports} == {2}


def test_rerun_resumes_the_finished_run_and_a_changed_one_is_refused(run, capsys):
    out, _ = run
    first = json.loads((out / "metrics.json").read_text())["metrics"]
    assert _train(out) == 0
    assert json.loads((out / "metrics.json").read_text())["metrics"] == first
    summary = capsys.readouterr().out
    assert re.search(r"^\s+3\s", summary, re.M) and re.search(r"^\s+4\s", summary, re.M)
    with pytest.raises(SystemExit) as exit_info:
        _train(out, "--set", "learning_rate=0.1")
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "config (checkpoint: " in error


@pytest.mark.parametrize("argv, names", [
    (["train", "sac", "CartPole-v1"], ["a2c", "ppo"]),
    (["train", "ppo", "NoSuchEnv-v0"], ["CartPole-v1", "ShortCorridor"]),
    (["train", "ppo", "CartPole-v1", "--set", "lr=0.1"], ["learning_rate (float)", "num_envs"]),
    (["train", "a2c", "CartPole-v1", "--set", "gae=1"], ["gae_lambda (float)", "n (int)"]),
    (["train", "ppo", "CartPole-v1", "--set", "num_envs=two"], ["num_envs", "int"]),
    (["train", "ppo", "CartPole-v1", "--set", "anneal_lr=maybe"], ["anneal_lr", "bool"]),
    (["train", "ppo", "CartPole-v1", "--set", "gamma=2"], ["gamma", "[0, 1]"]),
    (["train", "ppo", "CartPole-v1", "--set", "network=cnn"], ["mlp", "linear"]),
    (["train", "ppo", "CartPole-v1", "--seeds", "0"], ["--seeds", "positive int"]),
    (["train", "ppo", "CartPole-v1", "--checkpoint-every", "5"], ["--out"]),
    (["train", "ppo", "CartPole-v1", "--steps", "9", "--set", "total_timesteps=9"],
     ["--steps"]),
    (["train", "ppo", "CartPole-v1", "--devices", "64"], ["--devices 64", "available"]),
    (["train", "ppo", "CartPole-v1", "--devices", "none"], ["--devices", "positive int"]),
    (["train", "ppo", "CartPole-v1", "--env-shards", "64"], ["--env-shards", "divisor"]),
    ([], ["COMMAND"]),
    (["bench", "speed"], ["estimators", "variance"]),
    (["variance", "ShortCorridor", "--estimators", "magic"], ["magic", "reward_to_go"]),
    (["variance", "ShortCorridor", "--samples", "100"], ["--episodes"]),
    (["variance", "ShortCorridor", "--checkpoint", "runs"], ["--theta"]),
    (["variance", "CartPole-v1", "--episodes", "10"], ["--samples"]),
    (["variance", "CartPole-v1", "--samples", "100"], ["multiples of 16"]),
    (["variance", "NoSuchEnv-v0"], ["CartPole-v1"]),
    (["variance", "ShortCorridor", "--theta", "1"], ["random"]),
])
def test_bad_options_exit_with_one_line_naming_the_valid_choices(argv, names, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and error.startswith("pgjax"), error
    for name in names:
        assert name in error, (name, error)


def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["train", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for option in ("ALGO", "ENV", "--seeds", "--seed ", "--steps", "--set", "--out",
                   "--checkpoint-every", "--devices", "--env-shards", "--distributed",
                   "--quiet", "metrics.csv", "long format"):
        assert option in text, option


def test_console_script_is_declared():
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert '[project.scripts]\npgjax = "pgjax.cli:main"\n' in pyproject


def test_python_m_pgjax_trains_in_a_fresh_process(tmp_path):
    completed = subprocess.run(
        [sys.executable, "-m", "pgjax", "train", "ppo", "ShortCorridor", *TINY, "--quiet"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )
    assert completed.returncode == 0, completed.stderr
    assert "final return" in completed.stdout
    assert "update " not in completed.stderr  # --quiet


def test_train_over_four_emulated_devices_in_a_fresh_process(tmp_path):
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    completed = subprocess.run(
        [sys.executable, "-m", "pgjax", "train", "ppo", "ShortCorridor", *TINY, "--seeds", "2",
         "--devices", "4", "--env-shards", "2", "--set", "shuffle=per_env",
         "--out", str(tmp_path)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )
    assert completed.returncode == 0, completed.stderr[-3000:]
    contents = json.loads((tmp_path / "metrics.json").read_text())
    assert contents["mesh"] == {"seeds": 2, "envs": 2}
    assert len(contents["metrics"]["loss"]) == 2
    # one progress line per report for all seeds and devices, not one per device
    reports = [line for line in completed.stderr.splitlines() if line.startswith("update ")]
    assert len(reports) == NUM_UPDATES and "2 seeds" in reports[-1], completed.stderr
    refused = subprocess.run(  # 2 seeds cannot split over 4 devices' seeds axis
        [sys.executable, "-m", "pgjax", "train", "ppo", "ShortCorridor", *TINY, "--seeds", "2",
         "--devices", "4", "--env-shards", "1"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1, refused.stderr[-2000:]
    assert "2 seeds" in refused.stderr and "'seeds'" in refused.stderr


# Tiny settings per algorithm, each a few updates on the short corridor.
EVERY_ALGORITHM = {
    "ppo": TINY,
    "a2c": ["--steps", "32", "--set", "num_envs=2", "--set", "num_steps=4",
            "--set", "network=linear"],
    "reinforce": ["--steps", "48", "--set", "num_envs=2", "--set", "max_episode_steps=8",
                  "--set", "network=linear"],
    "actor_critic": ["--steps", "16", "--set", "num_envs=2", "--set", "num_steps=1",
                     "--set", "network=linear"],
    "offpolicy_ac": ["--steps", "48", "--set", "num_envs=2", "--set", "num_steps=4",
                     "--set", "buffer_size=32", "--set", "learning_starts=8",
                     "--set", "minibatch_size=4", "--set", "gradient_steps=1",
                     "--set", "hidden=8"],
    "a3c": ["--steps", "24", "--set", "num_workers=2", "--set", "num_envs=1",
            "--set", "num_steps=4", "--set", "staleness=1", "--set", "network=linear"],
    "trpo": ["--steps", "48", "--set", "num_envs=2", "--set", "num_steps=8",
             "--set", "value_minibatches=1", "--set", "value_epochs=1",
             "--set", "network=linear"],
    "es": ["--steps", "96", "--set", "population_size=4", "--set", "max_episode_steps=8"],
    "cem": ["--steps", "96", "--set", "population_size=4", "--set", "max_episode_steps=8"],
}


def test_every_registered_algorithm_has_tiny_settings_here():
    assert set(EVERY_ALGORITHM) == set(cli.ALGORITHMS)


@pytest.mark.parametrize("algo", sorted(EVERY_ALGORITHM))
def test_every_algorithm_trains_from_the_command_line(algo, tmp_path, capsys):
    assert cli.main(["train", algo, "ShortCorridor", "--seeds", "2", "--quiet",
                     "--out", str(tmp_path), *EVERY_ALGORITHM[algo]]) == 0
    assert "final return" in capsys.readouterr().out
    contents = json.loads((tmp_path / "metrics.json").read_text())
    returns = contents["metrics"]["episode_return"]
    assert len(returns) == 2 and len(returns[0]) == contents["num_updates"] >= 2
    assert (tmp_path / "learning_curve.png").exists()


def test_variance_on_a_tabular_world_prints_the_table_and_writes_json_and_png(tmp_path, capsys):
    json_path, png_path = tmp_path / "v.json", tmp_path / "v.png"
    names = ["reward_to_go", "true_v_baseline", "gae(0.9)"]
    assert cli.main(["variance", "ShortCorridor", "--episodes", "5,20", "--repeats", "30",
                     "--estimators", ";".join(names), "--json", str(json_path),
                     "--plot", str(png_path)]) == 0
    out, err = capsys.readouterr()
    assert "exact ∇J₁" in out and "n = 20 per estimate" in out
    # progress on stderr, one line per estimator (or family) and size
    assert "at n = 20: done" in err
    for name in names:
        assert name in out
    contents = json.loads(json_path.read_text())
    assert contents["env"] == "ShortCorridor" and len(contents["reference_gradient"]) == 2
    for name in names:
        row = contents["estimators"][name]
        assert row["num_samples"] == [5, 20]
        for stat in ("bias_norm", "trace", "snr", "cosine", "cosine_between"):
            assert len(row[stat]) == 2 and len(row[f"{stat}_se"]) == 2, stat
    assert png_path.read_bytes().startswith(b"\x89PNG")


def test_variance_on_a_gymnax_env_uses_a_large_sample_reference(tmp_path, capsys):
    assert cli.main(["variance", "CartPole-v1", "--samples", "64,128", "--repeats", "4",
                     "--reference-samples", "256", "--estimators", "reward_to_go;gae(0.95)",
                     "--out", str(tmp_path / "run")]) == 0
    out = capsys.readouterr().out
    assert "mean of 256 samples of reward_to_go" in out and "gae(0.95)" in out
    contents = json.loads((tmp_path / "run" / "variance.json").read_text())
    assert set(contents["estimators"]) == {"reward_to_go", "gae(0.95)"}
    assert (tmp_path / "run" / "variance.png").read_bytes().startswith(b"\x89PNG")


def test_variance_at_the_policy_of_a_checkpointed_training_run(tmp_path, capsys):
    assert cli.main(["train", "ppo", "CartPole-v1", "--quiet", "--out", str(tmp_path),
                     "--checkpoint-every", "2", *TINY]) == 0
    assert cli.main(["variance", "CartPole-v1", "--checkpoint", str(tmp_path), "--samples",
                     "64", "--repeats", "4", "--reference-samples", "128",
                     "--estimators", "reward_to_go"]) == 0
    assert f"checkpoint {tmp_path}" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # a run on another environment is refused
        cli.main(["variance", "Acrobot-v1", "--checkpoint", str(tmp_path)])
    assert "trained on CartPole-v1" in capsys.readouterr().err


def test_bench_runs_a_benchmark_script_with_its_options(tmp_path, capsys):
    out = tmp_path / "population.json"
    assert cli.main(["bench", "population", "--quick", "--json", str(out)]) == 0
    assert "env ceiling steps/s" in capsys.readouterr().out
    assert json.loads(out.read_text())["rows"][0]["members"] == 256


def test_every_benchmark_script_is_offered_by_bench():
    scripts = {path.stem for path in (ROOT / "benchmarks").glob("[!_]*.py")}
    assert scripts == set(cli.BENCHMARKS)
