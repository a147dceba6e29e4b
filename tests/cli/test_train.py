"""pgjax train: a tiny run's files, the same numbers however it was cut, resuming, --help."""

import argparse
import csv
import json
import os
import pathlib
import re
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
import urllib.error

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax import cli
from pgjax.runs import checkpoint, progress, registry, store
from tests import codegen
from tests.cli.tiny import NUM_UPDATES, TINY, refused

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _train(out, *extra):
    return cli.main(
        [
            "train",
            "ppo",
            "ShortCorridor",
            "--seeds",
            "2",
            "--seed",
            "3",
            *TINY,
            "--out",
            str(out),
            "--checkpoint-every",
            "2",
            *extra,
        ]
    )


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One tiny checkpointed 2-seed run with progress on: its folder and console output."""
    out = tmp_path_factory.mktemp("run")
    reports = []
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(progress, "print_progress", reports.append)
        assert _train(out) == 0
    return out, reports


def test_metrics_json_holds_every_update_of_every_seed(run):
    out, _ = run
    contents = json.loads((out / "metrics.json").read_text())
    assert (contents["algo"], contents["env"], contents["seeds"]) == (
        "ppo",
        "ShortCorridor",
        [3, 4],
    )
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
    assert rows[-1]["steps_total"] == rows[-1]["transitions_total"] == str(NUM_UPDATES * 16)
    assert len(rows[0]) == len(set(rows[0]))  # no two columns share a name
    for row in rows:
        if row["episode_return"]:  # empty where no episode completed that update
            float(row["episode_return"])


def test_learning_curve_png_is_written(run):
    out, _ = run
    png = (out / "learning_curve.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 1000


def test_progress_is_reported_after_each_checkpointed_chunk(run):
    _, reports = run  # due every update (5 updates), reported as each 2-update chunk ends
    assert [r.update for r in reports] == [2, 4, NUM_UPDATES]
    assert {r.num_seeds for r in reports} == {2}


def test_rerun_resumes_the_finished_run_and_a_changed_one_is_refused(run, capsys):
    out, _ = run
    first = json.loads((out / "metrics.json").read_text())
    assert _train(out) == 0
    again = json.loads((out / "metrics.json").read_text())
    assert again["metrics"] == first["metrics"]
    assert again["wall_time_s"] >= first["wall_time_s"]  # adds up over invocations
    captured = capsys.readouterr()
    assert f"resuming from update {NUM_UPDATES} of {NUM_UPDATES}" in captured.err
    summary = captured.out
    assert re.search(r"^\s+3\s", summary, re.M) and re.search(r"^\s+4\s", summary, re.M)
    with pytest.raises(SystemExit) as exit_info:
        _train(out, "--set", "learning_rate=0.1")
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "another run" in error and "--overwrite" in error


def test_without_checkpoints_the_run_is_bitwise_the_checkpointed_one(run, tmp_path):
    out, _ = run
    assert (
        cli.main(
            [
                "train",
                "ppo",
                "ShortCorridor",
                "--seeds",
                "2",
                "--seed",
                "3",
                *TINY,
                "--out",
                str(tmp_path),
                "--quiet",
            ]
        )
        == 0
    )
    plain = json.loads((tmp_path / "metrics.json").read_text())
    checkpointed = json.loads((out / "metrics.json").read_text())
    assert plain["metrics"] == checkpointed["metrics"]
    for a, b in zip(
        jax.tree.leaves(store.load(tmp_path).params),
        jax.tree.leaves(store.load(out).params),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    assert not (tmp_path / "checkpoints").exists()


def test_every_run_saves_a_policy_that_loads_and_acts(run):
    out, _ = run
    saved = store.load(out)
    assert (saved.spec.algo, saved.spec.env, saved.spec.seeds) == ("ppo", "ShortCorridor", (3, 4))
    assert saved.step == NUM_UPDATES and saved.spec.config.network == "linear"
    obs = jnp.zeros((5, 1))
    actions = saved.act(saved.params_of_seed(1), obs, jax.random.key(0))
    assert actions.shape == (5,) and set(np.asarray(actions).tolist()) <= {0, 1}
    greedy = saved.act(saved.params_of_seed(1), obs, deterministic=True)
    logits = saved.policy.head(saved.params_of_seed(1), obs).logits
    np.testing.assert_array_equal(greedy, np.argmax(logits, axis=-1))
    status = json.loads((out / "run.json").read_text())
    assert status["status"] == "finished" and status["pgjax_version"] == pgjax.__version__


def test_a_run_saved_by_pgjax_0_1_0_still_loads(run, tmp_path):
    out, _ = run
    old = shutil.copytree(out, tmp_path / "old")
    status = json.loads((old / "run.json").read_text())
    (old / "run.json").write_text(json.dumps({**status, "pgjax_version": "0.1.0"}))
    policy = old / store.POLICY_FILE
    contents = checkpoint.decode(policy, store.POLICY_FORMAT)
    assert contents["pgjax_version"] == pgjax.__version__
    policy.write_bytes(
        checkpoint.encode({**contents, "pgjax_version": "0.1.0"}, store.POLICY_FORMAT)
    )
    saved, now = store.load(old), store.load(out)
    assert saved.spec == now.spec and saved.step == now.step
    for a, b in zip(jax.tree.leaves(saved.params), jax.tree.leaves(now.params), strict=True):
        np.testing.assert_array_equal(a, b)
    assert store.read_spec(old) == now.spec


def test_a_finished_run_given_more_steps_continues_where_nothing_depends_on_the_total(
    tmp_path, capsys
):
    common = [
        "train",
        "ppo",
        "ShortCorridor",
        *TINY[2:],
        "--set",
        "anneal_lr=false",
        "--quiet",
        "--checkpoint-every",
        "2",
    ]
    assert cli.main([*common, "--steps", "48", "--out", str(tmp_path / "a")]) == 0
    capsys.readouterr()
    assert cli.main([*common, "--steps", "80", "--out", str(tmp_path / "a")]) == 0
    assert "resuming from update 3 of 5" in capsys.readouterr().err
    assert cli.main([*common, "--steps", "80", "--out", str(tmp_path / "b")]) == 0
    extended = json.loads((tmp_path / "a" / "metrics.json").read_text())
    direct = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert extended["metrics"] == direct["metrics"]
    assert extended["wall_time_s"] > 0
    # with the learning rate annealed over the total, the run cannot be extended: see
    # test_overwrite_replaces_an_annealed_run_whose_steps_changed


def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["train", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for option in (
        "ALGO",
        "ENV",
        "--seeds",
        "--seed ",
        "--steps",
        "--set",
        "--out",
        "--checkpoint-every",
        "--keep-checkpoints",
        "--overwrite",
        "--devices",
        "--env-shards",
        "--distributed",
        "--quiet",
        "metrics.csv",
        "long format",
        "policy.msgpack",
        "what --steps counts",
    ):
        assert option in text, option


def test_console_script_is_declared():
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert '[project.scripts]\npgjax = "pgjax.cli:main"\n' in pyproject


def test_python_m_pgjax_trains_in_a_fresh_process(tmp_path):
    env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {codegen.FAST}"}
    completed = subprocess.run(
        [sys.executable, "-m", "pgjax", "train", "ppo", "ShortCorridor", *TINY, "--quiet"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert completed.returncode == 0, completed.stderr
    assert "final return" in completed.stdout
    assert "update " not in completed.stderr  # --quiet
    assert not (tmp_path / "policy.msgpack").exists()  # no --out: nothing written


# Runs command lines one after another in one fresh process, each one's stdout and stderr
# (file descriptors 1 and 2, so whatever XLA or JAX would print there too) in files of
# their own, the exit statuses in a file of their own.
ONE_PROCESS = """
import json, os, sys
from pgjax.cli import main
statuses = []
for argv, stdout, stderr in COMMANDS:
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(stdout, "w") as out, open(stderr, "w") as err:
        os.dup2(out.fileno(), 1)
        os.dup2(err.fileno(), 2)
        try:
            try:
                status = main(argv)
            except SystemExit as stop:
                status = stop.code
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            for fd, copy in zip((1, 2), saved):
                os.dup2(copy, fd)
                os.close(copy)
    statuses.append(status)
with open(STATUSES, "w") as file:
    json.dump(statuses, file)
"""


def _in_one_process(commands, folder, env):
    """Each command line's (exit status, stdout, stderr), run in one fresh process."""
    files = [
        (str(folder / f"stdout{index}"), str(folder / f"stderr{index}"))
        for index in range(len(commands))
    ]
    listed = [(argv, out, err) for argv, (out, err) in zip(commands, files, strict=True)]
    statuses = folder / "statuses.json"
    code = f"COMMANDS = {listed!r}\nSTATUSES = {str(statuses)!r}\n{ONE_PROCESS}"
    completed = subprocess.run(
        [sys.executable, "-c", code],
        cwd=folder,
        env=env,
        capture_output=True,
        text=True,
        # a guard against a hang only: ≈35 command lines, ≈3 minutes on a loaded 2-core
        # machine, 10 where other work took most of it (measured, 2026-12-24)
        timeout=1800,
    )
    assert completed.returncode == 0, completed.stderr[-3000:]
    return [
        (status, pathlib.Path(out).read_text(), pathlib.Path(err).read_text())
        for status, (out, err) in zip(json.loads(statuses.read_text()), files, strict=True)
    ]


# Tiny settings per algorithm, each a few updates on the short corridor.
EVERY_ALGORITHM = {
    "ppo": TINY,
    "a2c": [
        "--steps",
        "32",
        "--set",
        "num_envs=2",
        "--set",
        "num_steps=4",
        "--set",
        "network=linear",
    ],
    "reinforce": [
        "--steps",
        "48",
        "--set",
        "num_envs=2",
        "--set",
        "max_episode_steps=8",
        "--set",
        "network=linear",
    ],
    "actor_critic": [
        "--steps",
        "16",
        "--set",
        "num_envs=2",
        "--set",
        "num_steps=1",
        "--set",
        "network=linear",
    ],
    "offpolicy_ac": [
        "--steps",
        "48",
        "--set",
        "num_envs=2",
        "--set",
        "num_steps=4",
        "--set",
        "buffer_size=32",
        "--set",
        "learning_starts=8",
        "--set",
        "minibatch_size=4",
        "--set",
        "gradient_steps=1",
        "--set",
        "hidden=8",
    ],
    "a3c": [
        "--steps",
        "24",
        "--set",
        "num_workers=2",
        "--set",
        "num_envs=1",
        "--set",
        "num_steps=4",
        "--set",
        "staleness=1",
        "--set",
        "network=linear",
    ],
    "impala": [
        "--steps",
        "32",
        "--set",
        "num_workers=2",
        "--set",
        "num_envs=2",
        "--set",
        "num_steps=4",
        "--set",
        "staleness=1",
        "--set",
        "network=linear",
    ],
    "trpo": [
        "--steps",
        "48",
        "--set",
        "num_envs=2",
        "--set",
        "num_steps=8",
        "--set",
        "value_minibatches=1",
        "--set",
        "value_epochs=1",
        "--set",
        "network=linear",
    ],
    "grpo": [
        "--steps",
        "96",
        "--set",
        "num_envs=4",
        "--set",
        "group_size=2",
        "--set",
        "max_episode_steps=8",
        "--set",
        "hidden=8",
    ],
    "es": ["--steps", "96", "--set", "population_size=4", "--set", "max_episode_steps=8"],
    "cem": ["--steps", "96", "--set", "population_size=4", "--set", "max_episode_steps=8"],
    "apg": [
        "--steps",
        "32",
        "--set",
        "num_envs=2",
        "--set",
        "max_episode_steps=8",
        "--set",
        "hidden=8",
    ],
    "dpg": [
        "--steps",
        "48",
        "--set",
        "num_envs=2",
        "--set",
        "num_steps=4",
        "--set",
        "buffer_size=32",
        "--set",
        "learning_starts=8",
        "--set",
        "minibatch_size=4",
        "--set",
        "gradient_steps=1",
        "--set",
        "hidden=8",
    ],
}
# trained on Pendulum-v1 (tests/runs/test_sharding.py too), the rest on the short corridor
CONTINUOUS_ONLY = {
    name
    for name, algorithm in registry.ALGORITHMS.items()
    if "discrete" not in algorithm.action_spaces
}


# The loops the sharding test trains over two devices: every one but the three that
# tests/runs/test_sharding.py checks through the API, each on its test_train settings,
# except A3C's one env per worker, which cannot split in two.
SHARDED_LOOPS = sorted(set(EVERY_ALGORITHM) - {"ppo", "a2c", "es"})
A3C_SPLIT = "a3c num_envs=2"


def _out(folder, name):
    """The --out folder of the command line of that name in `folder`."""
    return folder / re.sub(r"[^\w]", "_", name)


def _every_algorithm_command(algo, out, split_a3c=False):
    """``pgjax train`` of `algo` with its tiny settings; A3C with two envs per worker if
    `split_a3c` (one cannot split over two devices)."""
    env = "Pendulum-v1" if algo in CONTINUOUS_ONLY else "ShortCorridor"
    options = list(EVERY_ALGORITHM[algo])
    if split_a3c:
        options[options.index("num_envs=1")] = "num_envs=2"
    return ["train", algo, env, "--seeds", "2", "--quiet", "--out", str(out), *options]


@pytest.fixture(scope="module")
def four_devices(tmp_path_factory):
    """The command lines that need emulated devices, in one fresh process with four of
    them (the count is fixed when JAX's backend starts, so it needs a process of its
    own): name → (exit status, stdout, stderr), their --out folders under ``folder``.

    - "four devices": a tiny run over all four; "refused mesh": then a mesh they cannot
      hold, refused reading nothing the run before it left.
    - every registered algorithm trained with its tiny settings as ``pgjax train`` trains
      it by default (seeds over as many devices as divide them: 2 of the 4, as on a
      2-core machine), then evaluated (name "ALGO eval");
    - each loop of SHARDED_LOOPS trained again with ``--devices 2 --env-shards 2``
      ("ALGO sharded"), compared with its default run above (A3C's with two envs per
      worker: "a3c num_envs=2").

    One process trains each of these once (before, test_sharding trained the 7 loops
    that test_train also trains in this process a second time, in a process of its own,
    and the four-device run had a third). Its checks are about the command line, files
    and output, or equal to float rounding, so it compiles at codegen.FAST.
    """
    folder = tmp_path_factory.mktemp("four_devices")
    command = ["train", "ppo", "ShortCorridor", *TINY, "--seeds", "2", "--devices", "4"]
    commands = {
        "four devices": [
            *command,
            "--env-shards",
            "2",
            "--set",
            "shuffle=per_env",
            "--out",
            str(_out(folder, "four devices")),
        ],
        # 2 seeds cannot split over 4 devices' seeds axis
        "refused mesh": [*command, "--env-shards", "1"],
    }
    for algo in sorted(EVERY_ALGORITHM):
        out = _out(folder, algo)
        commands[algo] = _every_algorithm_command(algo, out)
        commands[f"{algo} eval"] = ["eval", str(out), "--episodes", "2", "--max-steps", "8"]
    for algo in SHARDED_LOOPS:
        split = algo == "a3c"
        if split:
            commands[A3C_SPLIT] = _every_algorithm_command(algo, _out(folder, A3C_SPLIT), split)
        sharded = _every_algorithm_command(algo, _out(folder, f"{algo} sharded"), split)
        commands[f"{algo} sharded"] = [*sharded, "--devices", "2", "--env-shards", "2"]
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count=4 {codegen.FAST}"}
    results = _in_one_process(list(commands.values()), folder, env)
    return dict(zip(commands, results, strict=True)), folder


def test_train_over_four_emulated_devices_in_a_fresh_process(four_devices):
    """Trains over four emulated devices and is then refused a mesh they cannot hold."""
    results, folder = four_devices
    status, _, err = results["four devices"]
    assert status == 0, err[-3000:]
    contents = json.loads((_out(folder, "four devices") / "metrics.json").read_text())
    assert contents["mesh"] == {"seeds": 2, "envs": 2}
    assert len(contents["metrics"]["loss"]) == 2
    # one progress line per report for all seeds and devices, not one per device
    reports = [line for line in err.splitlines() if line.startswith("update ")]
    assert len(reports) == NUM_UPDATES and "2 seeds" in reports[-1], err
    status, _, err = results["refused mesh"]
    assert status == 2 and err.count("\n") == 1, err[-2000:]
    assert err.startswith("pgjax train: error: --devices 4 --env-shards 1: the 2 seeds")
    assert "4 'seeds' devices" in err


def test_every_registered_algorithm_has_tiny_settings_here():
    assert set(EVERY_ALGORITHM) == set(registry.ALGORITHMS)


@pytest.mark.parametrize("algo", sorted(EVERY_ALGORITHM))
def test_every_algorithm_trains_from_the_command_line(algo, four_devices):
    results, folder = four_devices
    status, out, err = results[algo]
    assert status == 0, err[-3000:]
    assert "final return" in out
    run = _out(folder, algo)
    contents = json.loads((run / "metrics.json").read_text())
    returns = contents["metrics"]["episode_return"]
    assert len(returns) == 2 and len(returns[0]) == contents["num_updates"] >= 2
    assert (run / "learning_curve.png").exists()
    saved = store.load(run)  # every algorithm leaves a policy to evaluate
    status, _, err = results[f"{algo} eval"]
    assert status == 0, err[-3000:]
    evaluation = json.loads((run / "evaluation.json").read_text())
    assert [row["seed"] for row in evaluation["per_seed"]] == list(saved.spec.seeds)
    transitions = np.asarray(contents["transitions_total"])
    steps = np.asarray(contents["steps_total"])
    if registry.get(algo).whole_episodes:  # steps after an episode ended are masked
        assert "transitions" in contents["metrics"] and (transitions <= steps).all()
    else:
        assert (transitions == steps).all()


@pytest.mark.parametrize("algo", SHARDED_LOOPS)
def test_every_other_loop_trains_env_sharded_over_two_devices_as_on_one(algo, four_devices):
    """Moved from tests/runs/test_sharding.py: its unsharded runs are the ones above."""
    results, folder = four_devices
    plain = A3C_SPLIT if algo == "a3c" else algo
    for name in (plain, f"{algo} sharded"):
        status, _, err = results[name]
        assert status == 0, (name, err[-3000:])
    runs = [
        json.loads((_out(folder, name) / "metrics.json").read_text())
        for name in (plain, f"{algo} sharded")
    ]
    worst, same_nans = 0.0, True
    for name, values in runs[0]["metrics"].items():
        a = np.array(values, dtype=float)
        b = np.array(runs[1]["metrics"][name], dtype=float)
        same_nans &= bool(np.array_equal(np.isnan(a), np.isnan(b)))
        both = ~np.isnan(a) & ~np.isnan(b)
        worst = max(
            worst,
            float(np.max(np.abs(a[both] - b[both]) / (1 + np.abs(a[both])), initial=0.0)),
        )
    assert runs[1]["mesh"] == {"seeds": 1, "envs": 2}, algo
    assert same_nans and worst < 1e-5, (algo, worst)


# ------------------------------------------------- what is in --out, --overwrite, stops
def test_a_checkpointed_run_rerun_without_checkpoint_every_is_refused(run, capsys):
    """Training afresh would leave the folder's checkpoints behind the run it then holds,
    and resuming would save none where the user asked for none: the user chooses."""
    out, _ = run
    before = (out / "metrics.json").read_bytes()
    command = ["train", "ppo", "ShortCorridor", "--seeds", "2", "--seed", "3", *TINY]
    for steps in ([], ["--steps", "160"]):  # the same run, and the run extended
        error = refused(capsys, [*command, *steps, "--out", str(out)])
        assert f"--out {out} holds this run's checkpoints" in error, error
        assert f"after update {NUM_UPDATES}" in error
        assert "--checkpoint-every K to resume" in error and "--overwrite" in error
    assert (out / "metrics.json").read_bytes() == before


def test_overwrite_replaces_an_annealed_run_whose_steps_changed(tmp_path, capsys):
    annealed = ["train", "ppo", "ShortCorridor", *TINY[2:], "--quiet", "--checkpoint-every", "2"]
    out = str(tmp_path / "run")
    assert cli.main([*annealed, "--steps", "48", "--out", out]) == 0
    error = refused(capsys, [*annealed, "--steps", "80", "--out", out])
    assert "annealed" in error and "cannot be extended" in error and "--overwrite" in error
    assert cli.main([*annealed, "--steps", "80", "--out", out, "--overwrite"]) == 0
    assert "resuming" not in capsys.readouterr().err  # trained afresh
    assert checkpoint.saved_steps(tmp_path / "run" / "checkpoints") == [4, NUM_UPDATES]
    saved = json.loads((tmp_path / "run" / "run.json").read_text())
    assert saved["status"] == "finished" and saved["config"]["total_timesteps"] == 80


def _every_parser(parser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                yield from _every_parser(child)


def test_no_option_is_abbreviated_on_any_parser(capsys):
    parser, _ = cli._parsers()
    parsers = list(_every_parser(parser))
    assert len(parsers) == 1 + len(cli.COMMANDS)
    assert not any(each.allow_abbrev for each in parsers)
    error = refused(capsys, ["train", "ppo", "ShortCorridor", *TINY, "--env", "CartPole-v1"])
    assert "unrecognized arguments: --env CartPole-v1" in error


def test_the_empty_tuple_is_written_as_parentheses():
    from pgjax.algos import ppo
    from pgjax.cli import _options

    parser = _options.Parser(prog="pgjax train")
    assert _options.config(parser, ppo.PPOConfig, ["hidden=()"], None).hidden == ()
    assert _options.config(parser, ppo.PPOConfig, ["hidden=8, 4"], None).hidden == (8, 4)


def _python(code: str, env=None, **options) -> subprocess.Popen:
    """A fresh process running `code`, its output on pipes."""
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env or {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {codegen.FAST}"},
        **options,
    )


def _main(argv, prelude=""):
    """Code that runs `prelude`, then ``pgjax.cli.main(argv)`` as the process's exit status."""
    return prelude + f"\nimport sys\nfrom pgjax.cli import main\nsys.exit(main({argv!r}))\n"


def _one_line(err: str) -> str:
    assert "Traceback" not in err, err
    assert err.count("\n") == 1, err
    return err


STOP_RUN = ["train", "ppo", "ShortCorridor", *TINY[2:], "--quiet", "--devices", "1"]


def test_sigterm_saves_the_chunk_says_where_it_stopped_and_exits_143(tmp_path):
    command = [*STOP_RUN, "--steps", "8000", "--checkpoint-every", "1", "--out", str(tmp_path)]
    process = _python(_main(command))
    deadline = time.monotonic() + 120
    while not checkpoint.saved_steps(tmp_path / "checkpoints") and time.monotonic() < deadline:
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "Traceback" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("pgjax train: terminated at update ") and "resume" in last, err
    stopped_at = int(last.split("update ")[1].split(" ")[0])
    assert checkpoint.saved_steps(tmp_path / "checkpoints")[-1] == stopped_at < 500
    status = json.loads((tmp_path / "run.json").read_text())
    assert (status["status"], status["updates_done"]) == ("interrupted", stopped_at)


# A stop injected where it is hard to time from outside: the signal sent to the process
# itself from inside the step it interrupts.
SIGNAL_IN = """
import os, signal
from pgjax.runs import checkpoint, store
def send(signum):
    os.kill(os.getpid(), signum)
"""
STOPS = {
    "sigterm during training, no checkpoints": (
        SIGNAL_IN + "checkpoint.train_resumable = lambda *a, **k: send(signal.SIGTERM) or 1 / 0\n",
        128 + signal.SIGTERM,
        "pgjax train: terminated; nothing was saved",
        "interrupted",
    ),
    "a second ctrl-c while the first is being written": (
        SIGNAL_IN
        + """
real_write = store.write_status
def write_status(directory, spec, status, **details):
    if status == "interrupted":
        send(signal.SIGINT)  # ignored: the status is written, the one line said
    return real_write(directory, spec, status, **details)
store.write_status = write_status
checkpoint.train_resumable = lambda *a, **k: send(signal.SIGINT) or 1 / 0
""",
        130,
        "pgjax train: interrupted; nothing was saved",
        "interrupted",
    ),
    "ctrl-c during start-up": (
        """
import os, signal
import pgjax.envs
real_make = pgjax.envs.make
def make(name):
    os.kill(os.getpid(), signal.SIGINT)
    return real_make(name)
pgjax.envs.make = make
""",
        130,
        "pgjax train: interrupted",
        None,  # nothing written yet
    ),
}


@pytest.mark.parametrize("case", sorted(STOPS))
def test_a_stop_by_signal_anywhere_is_one_line_and_leaves_the_status_said(case, tmp_path):
    prelude, status, line, saved = STOPS[case]
    process = _python(_main([*STOP_RUN, "--out", str(tmp_path)], prelude))
    _, err = process.communicate(timeout=120)
    assert process.returncode == status, err[-2000:]
    assert _one_line(err).startswith(line), err
    run_file = tmp_path / "run.json"
    assert (json.loads(run_file.read_text())["status"] if run_file.exists() else None) == saved


def test_an_environment_whose_data_cannot_be_fetched_is_one_line(tmp_path, capsys, monkeypatch):
    """In this process: the fault is an exception met building the environment."""

    def offline(url, filename, directory="/tmp/mnist"):
        raise urllib.error.URLError(socket.gaierror(-2, "Name or service not known"))

    monkeypatch.setattr("gymnax.utils.load_mnist._download", offline)
    with pytest.raises(SystemExit) as stop:
        cli.main(["train", "ppo", "MNISTBandit-bsuite", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert stop.value.code == 1, err[-2000:]
    assert "environment 'MNISTBandit-bsuite' cannot be built here" in _one_line(err)
    assert "Name or service not known" in err
    assert not (tmp_path / "run.json").exists()


def test_a_mesh_the_env_batch_cannot_split_is_refused_naming_devices_and_nothing_is_left(
    tmp_path,
):
    """Found only when the program is traced, after run.json was written: it is removed."""
    out = tmp_path / "run"
    command = ["train", "ppo", "ShortCorridor", "--set", "num_envs=3", "--set", "num_steps=8"]
    command += ["--set", "network=linear", "--devices", "2", "--quiet", "--out", str(out)]
    process = _python(_main(command), env={**os.environ, "XLA_FLAGS": codegen.FAST})
    _, err = process.communicate(timeout=120)
    assert process.returncode == 2, err[-2000:]
    error = _one_line(err)
    assert error.startswith("pgjax train: error: --devices 2: the env batch (3 environments")
    assert not (out / "run.json").exists()


def test_a_count_found_beyond_int32_only_when_traced_leaves_no_run_behind(tmp_path, capsys):
    """PPO's optimiser counts updates × epochs × minibatches (here 2048 per update) in
    int32: 1.5 million updates are too many for it, though too few to be traced up front."""
    command = ["train", "ppo", "ShortCorridor", "--steps", str(1_500_000 * 16), "--quiet"]
    for field in ("num_envs=2", "num_steps=8", "network=linear", "update_epochs=128"):
        command += ["--set", field]
    command += ["--set", "num_minibatches=16", "--out", str(tmp_path)]
    error = refused(capsys, command)
    assert error.startswith("pgjax train: error: --steps 24000000: a count of the training")
    assert "int32" in error and not (tmp_path / "run.json").exists()
