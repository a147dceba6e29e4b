"""XLA settings the training stack needs before JAX starts its backend.

On jax 0.10 CPU, ``jax.jit(jax.vmap(train))`` over seeds for a PPO-style loop (nested
scans with many small independent ops) can deadlock — every thread idle in a futex
wait — under XLA:CPU's concurrency-optimised scheduler. Turning that scheduler off
removes the hang. The flag is read once, when the backend initialises.

Collectives across emulated CPU devices (``--xla_force_host_platform_device_count=N``,
or ``JAX_NUM_CPU_DEVICES``) have the same kind of trap: each device taking part in an
all-gather or all-reduce blocks one thread of XLA:CPU's thread pool until all have
arrived, and the pool has one thread per core. With more devices than threads the
rendezvous never completes (the program hangs until XLA's rendezvous timeout aborts
it). The pool's size is read from ``NPROC`` when the backend starts.

So :func:`configure` sets, in this process's environment, exactly:

- ``XLA_FLAGS``: appends ``--xla_cpu_enable_concurrency_optimized_scheduler=false``,
  unless the flag is already there (a user's own setting, ``=true`` included, is kept);
- ``NPROC``: twice the requested CPU device count (a margin over the one thread per
  device that a rendezvous needs; see ``benchmarks/README.md``, section ``devices.py``),
  only when devices are emulated, that is more than the cores, and only if ``NPROC``
  is unset.

It does so only if JAX's backend has not started yet (later, the variables would change
nothing in this process), and not at all with ``PGJAX_NO_XLA_FLAGS=1``. Who calls it:
the training stack, as the first thing it does — the first line of ``pgjax.algos``
(``from pgjax._xla import configured_for_training``), and ``pgjax.envs`` / ``.algos`` /
``.variance`` reached as attributes of ``pgjax``. ``import pgjax`` (the estimators,
``pgjax.exact``) changes no environment variable and no JAX setting.

Where the backend had already started with the scheduler on (gymnax, or any JAX
computation, ran first), the training loops raise a RuntimeWarning before they compile
(:func:`warn_if_unsafe`, from ``Trainer.__call__``, ``checkpoint.train_resumable`` and
``sharding.train``), saying what to do.
"""

from __future__ import annotations

import os
import warnings

SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
OPT_OUT = "PGJAX_NO_XLA_FLAGS"

# What configure() found and did: None before the first call, then one of
#   "set"        the backend had not started; pgjax set the flag (and NPROC if needed)
#   "user"       XLA_FLAGS already named the scheduler flag; left as it is
#   "opted_out"  PGJAX_NO_XLA_FLAGS was set; nothing changed
#   "too_late"   the backend had started without the flag; nothing changed (it would do
#                nothing now), and the training loops warn
_outcome: str | None = None


def opted_out() -> bool:
    """Whether ``PGJAX_NO_XLA_FLAGS`` asks pgjax to leave XLA's environment alone."""
    return os.environ.get(OPT_OUT, "").strip().lower() not in ("", "0", "false", "no")


def requested_cpu_devices() -> int:
    """The CPU device count asked for in the environment (1 when none is)."""
    count = os.environ.get("JAX_NUM_CPU_DEVICES", "")
    for flag in os.environ.get("XLA_FLAGS", "").split():
        if flag.startswith(DEVICE_COUNT_FLAG + "="):
            count = flag.partition("=")[2]
    return int(count) if count.strip().isdigit() else 1


def collective_threads(devices: int) -> int:
    """The CPU thread pool size under which collectives over `devices` cannot hang."""
    return max(os.cpu_count() or 1, 2 * devices)


def configure() -> str:
    """Sets ``XLA_FLAGS`` (and ``NPROC``) for the training loops; returns what it did.

    Idempotent: only the first call acts, and later ones return its outcome ("set",
    "user", "opted_out" or "too_late"; see the module docstring).
    """
    global _outcome
    if _outcome is not None:
        return _outcome
    from jax._src import xla_bridge  # importing jax does not start the backend

    flags = os.environ.get("XLA_FLAGS", "")
    if opted_out():
        _outcome = "opted_out"
    elif SCHEDULER_FLAG in flags:
        _outcome = "user"
    elif xla_bridge.backends_are_initialized():
        _outcome = "too_late"
    else:
        os.environ["XLA_FLAGS"] = f"{flags} {SCHEDULER_FLAG}=false".strip()
        _outcome = "set"
    if _outcome in ("set", "user") and not xla_bridge.backends_are_initialized():
        threads = collective_threads(requested_cpu_devices())
        if "NPROC" not in os.environ and threads > (os.cpu_count() or 1):
            os.environ["NPROC"] = str(threads)
    return _outcome


def __getattr__(name: str):
    # ``from pgjax._xla import configured_for_training``, the first line of pgjax.algos:
    # one import statement that applies configure() before the lines below it import
    # gymnax (which starts JAX's backend).
    if name == "configured_for_training":
        return configure()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def scheduler_is_safe() -> bool:
    """False only where pgjax's setting could not take effect: the backend started first.

    A user's own setting of the flag (``=true`` included) and the opt-out count as
    deliberate, and as safe here.
    """
    return configure() != "too_late"


WARNING = (
    "pgjax: JAX's backend started before pgjax.algos was imported (importing gymnax, or "
    "any JAX computation, starts it), so pgjax could not switch off XLA:CPU's "
    "concurrency-optimised scheduler, under which jit(vmap(train)) can deadlock on jax "
    "0.10. Fix: import pgjax.algos before gymnax and before any JAX computation, or start "
    f"Python with XLA_FLAGS={SCHEDULER_FLAG}=false (or set {OPT_OUT}=1 to silence this)."
)


def warn_if_unsafe() -> None:
    """A RuntimeWarning when a compiled training loop may deadlock on this CPU backend.

    Called by the loops at trace time, so it comes before anything compiles.
    """
    if scheduler_is_safe():
        return
    import jax

    if jax.default_backend() == "cpu":
        warnings.warn(WARNING, RuntimeWarning, stacklevel=3)


def warn_if_collectives_may_hang(num_devices: int) -> None:
    """A RuntimeWarning when `num_devices` CPU devices outnumber the thread pool's share."""
    import jax

    if jax.default_backend() != "cpu" or num_devices <= 1:
        return
    nproc = os.environ.get("NPROC", "")
    pool = int(nproc) if nproc.isdigit() else (os.cpu_count() or 1)
    if pool < collective_threads(num_devices):
        warnings.warn(
            f"{num_devices} CPU devices but XLA:CPU's thread pool has {pool} threads: "
            "collectives across the devices can hang. Start Python with "
            f"NPROC={collective_threads(num_devices)} (importing pgjax.algos before JAX "
            f"starts its backend with {DEVICE_COUNT_FLAG}=N in XLA_FLAGS does this for you).",
            RuntimeWarning,
            stacklevel=3,
        )
