"""Importing the estimator layer has no process-wide side effects.

``import pgjax`` (and ``pgjax.estimators``, ``pgjax.exact``) must change no environment
variable and no JAX setting, and must not start JAX's backend; only the training stack
(``pgjax.algos``, see tests/algos/test_no_deadlock.py) sets XLA_FLAGS. Each check runs
in a fresh interpreter, since this test process has long imported everything.
"""

import json
import os
import subprocess
import sys
import textwrap

from pgjax import _xla

SNAPSHOT = textwrap.dedent(
    """
    import json, os, sys
    import jax  # jax itself sets a few variables (TF_CPP_MIN_LOG_LEVEL, …) as it loads
    from jax._src import xla_bridge

    def snapshot():
        return {"env": dict(os.environ),
                "config": {k: repr(v) for k, v in jax.config.values.items()},
                "backend_started": xla_bridge.backends_are_initialized()}

    before = snapshot()
    tolerant = sys.argv[1:2] == ["--tolerant"]
    for name in sys.argv[1 + tolerant:]:
        try:
            __import__(name)
        except Exception:
            if not tolerant:
                raise
    after = snapshot()
    loaded = sorted({m.partition(".")[0] for m in sys.modules} - {"pgjax", "__main__"})
    print(json.dumps({"before": before, "after": after, "loaded": loaded}))
    """
)


def _changed(got):
    before, after = got["before"]["env"], got["after"]["env"]
    return {k: after.get(k) for k in set(before) | set(after) if before.get(k) != after.get(k)}


def _changed_by_pgjax(module, **env):
    """The variables importing `module` changes, less those its third-party imports
    (gymnax, flax, …) change by themselves, measured by importing them without pgjax."""
    got = _snapshot(module, **env)
    others = [m for m in got["loaded"] if not m.startswith("_")]
    baseline = _snapshot("--tolerant", *others, **env)
    by_others = _changed(baseline)
    return {k: v for k, v in _changed(got).items() if k not in by_others or by_others[k] != v}


def _snapshot(*modules, **env):
    clean = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "NPROC", _xla.OPT_OUT)}
    out = subprocess.run(
        [sys.executable, "-c", SNAPSHOT, *modules],
        env={**clean, **env},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_importing_the_estimator_layer_changes_nothing():
    # pgjax's __init__ imports pgjax.estimators and pgjax.exact, so one process covers all
    got = _snapshot("pgjax", "pgjax.estimators", "pgjax.exact")
    assert _changed(got) == {}
    assert got["after"]["config"] == got["before"]["config"]
    assert not got["after"]["backend_started"]


def test_the_estimators_compute_without_setting_anything():
    code = textwrap.dedent(
        """
        import os
        import jax
        before = dict(os.environ)
        import jax.numpy as jnp, pgjax
        advantages = pgjax.gae(jnp.ones((4, 2)), jnp.zeros((4, 2)), jnp.zeros((4, 2)),
                               terminated=None, truncated=None, gamma=0.99, lambda_=0.95)
        print(float(advantages[0, 0]) > 1, dict(os.environ) == before,
              "XLA_FLAGS" in os.environ)
        """
    )
    clean = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run(
        [sys.executable, "-c", code], env=clean, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["True", "True", "False"]


def test_the_training_stack_sets_exactly_the_documented_variables():
    # the control for the tests above: importing pgjax.algos does change the environment,
    # by exactly the scheduler flag (NPROC only where CPU devices are emulated)
    assert _changed_by_pgjax("pgjax.algos") == {"XLA_FLAGS": f"{_xla.SCHEDULER_FLAG}=false"}


def test_emulated_devices_also_get_a_thread_pool_large_enough_for_collectives():
    devices = 2 * (os.cpu_count() or 1) + 2
    flags = f"{_xla.DEVICE_COUNT_FLAG}={devices}"
    assert _changed_by_pgjax("pgjax.algos", XLA_FLAGS=flags) == {
        "XLA_FLAGS": f"{flags} {_xla.SCHEDULER_FLAG}=false",
        "NPROC": str(2 * devices),
    }


def test_the_opt_out_variable_keeps_the_training_stack_from_setting_anything():
    assert _changed_by_pgjax("pgjax.algos", **{_xla.OPT_OUT: "1"}) == {}
