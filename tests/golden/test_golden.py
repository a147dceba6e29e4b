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
"""

import warnings

import jax
import numpy as np
import pytest

from tests.golden import record

GOLDEN = record.recorded()
HERE = record.fingerprint()
ROUNDING = dict(atol=2e-5, rtol=1e-4)


def test_golden_files_cover_every_loop():
    assert GOLDEN, "no golden file: run python -m tests.golden.record"
    for fingerprint, arrays in GOLDEN.items():
        assert {name.split("/")[0] for name in arrays} == set(record.RUNS), fingerprint


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="recorded on XLA:CPU")
@pytest.mark.parametrize("algo", sorted(record.RUNS))
def test_metrics_and_parameters_are_the_recorded_ones(algo):
    actual = record.flat(algo)
    if HERE not in GOLDEN:
        warnings.warn(f"no golden file recorded on a {HERE} CPU: compared with "
                      f"{sorted(GOLDEN)} to float rounding only ({ROUNDING})", stacklevel=1)
    for fingerprint, arrays in GOLDEN.items():
        if fingerprint != HERE and HERE in GOLDEN:
            continue
        expected = {name: values for name, values in arrays.items()
                    if name.startswith(algo + "/")}
        assert sorted(actual) == sorted(expected)
        for name, values in expected.items():
            message = f"{name} (golden of {fingerprint})"
            if fingerprint == HERE:
                np.testing.assert_array_equal(actual[name], values, err_msg=message)
            else:
                np.testing.assert_allclose(actual[name], values, err_msg=message, **ROUNDING)
