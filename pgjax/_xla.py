"""XLA settings pgjax needs before JAX starts its backend.

On jax 0.10 CPU, ``jax.jit(jax.vmap(train))`` over seeds for a PPO-style loop (nested
scans with many small independent ops) deadlocks in most processes — every thread idle
in a futex wait — under XLA:CPU's concurrency-optimised scheduler. Turning that
scheduler off removes the hang. The flag is read once, when the backend initialises,
so ``import pgjax`` adds it to ``XLA_FLAGS`` (unless the user set it themselves), and
the training loops warn when it cannot have taken effect.

Collectives across emulated CPU devices (``--xla_force_host_platform_device_count=N``,
or ``JAX_NUM_CPU_DEVICES``) have the same kind of trap: each device taking part in an
all-gather or all-reduce blocks one thread of XLA:CPU's thread pool until all have
arrived, and the pool has one thread per core. With more devices than threads the
rendezvous never completes (the program hangs, then aborts after 40 s). The pool's size
is read from ``NPROC`` when the backend starts, so ``configure`` raises ``NPROC`` to
twice the requested device count (one per device was measured to be not enough) when
the cores are fewer, unless the user set ``NPROC`` themselves.
"""

from __future__ import annotations

import os
import warnings

SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
_backend_started_first = False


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


def configure() -> None:
    """Adds ``SCHEDULER_FLAG=false`` to XLA_FLAGS; notes whether that was too late."""
    global _backend_started_first
    from jax._src import xla_bridge  # importing jax does not start the backend

    _backend_started_first = xla_bridge.backends_are_initialized()
    flags = os.environ.get("XLA_FLAGS", "")
    if SCHEDULER_FLAG not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {SCHEDULER_FLAG}=false".strip()
    threads = collective_threads(requested_cpu_devices())
    if "NPROC" not in os.environ and threads > (os.cpu_count() or 1):
        os.environ["NPROC"] = str(threads)


def scheduler_is_safe() -> bool:
    """Whether the running backend started with the deadlocking scheduler switched off."""
    flag_off = f"{SCHEDULER_FLAG}=false" in os.environ.get("XLA_FLAGS", "")
    return flag_off and not _backend_started_first


def warn_if_unsafe() -> None:
    """A RuntimeWarning when a compiled training loop may deadlock on this CPU backend."""
    import jax

    if jax.default_backend() == "cpu" and not scheduler_is_safe():
        warnings.warn(
            "JAX's CPU backend started before pgjax could switch off XLA's concurrency-"
            "optimised scheduler, under which jit(vmap(train)) can deadlock on jax 0.10. "
            "Import pgjax before running any JAX computation, or start Python with "
            f"XLA_FLAGS='{SCHEDULER_FLAG}=false'.",
            RuntimeWarning,
            stacklevel=3,
        )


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
            f"NPROC={collective_threads(num_devices)} (import pgjax before JAX starts its "
            f"backend with {DEVICE_COUNT_FLAG}=N in XLA_FLAGS does this for you).",
            RuntimeWarning,
            stacklevel=3,
        )
