"""Every loop still gives its recorded golden metrics and parameters, bit for bit.

The numbers were recorded by ``python -m tests.golden.record`` (2 seeds, a few updates,
a fixed key, XLA:CPU), one file per fingerprint (``record.fingerprint``): the kind of CPU
and the code generation. XLA:CPU compiles for the host's instruction set, so the same
program rounds differently on an AVX-512 Intel CPU and an AVX2 AMD one (measured: up to
1.9e-6 apart after a few updates, same code), and at another LLVM level or without the
MLIR fusion emitters. With this fingerprint's file the check is bitwise. Without one it
can only be "the same arithmetic up to float rounding": every array within
``atol = 2e-5`` (ten times the largest cross-CPU difference measured) and ``rtol = 1e-4``
of each recorded file, and the test warns that it made only that comparison.

When the algorithm layer was rebuilt around one learner, with parameters named by role
({"policy", "value"}) instead of flax's generated names, the new code, started from the
old code's initial parameters and summing the global gradient norm over the leaves in
the old tree order, gave the old golden metrics and parameters bit for bit for all nine
loops; the new names draw different initial weights (flax derives a submodule's init key
from its name) and reorder that sum, so the file was re-recorded then. A change that
alters the arithmetic on purpose re-records them and says why.

Each loop runs in this process, at the suite's code generation (tests/codegen.py), where
the file was recorded; a loop is a test of its own, so the two workers share them. The
arithmetic of users' default code generation is held bit for bit by the saved 0.2.0 runs
(tests/runs/test_saved_runs.py). Re-recorded at the suite's code generation on 2026-12-24
from unchanged code: every array within 4e-7 (relative) of the default code generation's
file it replaced, 70 of 214 bitwise.
"""

import warnings

import jax
import numpy as np
import pytest

from pgjax.runs import registry
from tests.golden import record

GOLDEN = record.recorded()
HERE = record.fingerprint()
ROUNDING = dict(atol=2e-5, rtol=1e-4)


def test_every_registered_loop_has_a_golden_run():
    assert set(record.RUNS) == set(registry.ALGORITHMS)


def test_this_cpu_kinds_golden_file_covers_every_registered_loop():
    assert GOLDEN, "no golden file: run python -m tests.golden.record"
    if HERE not in GOLDEN:
        pytest.skip(f"no golden file of fingerprint {HERE} (CPU kind and code generation)")
    assert {name.split("/")[0] for name in GOLDEN[HERE]} == set(registry.ALGORITHMS)


def test_other_cpu_kinds_golden_files_hold_registered_loops_only():
    for fingerprint, arrays in GOLDEN.items():
        assert {name.split("/")[0] for name in arrays} <= set(registry.ALGORITHMS), fingerprint


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="recorded on XLA:CPU")
@pytest.mark.parametrize("algo", sorted(registry.ALGORITHMS))
def test_metrics_and_parameters_are_the_recorded_ones(algo):
    # a test before this one that left x64 on would change every dtype, not a rounding
    assert not jax.config.jax_enable_x64
    actual = record.flat(algo)
    if HERE not in GOLDEN:
        warnings.warn(
            f"no golden file of fingerprint {HERE}: compared with "
            f"{sorted(GOLDEN)} to float rounding only ({ROUNDING})",
            stacklevel=1,
        )
    compared = []
    for fingerprint, arrays in GOLDEN.items():
        if fingerprint != HERE and HERE in GOLDEN:
            continue
        expected = {name: values for name, values in arrays.items() if name.startswith(algo + "/")}
        if not expected:  # a loop added after that file was recorded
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
