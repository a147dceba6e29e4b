"""Importing the estimator layer has no process-wide side effects, and needs nothing of
the training stack.

``import pgjax`` and ``from pgjax import *`` (and ``pgjax.estimators``, ``pgjax.exact``)
must import none of the training stack and must not start JAX's backend; no pgjax module
(the training stack included: ``pgjax.algos``, ``.envs``, ``.runs``, ``.variance``), in
any import order, changes an environment variable or a JAX setting. The estimator layer and
``pgjax.exact`` must work where the training extras are not installed (``pip install
pgjax``), and the CLI must say in one line what to install. Each check runs in a fresh
interpreter, since this test process has long imported everything.
"""

import functools
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from pgjax import _xla, cli

# what `pip install pgjax` leaves out: the train extra, and the test extra's chex and rlax
# (nothing in pgjax/ imports those two)
NOT_INSTALLED = (*cli.TRAINING_STACK, "chex", "rlax")
# the subpackages that need the training stack (pgjax.cli checks for it when it runs)
TRAINING_SUBPACKAGES = ("pgjax.algos", "pgjax.envs", "pgjax.runs", "pgjax.variance")

SNAPSHOT = textwrap.dedent(
    """
    import json, os, sys
    import jax  # jax itself sets a few variables (TF_CPP_MIN_LOG_LEVEL, …) as it loads

    def snapshot():
        return {"env": dict(os.environ),
                "config": {k: repr(v) for k, v in jax.config.values.items()}}

    before = snapshot()
    tolerant = sys.argv[1:2] == ["--tolerant"]
    for statement in sys.argv[1 + tolerant:]:
        try:
            exec(statement, {})
        except Exception:
            if not tolerant:
                raise
    after = snapshot()
    loaded = sorted({m.partition(".")[0] for m in sys.modules} - {"pgjax", "__main__"})
    pgjax_loaded = sorted(m for m in sys.modules if m.startswith("pgjax."))
    # without jax._src: an emulated device count asked for now takes effect only if the
    # backend has not started yet
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=3"
    started = len(jax.devices("cpu")) != 3
    print(json.dumps({"before": before, "after": after, "loaded": loaded,
                      "pgjax_loaded": pgjax_loaded, "backend_started": started}))
    """
)

# Makes the modules named in argv[1] (comma-separated) missing, as if not installed:
# each import of them, or of a submodule, raises ModuleNotFoundError.
WITHOUT = textwrap.dedent(
    """
    import sys

    class NotInstalled:
        missing = frozenset(sys.argv.pop(1).split(","))

        def find_spec(self, name, path=None, target=None):
            if name.partition(".")[0] in self.missing:
                raise ModuleNotFoundError(f"No module named {name!r}", name=name)
            return None

    sys.meta_path.insert(0, NotInstalled())
    """
)


def _run_without(missing, code, *args):
    """`code` run in a fresh interpreter where the modules `missing` are not installed."""
    clean = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "NPROC")}
    return subprocess.run(
        [sys.executable, "-c", WITHOUT + code, ",".join(missing), *args],
        env=clean,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _changed(got):
    before, after = got["before"]["env"], got["after"]["env"]
    return {k: after.get(k) for k in set(before) | set(after) if before.get(k) != after.get(k)}


def _snapshot(*statements, **env):
    unset = ("XLA_FLAGS", "NPROC", "JAX_NUM_CPU_DEVICES", "JAX_PLATFORMS", "PGJAX_NO_XLA_FLAGS")
    clean = {k: v for k, v in os.environ.items() if k not in unset}
    out = subprocess.run(
        [sys.executable, "-c", SNAPSHOT, *statements],
        env={**clean, **env},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "statement",
    [
        # pgjax's __init__ imports pgjax.estimators and pgjax.exact, so one process covers all
        "import pgjax, pgjax.estimators, pgjax.exact",
        "from pgjax import *",
    ],
)
def test_importing_the_estimator_layer_changes_nothing(statement):
    got = _snapshot(statement)
    assert _changed(got) == {}
    assert got["after"]["config"] == got["before"]["config"]
    assert not got["backend_started"]
    assert not set(got["loaded"]) & {*cli.TRAINING_STACK, "chex"}, got["loaded"]
    training = [
        m for m in got["pgjax_loaded"] if m.startswith((*TRAINING_SUBPACKAGES, "pgjax.cli"))
    ]
    assert training == []


def test_the_backend_probe_sees_a_started_backend():
    # the control for the test above: a computation starts the backend, and the probe says so
    assert _snapshot("import jax.numpy as jnp; jnp.zeros(1).block_until_ready()")["backend_started"]


def test_the_star_import_takes_the_estimators_and_the_subpackages_stay_reachable():
    code = textwrap.dedent(
        """
        import sys
        names = {}
        exec("from pgjax import *", names)
        print("gae" in names, "categorical_log_prob" in names, "exact" in names,
              "algos" in names, "envs" in names, "pgjax.envs" in sys.modules)
        import pgjax
        pgjax.envs  # reached as an attribute, it is imported then
        print("pgjax.envs" in sys.modules)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["True", "True", "True", "False", "False", "False", "True"]


RUN_CLI = "import runpy; runpy.run_module('pgjax', run_name='__main__')"


COMMAND_LINES = [
    ["train", "ppo", "CartPole-v1", "--seeds", "2"],
    ["eval", "runs/ppo"],
    ["variance", "ShortCorridor"],
    ["bench", "estimators"],
    ["envs"],
    ["algos"],
    ["--help"],
]

# The two scenarios of `pip install pgjax` (the training extras not installed), run in
# this order by one fresh interpreter (`_without_the_training_extras`): the estimator
# layer and pgjax.exact are imported, every module of theirs, and computed with, and
# what of the missing modules got loaded is read then; after that each command line
# runs through cli.main. The commands' answers read nothing the first scenario left
# (`from pgjax import cli` imports pgjax, and so the estimator layer, anyway).
WITHOUT_THE_TRAINING_EXTRAS = textwrap.dedent(
    """
    import contextlib, importlib, io, json, pkgutil, sys
    missing, command_lines = json.loads(sys.argv[1]), json.loads(sys.argv[2])
    for name in missing:  # the harness: these are missing here
        try:
            importlib.import_module(name)
        except ModuleNotFoundError:
            pass
        else:
            raise AssertionError(f"{name} is importable")
    import numpy as np
    import pgjax, pgjax.estimators, pgjax.exact
    for package in (pgjax.estimators, pgjax.exact):
        for module in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
            importlib.import_module(module.name)
    logits = np.array([[0.5, -1.0, 2.0], [0.0, 0.0, 0.0]], np.float32)
    log_probs = pgjax.categorical_log_prob(logits, np.array([2, 1]))
    # scalar LQG: P = (q + r k²)/(1 − γL²), C = P s₀ + (r σ² + γ P (w + b² σ²))/(1 − γ)
    a, b, q, r, w, s0, gamma, k, std = 1.2, 0.5, 1.0, 0.1, 0.2, 1.0, 0.9, -1.0, 0.3
    problem = pgjax.exact.LinearQuadraticGaussian(
        *(np.array([[x]]) for x in (a, b, q, r, w, s0)), np.array(gamma))
    cost = pgjax.exact.lqg_cost(problem, np.array([[k]]), np.array([std]))
    value = (q + r * k**2) / (1 - gamma * (a + b * k) ** 2)
    truth = value * s0 + (r * std**2 + gamma * value * (w + b**2 * std**2)) / (1 - gamma)
    leaked = sorted(m for m in sys.modules if m.partition(".")[0] in missing)
    estimators = [log_probs.tolist(), float(cost), truth, leaked]

    from pgjax import cli
    commands = []
    for argv in command_lines:
        err, out = io.StringIO(), io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            status = cli.main(argv)
        commands.append([status, out.getvalue(), err.getvalue()])
    print(json.dumps({"estimators": estimators, "commands": commands}))
    """
)


@functools.cache
def _without_the_training_extras() -> dict:
    out = _run_without(
        NOT_INSTALLED,
        WITHOUT_THE_TRAINING_EXTRAS,
        json.dumps(NOT_INSTALLED),
        json.dumps(COMMAND_LINES),
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_estimator_layer_and_exact_work_without_the_training_extras():
    log_probs, cost, truth, leaked = _without_the_training_extras()["estimators"]
    assert leaked == []
    logits = np.array([[0.5, -1.0, 2.0], [0.0, 0.0, 0.0]])
    reference = logits - np.log(np.exp(logits).sum(axis=1, keepdims=True))
    np.testing.assert_allclose(log_probs, reference[[0, 1], [2, 1]], rtol=1e-6)
    np.testing.assert_allclose(cost, truth, rtol=1e-5)


def test_every_command_without_the_training_extras_says_what_to_install():
    results = _without_the_training_extras()["commands"]
    for argv, (status, stdout, stderr) in zip(COMMAND_LINES, results, strict=True):
        assert status == 2 and stdout == "", (argv, status, stdout, stderr)
        lines = stderr.splitlines()
        assert len(lines) == 1, (argv, stderr)
        command = "pgjax" if argv[0].startswith("-") else f"pgjax {argv[0]}"
        assert lines[0].startswith(f"{command} needs the training extras"), lines
        assert all(name in lines[0] for name in cli.TRAINING_STACK), lines
        assert lines[0].endswith('pip install "pgjax[train]"'), lines


def test_the_command_names_only_the_modules_missing_and_exits_with_status_2():
    out = _run_without(["matplotlib"], RUN_CLI, "envs")  # as `python -m pgjax envs`
    assert out.returncode == 2, out.stderr[-3000:]
    assert out.stderr.splitlines() == [
        "pgjax envs needs the training extras, which are not installed (no module "
        'matplotlib): pip install "pgjax[train]"'
    ]


def test_the_install_check_knows_every_command():
    _, runners = cli._parsers()
    assert sorted(runners) == sorted(cli.COMMANDS)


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


# Every pgjax module and gymnax, in several orders: before the backend starts, with
# gymnax starting it first (PureJaxRL's order), and with a JAX computation first.
IMPORT_ORDERS = {
    "pgjax first": (
        "import pgjax.algos",
        "import pgjax.envs",
        "import pgjax.runs",
        "import pgjax.variance",
        "import gymnax",
    ),
    "gymnax first": (
        "import gymnax",
        "import pgjax.variance",
        "import pgjax.runs",
        "import pgjax.envs",
        "import pgjax.algos",
    ),
    "computation first": (
        "import jax.numpy as jnp; jnp.ones(1).block_until_ready()",
        "import pgjax; pgjax.envs.make('CartPole-v1')",
        "import pgjax.runs, pgjax.variance, pgjax.algos",
    ),
}
# with emulated CPU devices asked for, where pgjax once raised NPROC
EMULATED = {"XLA_FLAGS": f"{_xla.DEVICE_COUNT_FLAG}=4"}


@functools.cache
def _snapshot_after(order: str) -> dict:
    """The snapshot of a fresh process that imports as `order` says: one process per
    order, which both the order's test and `_changed_by_third_parties` read."""
    return _snapshot(*IMPORT_ORDERS[order], **EMULATED)


@functools.cache
def _changed_by_third_parties() -> dict:
    """What the third-party packages the training stack loads change by themselves."""
    got = _snapshot_after("pgjax first")
    others = [f"import {m}" for m in got["loaded"] if not m.startswith("_")]
    return _changed(_snapshot("--tolerant", *others, **EMULATED))


@pytest.mark.parametrize("order", list(IMPORT_ORDERS))
def test_no_import_order_changes_an_environment_variable_or_a_jax_setting(order):
    got = _snapshot_after(order)
    assert {"gymnax", "flax"} <= set(got["loaded"])
    assert {"pgjax.algos", "pgjax.envs", "pgjax.runs", "pgjax.variance"} <= set(got["pgjax_loaded"])
    by_others = _changed_by_third_parties()
    assert "XLA_FLAGS" not in by_others and "NPROC" not in by_others
    changed = {k: v for k, v in _changed(got).items() if by_others.get(k, object()) != v}
    assert changed == {}
    assert got["after"]["config"] == got["before"]["config"]


def test_the_snapshot_sees_a_changed_variable_and_setting():
    # the control for the test above
    got = _snapshot(
        "import os; os.environ['XLA_FLAGS'] = '--xla_cpu_enable_fast_math=false'",
        "import jax; jax.config.update('jax_num_cpu_devices', 2)",
    )
    assert _changed(got) == {"XLA_FLAGS": "--xla_cpu_enable_fast_math=false"}
    assert got["after"]["config"]["jax_num_cpu_devices"] == "2"
    assert got["before"]["config"]["jax_num_cpu_devices"] == "-1"


def test_backend_started_answers_without_changing_a_setting():
    code = textwrap.dedent(
        """
        import jax
        from pgjax import _xla
        before = (jax.config.jax_num_cpu_devices, _xla.backend_started(),
                  jax.config.jax_num_cpu_devices)
        jax.numpy.zeros(1).block_until_ready()
        print(before, _xla.backend_started(), len(jax.devices("cpu")))
        """
    )
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=3"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-3000:]
    # not started, then started; and the probe left the device count the user asked for
    assert out.stdout.split("\n")[-2] == "(-1, False, -1) True 3"
