"""Faults injected into pgjax train runs: each ends resumable, or in one clear line.

Every case breaks the same small command (SIGKILL mid-write or at a random moment,
SIGINT, a full disk, a truncated, overwritten, empty, garbage or foreign checkpoint),
then runs the same command again. The resumed run must end with bitwise the metrics of
a run that was never broken.

What a signal or a full disk does is a real process's: SIGKILL, SIGINT and a write
failing with ENOSPC go to a fresh process, and so does Ctrl-C in variance and eval. What
the fault left behind is files: running the command again, and the faults that are only
files (a damaged or foreign checkpoint), run in this process, where the programs are
compiled once for every case (a fresh process would import and load them again, seconds
each).
"""

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from pgjax import cli
from pgjax.runs import checkpoint, store
from tests import codegen
from tests.cli.tiny import TINY, refused

# One device, as the reference trained in this process has: the same seeds laid over
# two devices round differently (vmap width), and these tests are about bitwise resumption.
RUN = [
    "train",
    "ppo",
    "ShortCorridor",
    "--seeds",
    "2",
    "--seed",
    "3",
    *TINY[2:],
    "--quiet",
    "--devices",
    "1",
    "--checkpoint-every",
    "1",
]
SHORT = ["--steps", "80"]  # 5 updates
LONG = ["--steps", "8000"]  # 500 updates, a checkpoint after each: seconds to interrupt


def _command(out, steps, prelude=""):
    code = textwrap.dedent(prelude) + textwrap.dedent(f"""
        import sys
        from pgjax.cli import main
        sys.exit(main({[*RUN, *steps, "--out", str(out)]!r}))
    """)
    return [sys.executable, "-c", code]


def _run(out, steps=SHORT, prelude=""):
    return subprocess.run(
        _command(out, steps, prelude), capture_output=True, text=True, timeout=300
    )


def _metrics(out):
    return json.loads((pathlib.Path(out) / "metrics.json").read_text())["metrics"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The metrics of the short and the long run, never broken: the same command, its
    checkpoints included, trained uninterrupted in this process. A run resumed after a
    fault must be bitwise this run (README.md, "Train"); that training in chunks is
    bitwise training in one program is tests/runs/test_checkpoint.py's to check."""
    expected = {}
    for name, steps in (("short", SHORT), ("long", LONG)):
        out = tmp_path_factory.mktemp(name)
        assert cli.main([*RUN, *steps, "--out", str(out)]) == 0
        expected[name] = _metrics(out)
    return expected


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished short run with checkpoints, made once; each test damages a copy."""
    out = tmp_path_factory.mktemp("finished")
    assert cli.main([*RUN, *SHORT, "--out", str(out)]) == 0
    return out


def _copy(finished, tmp_path):
    return pathlib.Path(shutil.copytree(finished, tmp_path / "run"))


def _assert_resumes_to(out, expected, capsys, steps=SHORT, says=()):
    """Runs the command again in this process: its stderr."""
    capsys.readouterr()
    status = cli.main([*RUN, *steps, "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 0, err[-2000:]
    for words in says:
        assert words in err, err
    assert "Traceback" not in err
    assert _metrics(out) == expected
    return err


def test_sigkill_in_the_middle_of_writing_a_checkpoint(tmp_path, reference, capsys):
    killed = _run(
        tmp_path,
        prelude="""
        import os, signal
        real_fsync, calls = os.fsync, []
        def fsync_then_die(fd):
            if "checkpoint_" in os.readlink(f"/proc/self/fd/{fd}"):
                calls.append(fd)
            if len(calls) == 3:  # the third checkpoint: half written, then the process dies
                os.ftruncate(fd, os.fstat(fd).st_size // 2)
                os.kill(os.getpid(), signal.SIGKILL)
            real_fsync(fd)
        os.fsync = fsync_then_die
    """,
    )
    assert killed.returncode == -signal.SIGKILL
    folder = tmp_path / "checkpoints"
    assert checkpoint.saved_steps(folder) == [1, 2] and list(folder.glob(".*.tmp"))
    _assert_resumes_to(tmp_path, reference["short"], capsys, says=["resuming from update 2 of 5"])
    assert not list(folder.glob(".*.tmp")) and checkpoint.saved_steps(folder) == [4, 5]


def test_sigkill_at_a_random_moment(tmp_path, reference, capsys):
    process = subprocess.Popen(
        _command(tmp_path, LONG), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    folder = tmp_path / "checkpoints"
    deadline = time.monotonic() + 120
    while len(checkpoint.saved_steps(folder)) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    assert process.wait(timeout=60) == -signal.SIGKILL
    _assert_resumes_to(
        tmp_path, reference["long"], capsys, steps=LONG, says=["resuming from update "]
    )


def test_sigint_saves_says_where_it_stopped_and_exits_130(tmp_path, reference, capsys):
    process = subprocess.Popen(
        _command(tmp_path, LONG), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    folder = tmp_path / "checkpoints"
    deadline = time.monotonic() + 120
    while not checkpoint.saved_steps(folder) and time.monotonic() < deadline:
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert last.startswith("pgjax train: interrupted at update ") and "resume" in last, err
    assert "Traceback" not in err
    stopped_at = int(last.split("update ")[1].split(" ")[0])
    assert checkpoint.saved_steps(folder)[-1] == stopped_at
    assert json.loads((tmp_path / "run.json").read_text())["status"] == "interrupted"
    _assert_resumes_to(
        tmp_path,
        reference["long"],
        capsys,
        steps=LONG,
        says=[f"resuming from update {stopped_at} of 500"],
    )


def test_a_full_disk_ends_in_one_line_and_the_run_resumes(tmp_path, reference, capsys):
    # a real process: its exit status and everything on its stderr (XLA's lines too)
    full = _run(
        tmp_path,
        prelude="""
        import errno
        from pgjax import output
        real, calls = output.write_bytes, []
        def no_space(path, data):
            if "checkpoint_" in str(path):
                calls.append(path)
            if len(calls) == 4:
                raise OSError(errno.ENOSPC, "No space left on device", str(path))
            return real(path, data)
        output.write_bytes = no_space
    """,
    )
    assert full.returncode == 1, full.stderr[-2000:]
    assert full.stderr.count("\n") == 1 and "No space left on device" in full.stderr
    assert "checkpoint_000000004.msgpack" in full.stderr and "resumes" in full.stderr
    _assert_resumes_to(tmp_path, reference["short"], capsys, says=["resuming from update 3 of 5"])


def _damage(path, how):
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 3])
    elif how == "flipped bytes in the arrays":
        middle = len(data) // 2
        path.write_bytes(
            data[:middle]
            + bytes(b ^ 0xFF for b in data[middle : middle + 256])
            + data[middle + 256 :]
        )
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "garbage":
        path.write_bytes(os.urandom(len(data)))


@pytest.mark.parametrize(
    "how, reason",
    [
        ("truncated", "checksum mismatch"),
        ("flipped bytes in the arrays", "checksum mismatch"),
        ("empty", "empty file"),
        ("garbage", "not a pgjax-checkpoint/2 file"),
    ],
)
def test_a_damaged_newest_checkpoint_is_named_and_the_run_resumes_from_the_one_before(
    tmp_path, reference, finished, capsys, how, reason
):
    tmp_path = _copy(finished, tmp_path)
    newest = checkpoint.latest(tmp_path / "checkpoints")
    _damage(newest, how)
    err = _assert_resumes_to(
        tmp_path,
        reference["short"],
        capsys,
        says=[f"skipping checkpoint {newest}: {reason}", "resuming from update 4 of 5"],
    )
    assert err.count(str(newest)) == 1


def test_every_checkpoint_damaged_is_one_line_naming_them(tmp_path, finished, capsys):
    tmp_path = _copy(finished, tmp_path)
    for step in checkpoint.saved_steps(tmp_path / "checkpoints"):
        _damage(checkpoint.checkpoint_path(tmp_path / "checkpoints", step), "truncated")
    error = refused(capsys, [*RUN, *SHORT, "--out", str(tmp_path)])  # exit 2, one line
    assert (
        "no readable checkpoint" in error
        and "checkpoint_000000004" in error
        and "delete the folder" in error
    )


def test_a_checkpoint_of_another_algorithm_is_refused_in_one_line(tmp_path, finished, capsys):
    other = tmp_path / "a2c"
    assert (
        cli.main(
            [
                "train",
                "a2c",
                "ShortCorridor",
                "--seeds",
                "2",
                "--seed",
                "3",
                "--quiet",
                "--steps",
                "32",
                "--set",
                "num_envs=2",
                "--set",
                "num_steps=4",
                "--set",
                "network=linear",
                "--checkpoint-every",
                "1",
                "--out",
                str(other),
            ]
        )
        == 0
    )
    mine = pathlib.Path(shutil.copytree(finished, tmp_path / "ppo"))
    foreign = checkpoint.latest(other / "checkpoints")
    planted = checkpoint.checkpoint_path(mine / "checkpoints", 9)
    planted.write_bytes(foreign.read_bytes())
    capsys.readouterr()
    error = refused(capsys, [*RUN, *SHORT, "--out", str(mine)])  # exit 2, one line
    assert str(planted) in error and "different run" in error
    assert "its algo (a2c there, ppo here), config." in error, error
    # a foreign policy file is named as such too
    garbage = tmp_path / "policy.msgpack"
    garbage.write_bytes(b"x")
    with pytest.raises(store.RunError, match="not a pgjax-policy/1 file"):
        store.load(garbage)


# ------------------------------------------- Ctrl-C in the commands that only read (edges)

SAVED_RUN = pathlib.Path(__file__).parents[1] / "runs" / "saved_0_2_0" / "a2c_cartpole"


def _interrupted_twice(argv, until, prelude=""):
    """`pgjax ARGV` in a fresh process, sent SIGINT once stderr shows `until`, and again
    a moment later: ``(exit status, stderr)``. XLA's cheapest code generation there: these
    checks are about signals and lines, not numbers, and compiling is most of the wait."""
    code = textwrap.dedent(prelude) + textwrap.dedent(f"""
        import sys
        from pgjax.cli import main
        sys.exit(main({argv!r}))
    """)
    env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {codegen.FAST}"}
    process = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    seen = []
    while not any(until in line for line in seen):
        line = process.stderr.readline()
        assert line, f"the process ended before {until!r}: {''.join(seen)}"
        seen.append(line)
    process.send_signal(signal.SIGINT)
    time.sleep(0.05)
    process.send_signal(signal.SIGINT)  # a second Ctrl-C while it stops
    _, err = process.communicate(timeout=120)
    return process.returncode, "".join(seen) + err


def test_ctrl_c_twice_in_variance_ends_in_one_line_and_exit_status_130(tmp_path):
    status, err = _interrupted_twice(
        [
            "variance",
            "ShortCorridor",
            "--estimators",
            "reward_to_go",
            "--episodes",
            ",".join(map(str, range(4, 40))),  # a compile per size: seconds after the first
            "--repeats",
            "3",
            "--out",
            str(tmp_path),
        ],
        until="done (1/",
    )
    assert status == 130, err
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert err.strip().splitlines()[-1] == "pgjax variance: interrupted; nothing more was written"
    assert not (tmp_path / "variance.json").exists()


def test_ctrl_c_twice_in_eval_ends_in_one_line_and_exit_status_130(tmp_path):
    status, err = _interrupted_twice(
        ["eval", str(SAVED_RUN), "--json", str(tmp_path / "e.json")],
        until="evaluating",
        prelude="""
        import sys, time
        from pgjax.runs import store
        def slow_evaluate(*args, **kwargs):  # a long evaluation, interrupted
            print("evaluating", file=sys.stderr, flush=True)
            time.sleep(120)
        store.evaluate = slow_evaluate
        """,
    )
    assert status == 130, err
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert err.strip().splitlines()[-1] == "pgjax eval: interrupted; nothing was written"
    assert not (tmp_path / "e.json").exists()
