"""Every loop still gives its recorded golden metrics and parameters, bit for bit.

The numbers were recorded by ``python -m tests.golden.record`` (2 seeds, a few updates,
a fixed key, XLA:CPU), one file per kind of CPU (``record.fingerprint``): XLA:CPU
compiles for the host's instruction set, so the same program rounds differently on an
AVX-512 Intel CPU and an AVX2 AMD one (measured: up to 1.9e-6 apart after a few
updates, same code). On a CPU of a recorded kind the check is bitwise. On another kind
it can only be "the same arithmetic up to float rounding": every array within
``atol = 2e-5`` (ten times the largest cross-CPU difference measured) and ``rtol = 1e-4``
of each recorded file, and the test warns that it made only that comparison.

When the algorithm layer was rebuilt around one learner, with parameters named by role
({"policy", "value"}) instead of flax's generated names, the new code, started from the
old code's initial parameters and summing the global gradient norm over the leaves in
the old tree order, gave the old golden metrics and parameters bit for bit for all nine
loops; the new names draw different initial weights (flax derives a submodule's init key
from its name) and reorder that sum, so the file was re-recorded then. A change that
alters the arithmetic on purpose re-records them and says why.

The loops run in one fresh process at XLA:CPU's default code generation, the arithmetic
users get, whatever the rest of the suite compiles at (tests/codegen.py).
"""

import pathlib
import subprocess
import sys
import warnings

import jax
import numpy as np
import pytest

from pgjax.runs import registry
from tests import codegen
from tests.golden import record

ROOT = pathlib.Path(__file__).resolve().parents[2]
# One child process computes every loop's arrays, one file per loop as it goes, which is
# how `record.main` recorded them: a fresh interpreter per loop would only add its imports.
RUN_ALL = (
    "import sys, numpy\nfrom tests.golden import record\n"
    "for algo in sys.argv[2:]:\n"
    "    numpy.savez(f'{sys.argv[1]}/{algo}.npz', **record.flat(algo))"
)


@pytest.fixture(scope="module")
def at_the_default_codegen(tmp_path_factory):
    """``record.flat`` of every loop, computed in one fresh process at the user's code
    generation (tests/codegen.py): the folder of the loops' ``.npz`` files, and the
    child's stderr."""
    folder = tmp_path_factory.mktemp("golden")
    out = subprocess.run(
        [sys.executable, "-c", RUN_ALL, str(folder), *sorted(registry.ALGORITHMS)],
        cwd=ROOT,
        env=codegen.default_codegen_environment(),
        capture_output=True,
        text=True,
        timeout=1200,
    )
    return folder, out.stderr


def _flat(algo, at_the_default_codegen):
    folder, stderr = at_the_default_codegen
    path = folder / f"{algo}.npz"
    assert path.exists(), f"the child process did not get to {algo}:\n{stderr[-3000:]}"
    with np.load(path) as data:
        return {name: data[name] for name in data.files}


GOLDEN = record.recorded()
HERE = record.fingerprint()
ROUNDING = dict(atol=2e-5, rtol=1e-4)


def test_every_registered_loop_has_a_golden_run():
    assert set(record.RUNS) == set(registry.ALGORITHMS)


def test_this_cpu_kinds_golden_file_covers_every_registered_loop():
    assert GOLDEN, "no golden file: run python -m tests.golden.record"
    if HERE not in GOLDEN:
        pytest.skip(f"no golden file recorded on a {HERE} CPU")
    assert {name.split("/")[0] for name in GOLDEN[HERE]} == set(registry.ALGORITHMS)


def test_other_cpu_kinds_golden_files_hold_registered_loops_only():
    for fingerprint, arrays in GOLDEN.items():
        assert {name.split("/")[0] for name in arrays} <= set(registry.ALGORITHMS), fingerprint


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="recorded on XLA:CPU")
@pytest.mark.parametrize("algo", sorted(registry.ALGORITHMS))
def test_metrics_and_parameters_are_the_recorded_ones(algo, at_the_default_codegen):
    actual = _flat(algo, at_the_default_codegen)
    if HERE not in GOLDEN:
        warnings.warn(
            f"no golden file recorded on a {HERE} CPU: compared with "
            f"{sorted(GOLDEN)} to float rounding only ({ROUNDING})",
            stacklevel=1,
        )
    compared = []
    for fingerprint, arrays in GOLDEN.items():
        if fingerprint != HERE and HERE in GOLDEN:
            continue
        expected = {name: values for name, values in arrays.items() if name.startswith(algo + "/")}
        if not expected:  # a loop added after that CPU kind's file was recorded
            assert fingerprint != HERE, f"{algo} has no golden entry in {fingerprint}'s file"
            continue
        assert sorted(actual) == sorted(expected)
        compared.append(fingerprint)
        for name, values in expected.items():
            message = f"{name} (golden of {fingerprint})"
            if fingerprint == HERE:
                np.testing.assert_array_equal(actual[name], values, err_msg=message)
            else:
                np.testing.assert_allclose(actual[name], values, err_msg=message, **ROUNDING)
    if not compared:
        pytest.skip(f"no golden file holds {algo}")
