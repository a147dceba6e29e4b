"""tests/census.py, the plugin that says where the suite's time goes."""

import json

import jax
import jax.numpy as jnp
import numpy as np

from tests import census

pytest_plugins = ["pytester"]


def _record(nodeid, **fields):
    return {"nodeid": nodeid, **dict.fromkeys(census.FIELDS, 0.0), **fields}


def test_the_summary_adds_up_per_category_and_per_file():
    records = [
        _record("tests/a.py::one", cpu=3.0, compile=1.0, lower=0.5, trace=0.25, programs=4),
        _record("tests/a.py::two", cpu=1.0, children_cpu=6.0, hits=2),
        _record("tests/b.py::three[x]", cpu=2.0, compile=2.0, programs=1),
    ]
    got = census.summary(records, startup=[4.0, 5.0], wall=10.0, workers=2)
    totals = got["totals"]
    assert totals["cpu"] == 6.0 and totals["children_cpu"] == 6.0 and totals["programs"] == 5
    assert totals["other_cpu"] == 6.0 - 3.0 - 0.5 - 0.25
    assert totals["all_cpu"] == 9.0 + 6.0 + 6.0
    assert got["files"]["tests/a.py"]["tests"] == 2 and got["files"]["tests/a.py"]["hits"] == 2
    assert got["files"]["tests/b.py"]["compile"] == 2.0
    text = census.table(got)
    assert "21  in all: 10 s on each of 2 cores" in text
    assert text.splitlines()[-2].endswith("tests/a.py")  # the heaviest first


def test_the_counters_see_a_compile_its_lowering_and_its_trace():
    # a numpy input: jnp.arange would be a program of its own
    counters = census.Counters()
    counters.listen()
    jax.jit(lambda x: jnp.sin(x) * 2.75 + 0.125)(np.arange(3.0)).block_until_ready()
    assert counters.totals["programs"] == 1
    assert counters.totals["compile"] > 0 and counters.totals["lower"] > 0
    assert counters.totals["trace"] > 0


def test_a_run_with_the_plugin_prints_its_census_and_writes_every_record(pytester, tmp_path):
    pytester.makepyfile(
        test_small="""
        import jax, jax.numpy as jnp, numpy as np

        def test_compiles():
            jax.jit(lambda x: jnp.cos(x) * 1.375)(np.ones(2)).block_until_ready()

        def test_does_not():
            assert 1 + 1 == 2
        """
    )
    path = tmp_path / "census.json"
    result = pytester.runpytest_inprocess("-p", "tests.census", "--census-json", str(path))
    result.assert_outcomes(passed=2)
    result.stdout.fnmatch_lines(["census: 2 tests in * s, no xdist workers", "*in all"])
    written = json.loads(path.read_text())
    programs = {record["nodeid"]: record["programs"] for record in written["records"]}
    assert programs == {"test_small.py::test_compiles": 1, "test_small.py::test_does_not": 0}
    assert len(written["records"]) == written["tests"] == 2
