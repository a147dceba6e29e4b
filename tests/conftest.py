import os
import shutil
import tempfile

# One compilation cache for this test run, shared by the xdist workers and the fresh
# processes the CLI, fault and notebook tests start (they inherit the environment): each
# program is compiled once per run instead of once per process. Set before jax is
# imported, since jax reads these at import; the controller makes the folder (workers
# inherit it) and removes it at the end.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="pgjax-tests-jax-cache-")
    os.environ["PGJAX_TESTS_OWN_CACHE"] = os.environ["JAX_COMPILATION_CACHE_DIR"]
    # and whatever the CLI would keep in the user's cache folder stays in the run's too
    os.environ["XDG_CACHE_HOME"] = os.environ["JAX_COMPILATION_CACHE_DIR"]
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import jax
import numpy as np
import pytest

import pgjax.algos  # noqa: F401  before any test module can start JAX's backend (its XLA flag)


@pytest.fixture(params=["float32", "float64"])
def float_dtype(request):
    """Runs a test in float32, and in float64 with x64 switched on for that test only."""
    if request.param == "float64":
        with jax.enable_x64(True):
            yield np.float64
    else:
        yield np.float32


def tolerance(dtype):
    return dict(rtol=1e-5, atol=1e-4) if dtype == np.float32 else dict(rtol=1e-10, atol=1e-10)


def pytest_sessionfinish(session):
    if not hasattr(session.config, "workerinput"):  # the controller, or a run without xdist
        own = os.environ.get("PGJAX_TESTS_OWN_CACHE")
        if own:
            shutil.rmtree(own, ignore_errors=True)

