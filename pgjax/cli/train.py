"""``pgjax train ALGO ENV``: every seed at once, checked before it starts, never lost.

Every option and output is checked before anything compiles. Training goes through
:func:`pgjax.runs.checkpoint.train_resumable` whether or not it checkpoints, so a run
gives bitwise the same result with and without ``--checkpoint-every``, and however
often it was interrupted and resumed. Every run leaves its final policy in
``DIR/policy.msgpack`` (:mod:`pgjax.runs.store`).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import math
import os
import pathlib
import shutil
import signal
import sys
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, NamedTuple, NoReturn

import numpy as np

from pgjax.cli import _options, _signals

if TYPE_CHECKING:
    from gymnax.environments import environment
    from jax.sharding import Mesh

    from pgjax.algos.config import Part
    from pgjax.algos.trainer import Trainer
    from pgjax.runs.checkpoint import TrainingInterrupted, TrainResult
    from pgjax.runs.registry import Algorithm
    from pgjax.runs.store import RunSpec


OUTPUTS = """\
files written to --out DIR:
  run.json            what the run is (algorithm, environment, config, seeds, pgjax
                      version) and its status; written before training starts
  policy.msgpack      the final policy of every seed (checksummed msgpack, no pickle):
                      `pgjax eval DIR`, or pgjax.runs.store.load(DIR) in Python
  metrics.json        the run, the summary, and every metric as [seed][update] lists
                      (NaN as null); steps_total and transitions_total per update
  metrics.csv         long format: one row per (seed, update): steps_total (the
                      --steps budget spent), transitions_total (env transitions that
                      really happened) and one column per metric; empty where NaN
  learning_curve.png  episode return vs steps: the mean over seeds, min-max band
  checkpoints/        with --checkpoint-every K: the newest --keep-checkpoints files;
                      rerunning the same command resumes from the newest intact one

what --steps counts, per algorithm:
"""


def add_parser(
    commands: argparse._SubParsersAction, algorithms: Mapping[str, Algorithm]
) -> argparse.ArgumentParser:
    steps_help = "".join(f"  {name:<13} {algorithms[name].steps}\n" for name in sorted(algorithms))
    train = commands.add_parser(
        "train",
        help="train an algorithm on an environment over many seeds",
        description="Train ALGO on ENV, all seeds at once under jit(vmap): progress on "
        "stderr while it runs, then a summary table per seed. Ctrl-C or "
        "SIGTERM stops it (with --checkpoint-every: after saving the chunk; run the "
        "same command to resume).",
        epilog=OUTPUTS + steps_help,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    _add_run_options(train, algorithms)
    _add_config_options(train)
    _add_output_options(train)
    _add_device_options(train)
    return train


def _add_run_options(parser: argparse.ArgumentParser, algorithms: Mapping[str, Algorithm]) -> None:
    """ALGO, ENV, the seeds and the steps."""
    parser.add_argument(
        "algo",
        metavar="ALGO",
        help=f"the algorithm: {', '.join(sorted(algorithms))} (`pgjax algos`)",
    )
    parser.add_argument(
        "env",
        metavar="ENV",
        help="an environment: one of pgjax's (ShortCorridor, …) or gymnax's "
        "(CartPole-v1, …); `pgjax envs` lists them",
    )
    parser.add_argument(
        "--seeds",
        type=_options.positive_int,
        default=1,
        metavar="N",
        help="number of seeds trained together (default 1)",
    )
    parser.add_argument(
        "--seed",
        type=_options.int_at_least(0),
        default=0,
        metavar="S",
        help="the first seed; the seeds are S, S+1, …, S+N-1 (default 0)",
    )
    parser.add_argument(
        "--steps",
        type=_options.positive_int,
        metavar="STEPS",
        help="the config's total_timesteps per seed; what it counts depends "
        "on the algorithm (see below); the updates it makes must fit an int32",
    )


def _add_config_options(parser: argparse.ArgumentParser) -> None:
    """The config's fields: one value each (--set), or a grid of them (--sweep)."""
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        dest="overrides",
        help="override a config field, parsed by its type (repeatable); "
        "bools take true/false, tuples comma-separated values "
        "(hidden=64,64; the empty tuple: hidden=()), optional fields none; "
        "each field once",
    )
    parser.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="FIELD=V1,V2,…",
        help="train every combination of these values (repeatable; tuple "
        "fields: FIELD=64,64/32,32; each value once; a swept field is not "
        "also given by --set or, for total_timesteps, --steps) × the seeds. "
        "Fields declared as leaves, which only enter the arithmetic "
        "(learning rate, clip, loss weights, gamma, lambda, sigma, …), are "
        "one compiled program over the grid; each combination of static "
        "ones (widths, num_envs, …) is a program of its own. Prints configs "
        "ranked by final return; --out DIR gets sweep.json, sweep.csv, "
        "learning_curves.png and each config's final policy as "
        "DIR/policies/point-K.msgpack (K: its point in sweep.json), which "
        "pgjax eval loads",
    )


def _add_output_options(parser: argparse.ArgumentParser) -> None:
    """Where the run's files go and how it is checkpointed."""
    parser.add_argument(
        "--out",
        type=pathlib.Path,
        metavar="DIR",
        help="write the run's files here (created if missing; see below)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="train afresh, replacing the run already in --out DIR (its checkpoints deleted)",
    )
    parser.add_argument(
        "--checkpoint-every",
        type=_options.positive_int,
        metavar="K",
        help="save a checkpoint to DIR/checkpoints every K updates and "
        "resume from it when rerun (needs --out; a folder holding checkpoints is "
        "only rerun with --checkpoint-every, or --overwrite)",
    )
    parser.add_argument(
        "--keep-checkpoints",
        default="2",
        metavar="K|all",
        help="how many checkpoints to keep, newest first, or all of them "
        "(a series to study along training; default 2)",
    )


def _add_device_options(parser: argparse.ArgumentParser) -> None:
    """The devices and processes it trains on, the compile cache, progress."""
    parser.add_argument(
        "--devices",
        type=_device_count,
        default=None,
        metavar="N",
        help="train over N devices, the seeds and then the environments split "
        "across them; on a CPU, N devices of about one core each (default "
        "'all': on a CPU one device per core, unless XLA_FLAGS sets a "
        "count; the seeds are laid over as many devices as divide them, "
        "and environments are never split; --devices 1: one device)",
    )
    parser.add_argument(
        "--env-shards",
        type=_options.positive_int,
        metavar="K",
        help="of the devices, K split each seed's environments (or ES/CEM "
        "population) and average gradients; the rest split the seeds "
        "(default: as many devices as divide --seeds go to seeds)",
    )
    add_distributed_options(parser)
    parser.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not keep compiled programs in JAX's persistent cache (by "
        "default in $XDG_CACHE_HOME/pgjax/jax or ~/.cache/pgjax/jax, "
        "or $JAX_COMPILATION_CACHE_DIR if set), so a rerun of the same "
        "program compiles again",
    )
    parser.add_argument(
        "--quiet",
        action="store_true",
        help="no progress reports (by default about every 10%% of the updates, on stderr)",
    )


def _device_count(text: str) -> int | None:
    """A positive int, or None for ``all``."""
    return None if text == "all" else _options.positive_int(text)


def add_distributed_options(parser: argparse.ArgumentParser) -> None:
    """``--distributed`` and the options that tell a process where the others are."""
    parser.add_argument(
        "--distributed",
        action="store_true",
        help="one process of a run over many processes or hosts: run the same "
        "command in each, which first calls jax.distributed.initialize(); "
        "under SLURM, Open MPI, Kubernetes or Cloud TPU it finds the "
        "processes itself, elsewhere give the three options below (CPU "
        "collectives: gloo, JAX's default; see docs/scaling.md)",
    )
    parser.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="with --distributed: the address of process 0, where it serves "
        "the coordinator on a free PORT (the same on every process; "
        "default: $JAX_COORDINATOR_ADDRESS or the cluster's)",
    )
    parser.add_argument(
        "--num-processes",
        type=_options.positive_int,
        metavar="N",
        help="with --distributed: how many processes take part (the same on every process)",
    )
    parser.add_argument(
        "--process-id",
        type=_options.int_at_least(0),
        metavar="I",
        help="with --distributed: this process's id, 0 to N-1 (process 0 "
        "prints and writes the run's files)",
    )


def _initialize_distributed(argv: list[str]) -> None:
    """With ``--distributed`` in `argv`, ``jax.distributed.initialize()``, options checked first.

    JAX joins the processes only before its backend starts, and building the parsers starts
    it (gymnax computes at import), so :func:`prepare` calls this first. A bad option is a
    one-line usage error; the train parser reads the same options again, to no effect.
    """
    parser = _options.Parser(prog="pgjax train", add_help=False)
    add_distributed_options(parser)
    args, _ = parser.parse_known_args(argv)
    if not args.distributed:
        if (args.coordinator, args.num_processes, args.process_id) != (None, None, None):
            parser.error("--coordinator, --num-processes and --process-id need --distributed")
        return
    if "-h" in argv or "--help" in argv:  # the train parser prints the help and exits
        return
    _check_distributed_options(parser, args)
    from pgjax import _xla

    if _xla.backend_started():
        parser.error(
            "--distributed: JAX's backend has already started in this process; run "
            "pgjax train --distributed in a fresh process"
        )
    try:
        _join_processes(args)
    except ValueError as error:  # a setting neither given nor found in the environment
        parser.error(
            f"--distributed: {error} Outside SLURM, Open MPI, Kubernetes and Cloud "
            "TPU give --coordinator, --num-processes and --process-id"
        )


def _check_distributed_options(parser: _options.Parser, args: argparse.Namespace) -> None:
    if args.coordinator is not None:
        host, _, port = args.coordinator.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 2**16:
            parser.error(
                f"--coordinator {args.coordinator}: expected HOST:PORT with a port from 1 to 65535"
            )
    if None not in (args.num_processes, args.process_id) and args.process_id >= args.num_processes:
        parser.error(
            f"--process-id {args.process_id}: expected less than --num-processes "
            f"{args.num_processes}"
        )


def _join_processes(args: argparse.Namespace) -> None:
    """``jax.distributed.initialize``, saying what it waits for; Ctrl-C ends the wait.

    The call blocks inside JAX's C++ client until every process has joined, where no
    Python signal handler runs, so it runs in a thread of its own and this one waits
    for it, interruptibly. What it waits for is said once it has waited a second (a
    setting it lacks fails at once, in one line of its own). Interrupted, the process
    leaves at once (``os._exit``): the blocked client cannot be stopped, and would hold
    the interpreter's exit.
    """
    import jax

    where = args.coordinator or "the coordinator the cluster names"
    processes = f"{args.num_processes} processes" if args.num_processes else "the run's processes"
    me = "" if args.process_id is None else f" as process {args.process_id}"
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="pgjax-join")
    try:
        joined = pool.submit(
            jax.distributed.initialize, args.coordinator, args.num_processes, args.process_id
        )
        try:
            joined.result(timeout=1.0)  # its errors raised here
        except concurrent.futures.TimeoutError:
            print(
                f"pgjax train: joining {processes} at {where}{me}; waiting until all have "
                "started (Ctrl-C stops)",
                file=sys.stderr,
                flush=True,
            )
            joined.result()
    except KeyboardInterrupt as stop:
        print(
            f"pgjax train: {_signals.name(stop)} while waiting for {processes} at {where}",
            file=sys.stderr,
            flush=True,
        )
        os._exit(_signals.exit_status(stop))
    finally:
        pool.shutdown(wait=False)


def prepare(argv: list[str]) -> None:
    """For ``pgjax train``, before JAX's backend starts: one XLA:CPU device per core, or
    the ``--devices N`` asked for (emulated CPU devices where the CPU has fewer), and
    JAX's persistent compilation cache unless ``--no-compile-cache``.

    The devices stay as they are with ``--devices 1``, where the user set a CPU device
    count themselves, or where JAX's backend has already
    started (``pgjax.cli.main`` called from a Python process that used JAX). A malformed
    ``--devices`` is left to the parser to report.
    """
    from pgjax import _xla

    if not argv or argv[0] != "train":
        return
    _initialize_distributed(argv[1:])
    if "--no-compile-cache" not in argv:
        _xla.use_compile_cache()
    if _xla.user_cpu_devices() or _xla.backend_started():
        return
    value = "all"
    for index, word in enumerate(argv):
        if word == "--devices" and index + 1 < len(argv):
            value = argv[index + 1]
        elif word.startswith("--devices="):
            value = word.partition("=")[2]
    if value == "all":
        _xla.use_cpu_cores()
    elif value.isdigit() and int(value) > 1:
        _xla.use_cpu_cores(int(value))


class Request(NamedTuple):
    """What ``pgjax train`` was asked, parsed and checked before anything is written or
    compiled: the run (algorithm, environment, config, seeds), its output policy, its
    checkpoints and the devices it asks for."""

    algo: str
    algorithm: Algorithm
    env_name: str
    env: environment.Environment
    env_params: environment.EnvParams
    config: Part
    trainer: Trainer
    seeds: tuple[int, ...]
    out: pathlib.Path | None  # --out DIR: where the run's files go
    overwrite: bool  # --overwrite: replace the run already in DIR
    checkpoint_every: int | None  # --checkpoint-every K, updates between checkpoints
    keep: int | None  # --keep-checkpoints; None keeps all of them
    devices: int | None  # --devices N; None: every device
    env_shards: int | None  # --env-shards K
    quiet: bool

    @property
    def spec(self) -> RunSpec:
        from pgjax.runs import store

        return store.RunSpec(self.algo, self.env_name, self.config, self.seeds)

    @property
    def folder(self) -> pathlib.Path:
        """--out DIR, for the steps that run only with one."""
        assert self.out is not None
        return self.out

    @property
    def checkpoints(self) -> pathlib.Path | None:
        from pgjax.runs import store

        return self.folder / store.CHECKPOINTS if self.checkpoint_every else None

    @property
    def writes(self) -> bool:
        """Whether this process writes the run's files (process 0 of a run with --out)."""
        import jax

        return self.out is not None and jax.process_index() == 0


class Finished(NamedTuple):
    """A trained run as process 0 reports and writes it."""

    request: Request
    mesh: Mesh
    result: TrainResult
    params: Any  # every seed's policy parameters (None without --out)
    metrics: dict[str, np.ndarray]  # name -> [seeds, updates]
    summary: list[dict]  # one row per seed
    steps_total: np.ndarray  # [updates]: the --steps budget spent after each update
    transitions_total: np.ndarray  # [seeds, updates]: env transitions that happened


def run(parser: _options.Parser, args: argparse.Namespace) -> int:
    """``pgjax train``: the request checked, the mesh built, the output prepared, the run
    trained, then reported and written."""
    request = _request(parser, args)
    if args.sweep:
        from pgjax.cli import sweep

        return sweep.run(
            parser, args, request.algorithm, request.config, request.env, request.env_params
        )
    mesh = _mesh(parser, request)
    if request.writes:
        _prepare_out(parser, request)
    result = _train(parser, request, mesh)
    finished = _gather(request, mesh, result)
    if finished is None:  # not process 0: one host reports and writes for all
        return 0
    _print_summary(finished.summary, "transitions" in finished.metrics)
    if request.writes:
        _write(parser, finished)
    return 0


def _request(parser: _options.Parser, args: argparse.Namespace) -> Request:
    """Every option of `args` checked, the config and the trainer built: usage errors."""
    from pgjax.runs import registry

    try:
        algorithm = registry.get(args.algo)
    except ValueError as error:
        parser.error(f"ALGO {error}")
    config = _options.config(parser, algorithm.config_class, args.overrides, args.steps)
    if args.checkpoint_every and args.out is None:
        parser.error("--checkpoint-every needs --out DIR (checkpoints go to DIR/checkpoints)")
    keep = _keep(parser, args)
    if args.keep_checkpoints != "2" and not args.checkpoint_every:
        parser.error("--keep-checkpoints needs --checkpoint-every K")
    if args.seed + args.seeds - 1 > INT32_MAX:
        parser.error(
            f"--seed {args.seed}: the seeds {args.seed} to {args.seed + args.seeds - 1} "
            f"must be at most {INT32_MAX:,} (the seeds are an int32 array)"
        )
    env, env_params = _environment(parser, args.env)
    try:
        registry.check_acts_in(args.algo, env, env_params, args.env)
        trainer = algorithm.make_train(config, env, env_params)
    except ValueError as error:
        parser.error(str(error))
    _check_counts(parser, args, trainer)
    seeds = tuple(range(args.seed, args.seed + args.seeds))
    return Request(
        args.algo, algorithm, args.env, env, env_params, config, trainer, seeds, args.out,
        args.overwrite, args.checkpoint_every, keep, args.devices, args.env_shards, args.quiet,
    )  # fmt: skip


INT32_MAX = 2**31 - 1
# Runs of more updates are traced up front: a count made from the updates reaches int32
# there if it is 1024 times them (PPO's optimiser steps are update_epochs ×
# num_minibatches times them, 16 by default); fewer are caught while training.
TRACED_FROM = INT32_MAX // 1024


def _check_counts(parser: _options.Parser, args: argparse.Namespace, trainer: Trainer) -> None:
    """A usage error where the run counts beyond the int32 the training program counts
    in: its updates, or a count made from them (the optimiser's steps: updates × epochs
    × minibatches). Those are found by tracing one update, which takes a second or two,
    so only for runs of more than :data:`TRACED_FROM` updates (long runs)."""
    import jax

    option = "--steps" if args.steps is not None else "total_timesteps"
    steps = _count(trainer.num_updates * trainer.steps_per_update)
    if trainer.num_updates > INT32_MAX:
        parser.error(
            f"{option} {steps}: {_count(trainer.num_updates)} updates of "
            f"{trainer.steps_per_update:,} steps, more than the {INT32_MAX:,} the training "
            "program counts (an int32)"
        )
    if trainer.num_updates > TRACED_FROM:
        try:
            state = jax.eval_shape(trainer.init, jax.random.key(0))
            jax.eval_shape(lambda s: trainer.run(s, 1), state)
        except OverflowError as error:
            parser.error(f"{option} {steps}: {_int32_overflow(error)}")


def _int32_overflow(error: OverflowError) -> str:
    return f"a count of the training program goes beyond an int32 ({error})"


def _count(number: int) -> str:
    return f"{number:,}" if number < 10**15 else f"{number:.3g}"


def _keep(parser, args) -> int | None:
    if args.keep_checkpoints == "all":
        return None
    try:
        keep = _options.positive_int(args.keep_checkpoints)
    except argparse.ArgumentTypeError:
        parser.error(
            f"--keep-checkpoints {args.keep_checkpoints}: expected a positive int or 'all'"
        )
    return keep


def _environment(parser, name: str):
    """``pgjax.envs.make(name)``; an unknown name is a usage error, an environment that
    cannot be made here (its data cannot be downloaded) a fault: one line each."""
    import pgjax

    try:
        return pgjax.envs.make(name)
    except pgjax.envs.EnvUnavailableError as error:
        parser.fault(str(error))
    except (ValueError, TypeError) as error:
        parser.error(f"ENV {error}" if str(error).startswith("unknown") else str(error))


def _mesh_options(request: Request) -> str:
    """The options that chose the mesh, as an error names them."""
    given = [
        f"{option} {value}"
        for option, value in (("--devices", request.devices), ("--env-shards", request.env_shards))
        if value is not None
    ]
    return " ".join(given) or "--devices all (the default)"


def _mesh(parser: _options.Parser, request: Request) -> Mesh:
    """The device mesh of ``--devices`` / ``--env-shards``; a usage error if it cannot be."""
    import jax

    from pgjax.runs import sharding

    devices = jax.devices()
    if request.devices is None and request.env_shards is None:  # the default: seeds only
        # on many processes every one must hold devices of the mesh: all of them, or a
        # usage error when the seeds do not divide over them
        used = (
            len(devices) if jax.process_count() > 1 else math.gcd(len(request.seeds), len(devices))
        )
        mesh = sharding.make_mesh(len(request.seeds), env_shards=1, devices=devices[:used])
    else:
        wanted = len(devices) if request.devices is None else request.devices
        if wanted > len(devices):
            hint = (
                " (on CPU, emulate devices by starting with "
                f"XLA_FLAGS=--xla_force_host_platform_device_count={wanted})"
                if jax.default_backend() == "cpu"
                else ""
            )
            parser.error(
                f"--devices {wanted}: only {len(devices)} "
                f"{jax.default_backend()} device(s) available{hint}"
            )
        try:
            mesh = sharding.make_mesh(
                len(request.seeds), env_shards=request.env_shards, devices=devices[:wanted]
            )
        except ValueError as error:
            parser.error(f"--env-shards {request.env_shards}: {error}")
    seed_devices = mesh.shape[sharding.SEED_AXIS]
    if len(request.seeds) % seed_devices:
        parser.error(
            f"{_mesh_options(request)}: the {len(request.seeds)} seeds (--seeds) must be "
            f"divisible by the mesh's {seed_devices} '{sharding.SEED_AXIS}' devices (its "
            f"{mesh.shape[sharding.ENV_AXIS]} '{sharding.ENV_AXIS}' devices split each "
            "seed's environments)"
        )
    return mesh


def _prepare_out(parser: _options.Parser, request: Request) -> None:
    """--out DIR made and writable, and what is already in it settled: ``--overwrite``
    clears it; otherwise a different run there, or this run's checkpoints that this
    command would not resume from or cannot continue, are usage errors."""
    from pgjax.runs import store

    out = request.folder
    _options.output_dir(parser, "--out", out)
    _options.hold_output_dir(parser, "--out", out)
    try:
        existing = store.read_spec(out)
    except store.RunError as error:
        if not request.overwrite:
            parser.error(f"--out {out}: {error}; use --overwrite to replace it")
        existing = None
    if request.overwrite:
        shutil.rmtree(out / store.CHECKPOINTS, ignore_errors=True)
        return
    if existing is not None and not existing.same_run(request.spec):
        parser.error(
            f"--out {out} holds another run ({existing.algo} on {existing.env}, seeds "
            f"{list(existing.seeds)}, other settings); use another folder, or --overwrite "
            "to replace it"
        )
    saved = store.checkpoints(out)
    if existing is None or not saved:
        return
    _check_resumable(parser, request, existing, newest=saved[-1][0])


def _check_resumable(parser, request: Request, existing: RunSpec, newest: int) -> None:
    """This run's checkpoints are in --out: a usage error unless this command resumes
    from them (--checkpoint-every) and can continue the run saved there."""
    from pgjax.runs import registry

    if not request.checkpoint_every:
        # training afresh would leave the folder's checkpoints behind the run it then holds
        parser.error(
            f"--out {request.out} holds this run's checkpoints (the newest after update "
            f"{newest}); give --checkpoint-every K to resume from them, or --overwrite to "
            "train afresh"
        )
    before, now = existing.config.total_timesteps, request.spec.config.total_timesteps
    why = registry.depends_on_total(request.config)
    if before != now and why:
        parser.error(
            f"--steps {now}: the run in --out {request.out} was started with --steps "
            f"{before}, and {why}, so it cannot be extended; use another folder, or "
            "--overwrite to replace it"
        )


class _StopOnSignals:
    """Ctrl-C or SIGTERM: with checkpoints, stop after the chunk (saved); again, or
    without checkpoints, at once (:func:`_signals.raise_stop`)."""

    def __init__(self, checkpointing: bool):
        self.checkpointing, self.signum = checkpointing, None
        self._handling = _signals.handled_by(self._handle)

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def __enter__(self):
        self._handling.__enter__()
        return self

    def __exit__(self, *exc_info):
        self._handling.__exit__(*exc_info)

    def _handle(self, signum, frame):
        if self.checkpointing and not self.requested:
            self.signum = signum
            what = "interrupt" if signum == signal.SIGINT else "terminate"
            print(
                f"{what}: stopping once the current chunk is saved (Ctrl-C again to stop at once)",
                file=sys.stderr,
                flush=True,
            )
            return
        _signals.raise_stop(signum, frame)


def _train(parser: _options.Parser, request: Request, mesh: Mesh) -> TrainResult:
    """The run trained, ``run.json`` saying "running" meanwhile. A stop by signal, a
    fault, or a usage error found only now (a checkpoint of another run, an env batch
    the mesh cannot split) ends it in one line; after a usage error ``run.json`` is as
    it was before this command."""
    from pgjax.runs import checkpoint, sharding

    before = _run_file(request)
    try:
        with _StopOnSignals(request.checkpoints is not None) as stop:
            return _train_resumable(request, mesh, stop)
    except (checkpoint.CheckpointError, sharding.ShardingError, OverflowError) as error:
        _restore_run_file(request, before)
        parser.error(_refusal(request, error))
    except checkpoint.TrainingInterrupted as stopped:
        _stopped(parser, request, stop.signum or signal.SIGINT, stopped)
    except KeyboardInterrupt as interrupt:
        _stopped(parser, request, _signals.signum_of(interrupt), None)
    except OSError as error:
        parser.fault(
            f"cannot write {error.filename or 'a file'}: {error.strerror}; "
            + (
                "the run resumes from its newest checkpoint when rerun"
                if request.checkpoints
                else "nothing of the run was saved"
            )
        )


def _train_resumable(request: Request, mesh: Mesh, stop: _StopOnSignals) -> TrainResult:
    import jax
    import jax.numpy as jnp

    from pgjax.runs import checkpoint, progress, registry, sharding, store

    trainer = request.trainer
    if request.quiet:
        on_chunk, chunk = None, request.checkpoint_every or trainer.num_updates
    else:
        every = progress.chunk_length(trainer.num_updates)
        on_chunk = progress.chunk_reporter(every, trainer.num_updates, trainer.steps_per_update)
        chunk = request.checkpoint_every or every
    extendable = registry.depends_on_total(request.config) is None
    identity = request.spec.as_dict()
    if extendable:
        identity["config"].pop("total_timesteps")
    if request.writes:
        store.write_status(request.folder, request.spec, "running")
    return checkpoint.train_resumable(
        trainer,
        jax.vmap(jax.random.key)(jnp.asarray(request.seeds)),
        request.checkpoints,
        chunk,
        seed_axis=sharding.SEED_AXIS,
        mesh=mesh,
        keep=request.keep,
        extendable=extendable,
        run_info=identity,
        stop_requested=lambda: stop.requested,
        log=lambda message: print(message, file=sys.stderr, flush=True),
        on_chunk=on_chunk,
    )


def _run_file(request: Request) -> bytes | None:
    """``DIR/run.json`` as it is before this command writes it (None: there is none)."""
    from pgjax.runs import store

    if not request.writes:
        return None
    path = request.folder / store.RUN_FILE
    return path.read_bytes() if path.is_file() else None


def _restore_run_file(request: Request, before: bytes | None) -> None:
    from pgjax import output
    from pgjax.runs import store

    if not request.writes:
        return
    path = request.folder / store.RUN_FILE
    if before is None:
        path.unlink(missing_ok=True)
    else:
        output.write_bytes(path, before)


def _refusal(request: Request, error: Exception) -> str:
    """The one line of a usage error that training met."""
    from pgjax.runs import sharding

    if isinstance(error, sharding.ShardingError):
        return f"{_mesh_options(request)}: {error}"
    if isinstance(error, OverflowError):
        return f"--steps {request.spec.config.total_timesteps}: {_int32_overflow(error)}"
    return str(error)


def _stopped(
    parser: _options.Parser,
    request: Request,
    signum: int,
    stopped: TrainingInterrupted | None,
) -> NoReturn:
    """Ctrl-C or SIGTERM ended the run: status "interrupted", one line, exit 128 + signal.
    Further signals are ignored while this is said and written."""
    from pgjax.runs import checkpoint, store

    with _signals.ignored():
        what = _signals.describe(signum)
        if stopped is not None:
            line = (
                f"{what} at update {stopped.step} of {stopped.num_updates}, saved to "
                f"{stopped.path}; run the same command to resume"
            )
        else:
            newest = checkpoint.latest(request.checkpoints) if request.checkpoints else None
            line = what + (
                f"; the newest checkpoint is {newest}; run the same command to resume"
                if newest
                else "; nothing was saved (--checkpoint-every K makes a run resumable)"
            )
        if request.writes:
            details = {} if stopped is None else {"updates_done": stopped.step}
            store.write_status(request.folder, request.spec, "interrupted", **details)
        parser.exit(128 + signum, f"pgjax train: {line}\n")


def _gather(request: Request, mesh: Mesh, result: TrainResult) -> Finished | None:
    """The run's metrics and policies on process 0 with its totals and summary; None on
    the other processes (which take part in the collectives first)."""
    import jax

    from pgjax.runs import sharding

    trainer = request.trainer
    metrics = {name: np.asarray(values) for name, values in sharding.gather(result.metrics).items()}
    assert trainer.policy is not None  # every registered algorithm's trainer has one
    # a collective over the mesh, so every process takes part before all but one leave
    params = (
        sharding.gather(jax.jit(jax.vmap(trainer.policy.params_of))(result.state))
        if request.out is not None
        else None
    )
    if jax.process_index() != 0:
        return None
    steps_total = trainer.steps_per_update * np.arange(1, trainer.num_updates + 1)
    transitions = metrics.get("transitions")
    transitions_total = (
        np.cumsum(transitions, axis=1)
        if transitions is not None
        else np.broadcast_to(steps_total, (len(request.seeds), trainer.num_updates))
    )
    summary = _summary(
        request.seeds, metrics, int(steps_total[-1]), transitions_total[:, -1], result.wall_time_s
    )
    return Finished(request, mesh, result, params, metrics, summary, steps_total, transitions_total)


def _write(parser: _options.Parser, finished: Finished) -> None:
    """The run's files (policy, metrics, learning curve, status "finished"); a fault that
    stops them is one line."""
    request = finished.request
    try:
        _write_files(finished)
    except OSError as error:
        parser.fault(
            f"cannot write {error.filename or 'to ' + str(request.out)}: {error.strerror}"
            + (
                "; rerun the same command to write it from the last checkpoint"
                if request.checkpoints
                else ""
            )
        )
    print(f"wrote {request.out}/: policy.msgpack, metrics.json, metrics.csv, learning_curve.png")


def _write_files(finished: Finished) -> None:
    from pgjax import output
    from pgjax.runs import store

    request, spec, trainer = finished.request, finished.request.spec, finished.request.trainer
    out = request.folder
    store.save_policy(out / store.POLICY_FILE, spec, finished.params, step=trainer.num_updates)
    run_info = {
        **spec.as_dict(),
        "mesh": dict(finished.mesh.shape),
        "num_updates": trainer.num_updates,
        "steps_per_update": trainer.steps_per_update,
        "steps_counts": request.algorithm.steps,
        "wall_time_s": finished.result.wall_time_s,
        "summary": finished.summary,
    }
    totals = {"steps_total": finished.steps_total, "transitions_total": finished.transitions_total}
    output.write_json(
        out / "metrics.json",
        {
            **run_info,
            **totals,
            "metrics": {
                name: values.astype(np.float64) for name, values in finished.metrics.items()
            },
        },
    )
    output.write_metrics_csv(out / "metrics.csv", spec.seeds, totals, finished.metrics)
    _plot(finished)
    store.write_status(out, spec, "finished", wall_time_s=finished.result.wall_time_s)


def _plot(finished: Finished) -> None:
    """``learning_curve.png``: the episode return over the --steps spent, every seed."""
    from pgjax import output
    from pgjax.runs import registry

    request = finished.request
    population = request.algorithm.kind == registry.POPULATION
    label = request.algo.upper() + (f", seed {request.seeds[0]}" if len(request.seeds) == 1 else "")
    output.plot_curves(
        request.folder / "learning_curve.png",
        {label: (finished.steps_total, finished.metrics["episode_return"])},
        title=f"{request.algo.upper()} on {request.env_name}",
        xlabel="environment steps per seed (the --steps budget)",
        ylabel="policy's episode return" if population else "episode return",
        markers=population,
    )


def _summary(seeds, metrics, steps: int, transitions, wall_time: float) -> list[dict]:
    from pgjax.runs.sweep import final_and_best

    rows = []
    for index, seed in enumerate(seeds):
        final, best = final_and_best(metrics["episode_return"][index], metrics["episodes"][index])
        rows.append(
            {
                "seed": seed,
                "final_return": final,
                "best_return": best,
                "steps": steps,
                "transitions": int(transitions[index]),
                "wall_time_s": wall_time,
            }
        )
    return rows


def _print_summary(rows: list[dict], masked: bool) -> None:
    header = (
        f"{'seed':>6}  {'final return':>12}  {'best return':>11}  {'steps':>11}  "
        f"{'transitions':>11}  {'wall time':>9}"
    )
    print(header)
    print("-" * len(header))
    for row in rows:
        print(
            f"{row['seed']:>6}  {row['final_return']:>12.2f}  {row['best_return']:>11.2f}  "
            f"{row['steps']:>11,}  {row['transitions']:>11,}  {row['wall_time_s']:>8.1f}s"
        )
    finals = np.array([row["final_return"] for row in rows])
    if len(rows) > 1 and not np.isnan(finals).all():
        print(
            f"{'mean':>6}  {np.nanmean(finals):>12.2f}  ± {np.nanstd(finals):.2f} (std over seeds)"
        )
    print(
        "final return: mean over the episodes of the last 10% of updates; "
        "steps: the --steps budget spent"
        + (
            "; transitions: the env steps that really happened (the rest were simulated and masked)"
            if masked
            else ""
        )
        + "; wall time: the whole run over every invocation, compilation included"
    )
