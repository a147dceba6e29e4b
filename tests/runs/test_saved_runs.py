"""Runs saved by pgjax 0.2.0 still load, act as they did, and resume.

The folders in ``saved_0_2_0/`` were written by ``pgjax train`` on 2026-12-23 and
``expected.json`` by ``saved_0_2_0/record.py`` with the same code: the action distribution
of every seed on fixed observations, from the final policy, from the checkpoint, and from
the policy a resume with more steps leaves. Changes to the config classes, the run
fingerprint or the parameters' layout must keep all three.
"""

import json
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

from pgjax.runs import store
from tests import codegen
from tests.runs.saved_0_2_0 import record  # the recorder's observations and resume command

HERE = pathlib.Path(__file__).parent / "saved_0_2_0"

EXPECTED = json.loads((HERE / "expected.json").read_text())
RUNS = sorted(EXPECTED)


def assert_same(got, want):
    assert len(got) == len(want)
    for seed_got, seed_want in zip(got, want, strict=True):
        assert len(seed_got) == len(seed_want)
        for leaf_got, leaf_want in zip(seed_got, seed_want, strict=True):
            np.testing.assert_array_equal(np.asarray(leaf_got), np.asarray(leaf_want))


@pytest.mark.parametrize("name", RUNS)
def test_a_saved_policy_of_0_2_0_loads_and_acts_as_it_did(name):
    assert_same(record.head_parameters(store.load(HERE / name)), EXPECTED[name]["policy"])


@pytest.mark.parametrize("name", RUNS)
def test_a_checkpoint_of_0_2_0_loads_and_acts_as_it_did(name):
    newest = store.checkpoints(HERE / name)[-1][1]
    assert_same(
        record.head_parameters(store.load_checkpoint(HERE / name, newest)),
        EXPECTED[name]["checkpoint"],
    )


# Runs `pgjax train` command lines one after another in one fresh process, as
# ``python -m pgjax`` would each, each one's stderr (file descriptor 2) in a file of its own.
RESUMES = """
import os, sys
from pgjax.cli import main
for argv, stderr in COMMANDS:
    sys.stderr.flush()
    saved = os.dup(2)
    with open(stderr, "w") as file:
        os.dup2(file.fileno(), 2)
        try:
            try:
                status = main(argv)
            except SystemExit as stop:
                status = stop.code
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
    print("exit status", status)
"""


@pytest.fixture(scope="module")
def resumed(tmp_path_factory):
    """Every saved run resumed from a copy of its folder: name → (copy, exit status,
    stderr). One fresh process resumes them all (one import of the stack, not one each),
    at the user's code generation, as the recording ran (tests/codegen.py)."""
    folder = tmp_path_factory.mktemp("resumed")
    commands, copies, errors = [], [], []
    for name in RUNS:
        copy = folder / name
        shutil.copytree(HERE / name, copy)
        command = [arg for arg in record.resume_command(name, copy) if arg != "--quiet"]
        commands.append(["train", *command])
        copies.append(copy)
        errors.append(folder / f"{name}.stderr")
    listed = [(argv, str(err)) for argv, err in zip(commands, errors, strict=True)]
    done = subprocess.run(
        [sys.executable, "-c", f"COMMANDS = {listed!r}\n{RESUMES}"],
        capture_output=True,
        text=True,
        env=codegen.default_codegen_environment(),
    )
    assert done.returncode == 0, done.stderr[-3000:]
    statuses = [
        int(line.split()[-1])
        for line in done.stdout.splitlines()
        if line.startswith("exit status ")
    ]
    return {
        name: (copy, status, err.read_text())
        for name, copy, status, err in zip(RUNS, copies, statuses, errors, strict=True)
    }


@pytest.mark.slow
@pytest.mark.parametrize("name", RUNS)
def test_a_run_of_0_2_0_resumes_from_its_checkpoint_to_the_same_policy(name, resumed):
    copy, status, err = resumed[name]
    assert status == 0, err
    assert "resuming from update" in err
    resumed_run = store.load(copy)
    assert resumed_run.step == EXPECTED[name]["resumed_step"]
    assert_same(record.head_parameters(resumed_run), EXPECTED[name]["resumed_policy"])
