"""Every loop still gives its recorded golden metrics and parameters, bit for bit.

The numbers were recorded by ``python -m tests.golden.record`` (2 seeds, a few updates,
a fixed key, XLA:CPU). When the algorithm layer was rebuilt around one learner, with
parameters named by role ({"policy", "value"}) instead of flax's generated names, the
new code, started from the old code's initial parameters and summing the global gradient
norm over the leaves in the old tree order, gave the old golden metrics and parameters
bit for bit for all nine loops; the new names draw different initial weights (flax
derives a submodule's init key from its name) and reorder that sum, so the file was
re-recorded then. A change that alters the arithmetic on purpose re-records them and
says why.
"""

import jax
import numpy as np
import pytest

from tests.golden import record

GOLDEN = np.load(record.PATH)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="recorded on XLA:CPU")
@pytest.mark.parametrize("algo", sorted(record.RUNS))
def test_metrics_and_parameters_are_bitwise_the_recorded_ones(algo):
    actual = record.flat(algo)
    expected = {name: GOLDEN[name] for name in GOLDEN.files if name.startswith(algo + "/")}
    assert sorted(actual) == sorted(expected)
    for name, values in expected.items():
        np.testing.assert_array_equal(actual[name], values, err_msg=name)
