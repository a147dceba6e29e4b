"""XLA settings the training stack needs before JAX starts its backend.

On jax 0.10 CPU, ``jax.jit(jax.vmap(train))`` over seeds for pgjax's loops deadlocks —
every thread idle in a futex wait — under XLA:CPU's concurrency-optimised scheduler. The
cause (read off hung processes with gdb; ``benchmarks/deadlock.py``): under ``vmap`` the
orthogonal initialisation of the networks' layers is jaxlib's batched LAPACK kernel
``lapack_sorgqr_ffi``, which splits its batch over XLA:CPU's intra-op thread pool and
blocks until the pieces finish; the scheduler makes several such kernels ready at once,
and when every pool thread runs one, none is left to run the pieces. Turning the
scheduler off removes the hang. The flag is read once, when the backend initialises.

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
import pathlib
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


def user_cpu_devices() -> int | None:
    """The CPU device count the user set (``XLA_FLAGS`` or ``JAX_NUM_CPU_DEVICES``), or None."""
    named = DEVICE_COUNT_FLAG in os.environ.get("XLA_FLAGS", "")
    return requested_cpu_devices() if named or os.environ.get("JAX_NUM_CPU_DEVICES") else None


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

    A device count the user already set (``--xla_force_host_platform_device_count`` in
    ``XLA_FLAGS``, or ``JAX_NUM_CPU_DEVICES``) is kept. Sets ``XLA_FLAGS`` (and, through
    :func:`configure`, the scheduler flag and ``NPROC``); on a GPU or TPU machine the extra
    CPU devices are unused. Returns the CPU device count the backend will have.

    Raises:
      RuntimeError: JAX's backend has already started, so the count cannot change.
    """

    if (
        isinstance(devices, bool)
        or not (devices is None or isinstance(devices, int))
        or (devices is not None and devices < 1)
    ):
        raise ValueError(f"use_cpu_cores: devices must be a positive int or None, got {devices!r}")
    global _cores_set
    own = user_cpu_devices()
    if own is not None and _cores_set is None:
        configure()
        return own
    if backend_started():
        import jax

        if _cores_set is not None and devices in (None, _cores_set):
            return _cores_set  # this call again: already in effect
        raise RuntimeError(
            f"use_cpu_cores: JAX's backend has already started with "
            f"{jax.local_device_count('cpu')} CPU device(s); call it before any JAX "
            f"computation and before importing gymnax or pgjax.algos, or start Python "
            f"with XLA_FLAGS={DEVICE_COUNT_FLAG}=N"
        )
    count = cores() if devices is None else devices
    flags = " ".join(
        flag
        for flag in os.environ.get("XLA_FLAGS", "").split()
        if not flag.startswith(DEVICE_COUNT_FLAG + "=")
    )  # a call before this one
    os.environ["XLA_FLAGS"] = f"{flags} {DEVICE_COUNT_FLAG}={count}".strip()
    _cores_set = count
    configure()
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

    flags = os.environ.get("XLA_FLAGS", "")
    if opted_out():
        _outcome = "opted_out"
    elif SCHEDULER_FLAG in flags:
        _outcome = "user"
    elif backend_started():
        _outcome = "too_late"
    else:
        os.environ["XLA_FLAGS"] = f"{flags} {SCHEDULER_FLAG}=false".strip()
        _outcome = "set"
    if _outcome in ("set", "user") and not backend_started():
        threads = collective_threads(requested_cpu_devices())
        if "NPROC" not in os.environ and threads > (os.cpu_count() or 1):
            os.environ["NPROC"] = str(threads)
    return _outcome


def __getattr__(name: str) -> str:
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
