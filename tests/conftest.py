import os
import shutil
import tempfile

from tests import codegen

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

# The suite compiles at XLA:CPU's cheapest code generation (tests/codegen.py); the tests
# that hold users' default arithmetic bit for bit run it in fresh processes without it.
codegen.set_suite_flags()

import jax  # noqa: E402  (after the flags: jax reads them as it loads)
import numpy as np  # noqa: E402
import pytest  # noqa: E402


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


# ------------------------------------------------------------------- xdist scheduling
# `--dist loadgroup` (pyproject.toml): each test file is one unit of work, run on one
# worker, so that its module fixtures are made once (what `--dist loadfile` does), except
# in the files of SPLIT, whose tests that use no module- or class-scoped fixture are units
# of their own (they share nothing compiled with the rest of the file). The units start
# heaviest first (HEAVIEST_FIRST: measured on 2 cores, the rest after them in collection
# order), so that a long one does not start last and leave the other worker idle at the
# end. Only the order of the run and which worker runs what change; every test runs as
# it is. A name here that no longer exists changes nothing.
SPLIT = {
    "tests/algos/test_no_deadlock.py",  # fresh processes only
    "tests/cli/test_train.py",  # the `run` fixture's tests stay together
    "tests/golden/test_golden.py",  # one loop per test
    "tests/runs/test_sharding.py",  # the `sharded_run` fixture's tests stay together
    "tests/test_guides.py",  # one process per guide example, one import per module
    "tests/test_notebooks.py",  # one kernel per notebook
}
HEAVIEST_FIRST = [
    "tests/cli/test_train.py",
    "tests/cli/test_faults.py",
    "tests/variance/test_tabular.py",
    "tests/runs/test_sharding.py",
    "tests/cli/test_devices.py",
    "tests/test_imports.py",
    "tests/cli/test_variance.py",
    "tests/estimators/test_modes.py",
    "tests/estimators/test_properties.py",
    "tests/cli/test_distributed.py",
    "tests/test_docs.py",
    "tests/test_types.py",
    "tests/test_exact_lqg.py",
    "tests/estimators/test_returns.py",
    "tests/runs/test_saved_runs.py",
    "tests/test_purejaxrl.py",
    "tests/test_notebooks.py::test_notebook_runs_top_to_bottom_with_small_settings[why",
    "tests/algos/test_no_deadlock.py::test_purejaxrl_order_trains_four_ppo_seeds",
    "tests/test_notebooks.py::test_notebook_runs_top_to_bottom_with_small_settings[ppo",
    "tests/test_notebooks.py::test_notebook_runs_top_to_bottom_with_small_settings[es_cem",
    "tests/test_notebooks.py::test_notebook_runs_top_to_bottom_with_small_settings[variance",
    "tests/runs/test_sweep.py",
    "tests/variance/test_training.py",
    "tests/test_exact.py",
    "tests/estimators/test_inputs.py",
    "tests/test_benchmarks_smoke.py",
    "tests/test_guides.py::test_a_guide_example_runs[docs/scaling.md:0]",
]


def _group(item) -> str:
    path = item.nodeid.split("::")[0]
    if path in SPLIT and not any(
        fixture.scope in ("module", "class", "package")
        for name in item.fixturenames
        for fixture in item._fixtureinfo.name2fixturedefs.get(name, ())
    ):
        return item.nodeid
    return path


def _rank(group: str) -> int:
    for rank, prefix in enumerate(HEAVIEST_FIRST):  # a file exactly, a test by its prefix
        if group == prefix or (group.startswith(prefix) and "::" in prefix):
            return rank
    return len(HEAVIEST_FIRST)


# The fast tier, `python -m pytest -m core`: the tests of the estimator, exact and env
# layers (README.md, "Tests"), for someone changing an estimator. CI runs everything.
CORE = (
    "tests/estimators/",
    "tests/envs/",
    "tests/test_exact.py",
    "tests/test_exact_lqg.py",
    "tests/test_exact_traces.py",
    "tests/test_exact_sequences.py",
)


def pytest_ignore_collect(collection_path, config):
    """Under exactly ``-m core``, the other layers' test files are not imported at all: they
    would all be deselected, and importing them (the training stack, matplotlib) costs each
    worker seconds."""
    if config.option.markexpr != "core" or not collection_path.is_file():
        return None
    relative = collection_path.relative_to(config.rootpath).as_posix()
    return None if relative.startswith(CORE) else True


@pytest.hookimpl(tryfirst=True)  # before `-m` selects on the markers
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.nodeid.startswith(CORE):
            item.add_marker(pytest.mark.core)
    # a worker of `-n 2 --dist loadgroup` (xdist sets its own `dist` to "no"), or the controller
    if not (
        getattr(config.option, "loadgroup", False)
        or getattr(config.option, "dist", "no") == "loadgroup"
    ):
        return
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))
    if hasattr(config, "workerinput"):  # the workers' collection order is the schedule's
        groups = {id(item): _group(item) for item in items}
        first = {}
        for index, item in enumerate(items):
            first.setdefault(groups[id(item)], index)
        items.sort(key=lambda item: (_rank(groups[id(item)]), first[groups[id(item)]]))


def pytest_sessionfinish(session):
    if not hasattr(session.config, "workerinput"):  # the controller, or a run without xdist
        own = os.environ.get("PGJAX_TESTS_OWN_CACHE")
        if own:
            shutil.rmtree(own, ignore_errors=True)
