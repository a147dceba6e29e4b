"""The code generation the suite compiles at, and the default one that users get.

Compiling dominates the suite, and two XLA:CPU options set how long a compile takes: LLVM's
optimisation level (default 2) and the MLIR fusion emitters (on by default), which generate
the fused elementwise kernels. The suite compiles at level 1 without the fusion emitters
(SUITE_FLAGS): against level 1 with them, tests/estimators/test_returns.py with
tests/test_exact_lqg.py took 25 % less CPU time (57 s against 76 s, run side by side on the
2-core AMD EPYC, 2026-12-23). Every HLO pass (fusion, layout, SPMD partitioning) is the
same; the float roundings are not. At level 1 they happened to equal the default's on the
programs the in-process tests compare bit for bit with recorded or fresh-process results
(the saved runs' action distributions, PureJaxRL's first rollout, a run resumed in this
process after a signal), at level 0 they did not (the same tests, measured), so level 0
(FAST) is only for fresh processes whose checks are about processes, devices, files and
output. The golden metrics and the resumed saved runs, which hold users' arithmetic bit for
bit, run in a fresh process with the user's own flags (:func:`default_codegen_environment`).
A flag the user set is kept.
"""

from __future__ import annotations

import os

SUITE_FLAGS = ("--xla_backend_optimization_level=1", "--xla_cpu_use_fusion_emitters=false")
# the cheapest: for fresh processes whose checks are not about numbers (later flags win)
FAST = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
USERS_FLAGS = "PGJAX_TESTS_USERS_XLA_FLAGS"  # XLA_FLAGS as the suite found them


def _name(flag: str) -> str:
    return flag.split("=", 1)[0]


def set_suite_flags() -> None:
    """Adds SUITE_FLAGS to XLA_FLAGS, for this process and the ones it starts, once, before
    jax is imported; a flag the user set keeps the user's value."""
    if USERS_FLAGS in os.environ:
        return
    users = os.environ.get("XLA_FLAGS", "")
    os.environ[USERS_FLAGS] = users
    given = {_name(flag) for flag in users.split()}
    added = [flag for flag in SUITE_FLAGS if _name(flag) not in given]
    os.environ["XLA_FLAGS"] = " ".join([*users.split(), *added])


def default_codegen_environment(**extra: str) -> dict[str, str]:
    """This process's environment with XLA_FLAGS as the user gave them (the suite's
    additions taken out), updated with `extra`."""
    return {**os.environ, "XLA_FLAGS": os.environ.get(USERS_FLAGS, ""), **extra}
