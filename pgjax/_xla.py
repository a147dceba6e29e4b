"""XLA settings pgjax needs before JAX starts its backend.

On jax 0.10 CPU, ``jax.jit(jax.vmap(train))`` over seeds for a PPO-style loop (nested
scans with many small independent ops) deadlocks in most processes — every thread idle
in a futex wait — under XLA:CPU's concurrency-optimised scheduler. Turning that
scheduler off removes the hang. The flag is read once, when the backend initialises,
so ``import pgjax`` adds it to ``XLA_FLAGS`` (unless the user set it themselves), and
the training loops warn when it cannot have taken effect.
"""

from __future__ import annotations

import os
import warnings

SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
_backend_started_first = False


def configure() -> None:
    """Adds ``SCHEDULER_FLAG=false`` to XLA_FLAGS; notes whether that was too late."""
    global _backend_started_first
    from jax._src import xla_bridge  # importing jax does not start the backend

    _backend_started_first = xla_bridge.backends_are_initialized()
    flags = os.environ.get("XLA_FLAGS", "")
    if SCHEDULER_FLAG not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {SCHEDULER_FLAG}=false".strip()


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
