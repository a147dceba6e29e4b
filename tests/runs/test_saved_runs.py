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


# Two fresh processes at the user's code generation, as the recording ran (tests/codegen.py:
# the suite's own compiles round differently), one for each of the recording's: `pgjax
# train` resuming a copy of each saved run, one command after another as ``python -m
# pgjax`` would run each (laying the seeds over the devices as the recording's did), its
# stderr (file descriptor 2) in a file of its own; then, on one device as the recorder
# computed them, every run's action distributions from its final policy, its newest
# checkpoint and the resumed policy.
RESUMES = """
import json, os, sys
from pgjax.cli import main
statuses = {}
for name, source, copy, argv, stderr in RUNS:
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
    statuses[name] = status
print(json.dumps(statuses))
"""
ACTIONS = """
import json
from pgjax.runs import store
from tests.runs.saved_0_2_0 import record
found = {}
for name, source, copy, argv, stderr in RUNS:
    newest = store.checkpoints(source)[-1][1]
    found[name] = {
        "policy": record.head_parameters(store.load(source)),
        "checkpoint": record.head_parameters(store.load_checkpoint(source, newest)),
    }
    if name in RESUMED:
        found[name]["resumed_policy"] = record.head_parameters(store.load(copy))
print(json.dumps(found))
"""


def _fresh_process(code: str) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd=pathlib.Path(__file__).resolve().parents[2],
        env=codegen.default_codegen_environment(),
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def fresh_processes(tmp_path_factory):
    """name → what the fresh processes found: the action distributions ("policy",
    "checkpoint", "resumed_policy"), the resume's exit status ("status"), its stderr
    ("stderr") and the resumed copy's folder ("copy")."""
    folder = tmp_path_factory.mktemp("resumed")
    runs = []
    for name in RUNS:
        copy = folder / name
        shutil.copytree(HERE / name, copy)
        command = [arg for arg in record.resume_command(name, copy) if arg != "--quiet"]
        runs.append(
            (name, str(HERE / name), str(copy), ["train", *command], str(folder / f"{name}.stderr"))
        )
    statuses = _fresh_process(f"RUNS = {runs!r}\n{RESUMES}")
    resumed = [name for name, status in statuses.items() if status == 0]
    found = _fresh_process(f"RUNS = {runs!r}\nRESUMED = {resumed!r}\n{ACTIONS}")
    for name, status in statuses.items():
        found[name]["status"] = status
    for name, _, copy, _, stderr in runs:
        found[name].update(copy=pathlib.Path(copy), stderr=pathlib.Path(stderr).read_text())
    return found


@pytest.mark.parametrize("name", RUNS)
def test_a_saved_policy_of_0_2_0_loads_and_acts_as_it_did(name, fresh_processes):
    assert_same(fresh_processes[name]["policy"], EXPECTED[name]["policy"])


@pytest.mark.parametrize("name", RUNS)
def test_a_checkpoint_of_0_2_0_loads_and_acts_as_it_did(name, fresh_processes):
    assert_same(fresh_processes[name]["checkpoint"], EXPECTED[name]["checkpoint"])


@pytest.mark.slow
@pytest.mark.parametrize("name", RUNS)
def test_a_run_of_0_2_0_resumes_from_its_checkpoint_to_the_same_policy(name, fresh_processes):
    found = fresh_processes[name]
    assert found["status"] == 0, found["stderr"]
    assert "resuming from update" in found["stderr"]
    assert store.load(found["copy"]).step == EXPECTED[name]["resumed_step"]
    assert_same(found["resumed_policy"], EXPECTED[name]["resumed_policy"])
