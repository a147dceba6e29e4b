"""The JAX settings pgjax applies when asked: CPU devices per core, the compilation cache.

Importing pgjax, or any of its subpackages, in any order, changes no environment
variable and no JAX setting. Two functions change settings when called, each before the
setting is read: :func:`use_cpu_cores` (the XLA:CPU device count, read when JAX's
backend starts) and :func:`use_compile_cache` (JAX's persistent compilation cache, read
at the first compilation). ``pgjax train`` calls both for its own process.

Before issue 29, ``pgjax.algos`` switched off XLA:CPU's concurrency-optimised scheduler
in ``XLA_FLAGS``, because ``jax.jit(jax.vmap(trainer))`` could deadlock under it on jax
0.10: flax's orthogonal initialiser under ``vmap`` is a batched LAPACK QR, whose kernel
waits on the thread pool the scheduler fills (``pgjax/_batching.py``,
``benchmarks/deadlock.py``). pgjax's programs no longer contain a batched LAPACK kernel
(:func:`pgjax.algos.networks.orthogonal`), so no flag is needed.
"""

from __future__ import annotations

import os
import pathlib
import warnings

DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"

_cores_set: int | None = None  # the CPU device count use_cpu_cores set, if it did


def backend_started() -> bool:
    """Whether JAX's backend has started in this process, asked through public API only.

    ``jax_num_cpu_devices`` can change only before the backend starts (JAX raises a
    RuntimeError after), and nothing reads it until then: changing it and changing it
    back answers the question and leaves every setting as it was. Importing jax does not
    start the backend; the first computation, device query or gymnax import does.
    """
    import jax

    # jax's Config declares no attribute per option (they are registered at run time)
    current = jax.config.jax_num_cpu_devices  # type: ignore[attr-defined]
    try:
        jax.config.update("jax_num_cpu_devices", 2 if current == 1 else 1)
    except RuntimeError:
        return True
    jax.config.update("jax_num_cpu_devices", current)
    return False


def user_cpu_devices() -> int | None:
    """The CPU device count the user set, or None: ``jax_num_cpu_devices`` (in
    ``jax.config``, or ``JAX_NUM_CPU_DEVICES``, which sets it), else
    ``--xla_force_host_platform_device_count`` in ``XLA_FLAGS``; not one
    :func:`use_cpu_cores` set."""
    import jax

    configured = jax.config.jax_num_cpu_devices  # type: ignore[attr-defined]
    if configured >= 0 and _cores_set is None:
        return int(configured)
    for flag in reversed(os.environ.get("XLA_FLAGS", "").split()):
        if flag.startswith(DEVICE_COUNT_FLAG + "="):
            count = flag.partition("=")[2]
            return int(count) if count.strip().isdigit() else None
    return None


def cores() -> int:
    """The cores this process may run on: its CPU affinity, so ``taskset`` pinning counts."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def use_cpu_cores(devices: int | None = None) -> int:
    """One XLA:CPU device per core (or `devices` of them), so seeds train on every core.

    XLA:CPU runs one device's program on about one core, so ``jit(vmap(trainer))`` over
    many seeds on one device leaves the other cores mostly idle; with one device per core
    ``pgjax.runs.sharding.train`` (and ``pgjax train``, which does this by default) lays
    the seeds over all of them. Call it before any JAX computation and before importing
    gymnax (both start JAX's backend, which reads the device count once)::

        import pgjax
        pgjax.use_cpu_cores()          # first: one CPU device per core
        from pgjax.algos import ppo    # then the training stack
        from pgjax.runs import sharding

    A device count the user already set (``jax_num_cpu_devices`` in ``jax.config``,
    ``JAX_NUM_CPU_DEVICES``, or ``--xla_force_host_platform_device_count`` in
    ``XLA_FLAGS``) is kept. Sets ``jax.config.update("jax_num_cpu_devices", n)`` and no
    environment variable; on a GPU or TPU machine the extra CPU devices are unused.
    Returns the CPU device count the backend will have.

    Raises:
      ValueError: `devices` is not a positive int or None.
      RuntimeError: JAX's backend has already started, so the count cannot change.
    """
    import jax

    if (
        isinstance(devices, bool)
        or not (devices is None or isinstance(devices, int))
        or (devices is not None and devices < 1)
    ):
        raise ValueError(f"use_cpu_cores: devices must be a positive int or None, got {devices!r}")
    global _cores_set
    own = user_cpu_devices()
    if own is not None:
        return own
    if backend_started():
        if _cores_set is not None and devices in (None, _cores_set):
            return _cores_set  # this call again: already in effect
        raise RuntimeError(
            f"use_cpu_cores: JAX's backend has already started with "
            f"{jax.local_device_count('cpu')} CPU device(s); call it before any JAX "
            f"computation and before importing gymnax or pgjax.algos, or start Python "
            f"with JAX_NUM_CPU_DEVICES=N"
        )
    count = cores() if devices is None else devices
    jax.config.update("jax_num_cpu_devices", count)
    _cores_set = count
    return count


def compile_cache_folder() -> pathlib.Path:
    """Where :func:`use_compile_cache` keeps compiled programs by default: the user's
    cache folder, ``$XDG_CACHE_HOME/pgjax/jax`` or ``~/.cache/pgjax/jax``."""
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(base) / "pgjax" / "jax"


def use_compile_cache(folder: str | os.PathLike | None = None) -> pathlib.Path | None:
    """JAX's persistent compilation cache, so a rerun of the same program skips compiling.

    `folder` defaults to :func:`compile_cache_folder`; a cache the user set
    (``JAX_COMPILATION_CACHE_DIR``, or ``jax_compilation_cache_dir`` in ``jax.config``)
    is kept, and ``PGJAX_NO_COMPILE_CACHE=1`` turns the cache off. JAX stores only
    programs that took at least ``jax_persistent_cache_min_compile_time_secs`` (1 s by
    default) to compile: the training loops, not the small helpers. Call it before the
    first compilation. Returns the folder in use, or None when there is none (also when
    the folder cannot be made, which a RuntimeWarning says).
    """
    import jax

    if os.environ.get("PGJAX_NO_COMPILE_CACHE", "").strip().lower() not in ("", "0", "false"):
        return None
    # jax's Config declares no attribute per option (they are registered at run time)
    own = jax.config.jax_compilation_cache_dir  # type: ignore[attr-defined]
    if own:
        return pathlib.Path(own)
    path = pathlib.Path(compile_cache_folder() if folder is None else folder)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        warnings.warn(
            f"pgjax: no compilation cache: cannot make {path} ({error.strerror}); "
            "every run compiles anew",
            RuntimeWarning,
            stacklevel=2,
        )
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    return path
