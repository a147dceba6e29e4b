"""pgjax train --distributed: two local processes train one run, with the one-process metrics.

Every run is fresh ``python -m pgjax`` processes on CPU with one XLA device each, so a
mesh of two devices exists only if the two processes found each other through
``jax.distributed`` (JAX's coordinator on 127.0.0.1), and their collectives run over
gloo, JAX's CPU collectives.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from pgjax import cli

TIMEOUT_S = 150  # for all processes of one run together; a hang fails the test
# A tiny PPO on CartPole-v1, 4 seeds: 4 updates of 4 envs × 8 steps, an 8-8 MLP, two
# epochs of one minibatch, at a learning rate at which the policy visibly moves.
TINY_PPO = [
    "ppo",
    "CartPole-v1",
    "--seeds",
    "4",
    "--steps",
    "128",
    "--set",
    "num_envs=4",
    "--set",
    "num_steps=8",
    "--set",
    "hidden=8,8",
    "--set",
    "num_minibatches=1",
    "--set",
    "update_epochs=2",
    "--set",
    "learning_rate=0.01",
    "--quiet",
]
# Variables from which jax.distributed.initialize() would take a cluster's processes
# instead of the ones the test starts (when the tests themselves run under SLURM, say).
CLUSTER_PREFIXES = ("SLURM_", "OMPI_", "PMI_", "PMIX_", "TPU_")
CLUSTER_NAMES = {
    "KUBERNETES_SERVICE_HOST",
    "JAX_COORDINATOR_ADDRESS",
    "JAX_COORDINATOR_PORT",
    "JAX_LOCAL_DEVICE_IDS",
    "JAX_NUM_CPU_DEVICES",
}
DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"


def _environment() -> dict[str, str]:
    """This process's environment for a fresh CPU process with one XLA device (pgjax train
    would otherwise make one per core), compiling fast, and no cluster."""
    env = {
        name: value
        for name, value in os.environ.items()
        if name not in CLUSTER_NAMES and not name.startswith(CLUSTER_PREFIXES)
    }
    flags = [
        flag for flag in env.get("XLA_FLAGS", "").split() if not flag.startswith(DEVICE_COUNT_FLAG)
    ]
    env["XLA_FLAGS"] = " ".join([*flags, f"{DEVICE_COUNT_FLAG}=1"])
    env["JAX_PLATFORMS"] = "cpu"  # also on a machine with a GPU
    return env


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _run(commands: list[list[str]], folder) -> list[tuple[int, str, str]]:
    """Runs `commands` at once as ``python -m pgjax`` processes; (status, stdout, stderr) each.

    Their output goes to files in `folder`, so that no process blocks on a full pipe
    while another is waited for. Past TIMEOUT_S all are killed and the test fails with
    every process's stderr.
    """
    env, processes, logs = _environment(), [], []
    for index, command in enumerate(commands):
        out, err = folder / f"process{index}.out", folder / f"process{index}.err"
        with out.open("w") as stdout, err.open("w") as stderr:
            processes.append(
                subprocess.Popen(
                    [sys.executable, "-m", "pgjax", *command],
                    cwd=folder,
                    env=env,
                    stdout=stdout,
                    stderr=stderr,
                )
            )
        logs.append((out, err))
    deadline = time.monotonic() + TIMEOUT_S
    timed_out = False
    for process in processes:
        try:
            process.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            timed_out = True
    for process in processes:
        if process.poll() is None:
            process.kill()
            process.wait()
    results = [
        (process.returncode, out.read_text(), err.read_text())
        for process, (out, err) in zip(processes, logs, strict=True)
    ]
    if timed_out:
        pytest.fail(f"still running after {TIMEOUT_S} s, killed:\n{_report(results)}")
    return results


def _report(results) -> str:
    return "\n".join(
        f"--- process {index}: exit status {status}, stderr:\n{stderr[-3000:]}"
        for index, (status, _, stderr) in enumerate(results)
    )


def _metrics(folder) -> dict:
    contents = json.loads((folder / "metrics.json").read_text())
    arrays = {f"metrics.{name}": values for name, values in contents["metrics"].items()}
    arrays.update(
        steps_total=contents["steps_total"],
        transitions_total=contents["transitions_total"],
        final_return=[row["final_return"] for row in contents["summary"]],
    )
    # null (NaN in metrics.json: an update in which no episode ended) becomes NaN again
    return {
        "mesh": contents["mesh"],
        "arrays": {name: np.array(values, dtype=np.float64) for name, values in arrays.items()},
    }


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    """The metrics of the tiny run in one process, without --distributed."""
    folder = tmp_path_factory.mktemp("one_process")
    results = _run([["train", *TINY_PPO, "--out", str(folder / "out")]], folder)
    assert results[0][0] == 0, _report(results)
    return _metrics(folder / "out")


def test_two_processes_give_the_metrics_of_one(one_process, tmp_path):
    """The seeds split over two processes, two each: process 0 writes the metrics of
    the same run in one process."""
    coordinator = f"127.0.0.1:{_free_port()}"
    commands = [
        [
            "train",
            *TINY_PPO,
            "--out",
            str(tmp_path / f"out{index}"),
            "--distributed",
            "--coordinator",
            coordinator,
            "--num-processes",
            "2",
            "--process-id",
            str(index),
        ]
        for index in range(2)
    ]
    results = _run(commands, tmp_path)
    assert [status for status, _, _ in results] == [0, 0], _report(results)
    # process 0 alone prints the summary (gloo's "connected" line goes to both stdouts)
    assert "final return" in results[0][1] and "final return" not in results[1][1], results
    assert not (tmp_path / "out1").exists()  # process 0 writes for all
    distributed = _metrics(tmp_path / "out0")
    assert one_process["mesh"] == {"seeds": 1, "envs": 1}
    assert distributed["mesh"] == {"seeds": 2, "envs": 1}  # a device from each process
    assert distributed["arrays"].keys() == one_process["arrays"].keys()
    for name, expected in one_process["arrays"].items():
        # The same program on the same keys, laid out over two devices: XLA compiles each
        # device's share (2 seeds, not 4) and may fuse it differently, and sums across
        # devices may add in another order. That changes float32 results by a few ulps,
        # far inside rtol; atol covers metrics near 0 (policy_loss is about 1e-7).
        np.testing.assert_allclose(
            distributed["arrays"][name], expected, rtol=1e-5, atol=1e-6, err_msg=name
        )


BAD = [
    (["--distributed", "--coordinator", "127.0.0.1"], "--coordinator 127.0.0.1"),
    (["--distributed", "--coordinator", "127.0.0.1:65536"], "--coordinator 127.0.0.1:65536"),
    (["--distributed", "--coordinator", ":1234"], "--coordinator :1234"),
    (["--distributed", "--num-processes", "0"], "--num-processes"),
    (["--distributed", "--process-id", "-1"], "--process-id"),
    (["--distributed", "--num-processes", "2", "--process-id", "2"], "--process-id 2"),
    (["--coordinator", "127.0.0.1:1234"], "need --distributed"),
    (["--num-processes", "2", "--process-id", "0"], "need --distributed"),
]


@pytest.mark.parametrize("options, named", BAD)
def test_a_bad_distributed_option_is_a_one_line_usage_error(capsys, options, named):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["train", *TINY_PPO, *options])
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and named in error, error


def test_without_a_coordinator_outside_a_cluster_it_is_a_usage_error(tmp_path):
    command = ["train", *TINY_PPO, "--distributed", "--num-processes", "2", "--process-id", "1"]
    [(status, _, stderr)] = _run([command], tmp_path)
    assert status == 2 and stderr.count("\n") == 1, stderr[-3000:]
    assert "--coordinator" in stderr and "--distributed" in stderr


def test_a_process_waiting_for_the_others_says_so_and_ctrl_c_ends_the_wait(tmp_path):
    coordinator = f"127.0.0.1:{_free_port()}"
    command = ["train", *TINY_PPO, "--distributed", "--coordinator", coordinator]
    command += ["--num-processes", "2", "--process-id", "0"]  # process 1 never comes
    stderr = tmp_path / "stderr"
    with stderr.open("w") as err:
        process = subprocess.Popen(
            [sys.executable, "-m", "pgjax", *command],
            cwd=tmp_path,
            env=_environment(),
            stdout=subprocess.DEVNULL,
            stderr=err,
        )
    deadline = time.monotonic() + 60
    while "joining" not in stderr.read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # well inside the wait
    process.send_signal(signal.SIGINT)
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        pytest.fail(f"Ctrl-C did not end the wait:\n{stderr.read_text()[-3000:]}")
    text = stderr.read_text()
    assert process.returncode == 130 and "Traceback" not in text, text[-3000:]
    said = [line for line in text.splitlines() if line.startswith("pgjax")]
    assert said == [
        f"pgjax train: joining 2 processes at {coordinator} as process 0; waiting until all "
        "have started (Ctrl-C stops)",
        f"pgjax train: interrupted while waiting for 2 processes at {coordinator}",
    ], text[-3000:]
