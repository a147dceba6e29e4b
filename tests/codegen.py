"""The code generation the suite compiles at, and the default one that users get.

Compiling dominates the suite, and two XLA:CPU options set how long a compile takes: LLVM's
optimisation level (default 2) and the MLIR fusion emitters (on by default), which generate
the fused elementwise kernels. The suite compiles at level 0 without the fusion emitters
(SUITE_FLAGS, for this process and the ones it starts; FAST is the same flags as one
string, for a fresh process whose XLA_FLAGS a test writes itself). Measured side by side
on the 2-core AMD EPYC: tests/estimators/test_returns.py with tests/test_exact_lqg.py took
76 CPU-s at level 1 with the emitters, 57 at level 1 without them and 47 at level 0 without
them (2026-12-23); compiling the golden PPO and A2C loops took 14.1 and 12.1 CPU-s at the
default, 5.5 and 4.4 at level 1 without the emitters, 2.5 and 1.5 at level 0 without them;
tests/algos with three files of tests/runs took 336 CPU-s at level 1 and 210 at level 0
(2026-12-24). Every HLO pass (fusion, layout, SPMD partitioning) is the same; the float
roundings are not (the saved runs' recorded actions differed in the last bits), and at
level 0 one computation compiled inside two different programs (PureJaxRL's PPO with and
without the README's GAE, a whole `pgjax train` run and its chunks) can round differently
too. So the tests that
hold users' arithmetic bit for bit run in fresh processes with the user's own flags
(:func:`default_codegen_environment`): the saved 0.2.0 runs (acting and resuming),
PureJaxRL's first rollout; and the tests that compare two runs bit for bit in this process
compare runs of the same programs (a run resumed after a fault with the same command run
uninterrupted; the golden metrics, recorded at these flags, with the program that recorded
them). A flag the user set is kept.
"""

from __future__ import annotations

import os

SUITE_FLAGS = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
FAST = " ".join(SUITE_FLAGS)  # for a child's XLA_FLAGS written afresh (later flags win)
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


# each code-generation flag, by the prefix its value gets in code_generation's name
NAMED = {
    "--xla_backend_optimization_level": "llvm-O",
    "--xla_cpu_use_fusion_emitters": "fusion-emitters-",
}


def code_generation() -> str:
    """The XLA:CPU code-generation flags in effect, as XLA_FLAGS gives them (the last of a
    repeated flag winning), as a name: ``llvm-O0-fusion-emitters-false`` for the suite's,
    ``default-codegen`` when none is set (the golden files' names, tests/golden)."""
    given = {}
    for flag in os.environ.get("XLA_FLAGS", "").split():
        if _name(flag) in NAMED:
            given[_name(flag)] = flag.partition("=")[2]
    named = [f"{prefix}{given[name]}" for name, prefix in NAMED.items() if name in given]
    return "-".join(named) or "default-codegen"
