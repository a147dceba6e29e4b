"""``pgjax train ALGO ENV``: every seed at once, checked before it starts, never lost.

Every option and output is checked before anything compiles. Training goes through
:func:`pgjax.runs.checkpoint.train_resumable` whether or not it checkpoints, so a run
gives bitwise the same result with and without ``--checkpoint-every``, and however
often it was interrupted and resumed. Every run leaves its final policy in
``DIR/policy.msgpack`` (:mod:`pgjax.runs.store`).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import shutil
import signal
import sys
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from pgjax.cli import _options

if TYPE_CHECKING:
    from pgjax.runs.registry import Algorithm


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
    from pgjax.runs import registry

    steps_help = "".join(f"  {name:<13} {algorithms[name].steps}\n" for name in sorted(algorithms))
    train = commands.add_parser(
        "train",
        help="train an algorithm on an environment over many seeds",
        description="Train ALGO on ENV, all seeds at once under jit(vmap): progress on "
        "stderr while it runs, then a summary table per seed. Ctrl-C stops "
        "it (with --checkpoint-every: after saving; run the same command to "
        "resume).",
        epilog=OUTPUTS + steps_help,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    train.add_argument(
        "algo", metavar="ALGO", help=f"the algorithm: {', '.join(registry.names())} (`pgjax algos`)"
    )
    train.add_argument(
        "env",
        metavar="ENV",
        help="an environment: one of pgjax's (ShortCorridor, …) or gymnax's "
        "(CartPole-v1, …); `pgjax envs` lists them",
    )
    train.add_argument(
        "--seeds",
        type=_options.positive_int,
        default=1,
        metavar="N",
        help="number of seeds trained together (default 1)",
    )
    train.add_argument(
        "--seed",
        type=_options.int_at_least(0),
        default=0,
        metavar="S",
        help="the first seed; the seeds are S, S+1, …, S+N-1 (default 0)",
    )
    train.add_argument(
        "--steps",
        type=_options.positive_int,
        metavar="STEPS",
        help="the config's total_timesteps per seed; what it counts depends "
        "on the algorithm (see below)",
    )
    train.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        dest="overrides",
        help="override a config field, parsed by its type (repeatable); "
        "bools take true/false, tuples comma-separated values "
        "(hidden=64,64), optional fields none",
    )
    train.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="FIELD=V1,V2,…",
        help="train every combination of these values (repeatable; tuple "
        "fields: FIELD=64,64/32,32) × the seeds. Fields that only enter "
        "the arithmetic (learning rate, clip, loss weights, gamma, lambda, "
        "sigma, …) are one compiled program over the grid; each "
        "combination of shape-changing ones (widths, num_envs, …) is a "
        "program of its own. Prints configs ranked by final return; "
        "--out DIR gets sweep.json, sweep.csv, learning_curves.png",
    )
    train.add_argument(
        "--out",
        type=pathlib.Path,
        metavar="DIR",
        help="write the run's files here (created if missing; see below)",
    )
    train.add_argument(
        "--overwrite", action="store_true", help="replace a different run already in --out DIR"
    )
    train.add_argument(
        "--checkpoint-every",
        type=_options.positive_int,
        metavar="K",
        help="save a checkpoint to DIR/checkpoints every K updates and "
        "resume from it when rerun (needs --out)",
    )
    train.add_argument(
        "--keep-checkpoints",
        default="2",
        metavar="K|all",
        help="how many checkpoints to keep, newest first, or all of them "
        "(a series to study along training; default 2)",
    )
    train.add_argument(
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
    train.add_argument(
        "--env-shards",
        type=_options.positive_int,
        metavar="K",
        help="of the devices, K split each seed's environments (or ES/CEM "
        "population) and average gradients; the rest split the seeds "
        "(default: as many devices as divide --seeds go to seeds)",
    )
    add_distributed_options(train)
    train.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not keep compiled programs in JAX's persistent cache (by "
        "default in $XDG_CACHE_HOME/pgjax/jax or ~/.cache/pgjax/jax, "
        "or $JAX_COMPILATION_CACHE_DIR if set), so a rerun of the same "
        "program compiles again",
    )
    train.add_argument(
        "--quiet",
        action="store_true",
        help="no progress reports (by default about every 10%% of the updates, on stderr)",
    )
    return train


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
    import jax

    from pgjax import _xla

    if _xla.backend_started():
        parser.error(
            "--distributed: JAX's backend has already started in this process; run "
            "pgjax train --distributed in a fresh process"
        )
    try:
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except ValueError as error:  # a setting neither given nor found in the environment
        parser.error(
            f"--distributed: {error} Outside SLURM, Open MPI, Kubernetes and Cloud "
            "TPU give --coordinator, --num-processes and --process-id"
        )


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


def _mesh(parser, args):
    """The device mesh of ``--devices`` / ``--env-shards``; a usage error if it cannot be."""
    import jax

    from pgjax.runs import sharding

    devices = jax.devices()
    if args.devices is None and args.env_shards is None:  # the default: seeds only
        # on many processes every one must hold devices of the mesh: all of them, or a
        # usage error when the seeds do not divide over them
        used = len(devices) if jax.process_count() > 1 else math.gcd(args.seeds, len(devices))
        return sharding.make_mesh(args.seeds, env_shards=1, devices=devices[:used])
    wanted = len(devices) if args.devices is None else args.devices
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
        return sharding.make_mesh(args.seeds, env_shards=args.env_shards, devices=devices[:wanted])
    except ValueError as error:
        parser.error(f"--env-shards {args.env_shards}: {error}")


def _environment(parser, name: str):
    import pgjax

    try:
        return pgjax.envs.make(name)
    except (ValueError, TypeError) as error:
        parser.error(f"ENV {error}" if str(error).startswith("unknown") else str(error))


def _prepare_out(parser, args, spec) -> None:
    """--out DIR made and writable; refuses a different run already there."""
    from pgjax.runs import registry, store

    _options.output_dir(parser, "--out", args.out)
    try:
        existing = store.read_spec(args.out)
    except store.RunError as error:
        existing = None
        if not args.overwrite:
            parser.error(f"--out {args.out}: {error}; use --overwrite to replace it")
    if existing is not None and not existing.same_run(spec):
        if not args.overwrite:
            parser.error(
                f"--out {args.out} holds another run ({existing.algo} on "
                f"{existing.env}, seeds {list(existing.seeds)}, other settings); "
                "use another folder, or --overwrite to replace it"
            )
    if args.overwrite and existing is not None and not existing.same_run(spec):
        shutil.rmtree(args.out / store.CHECKPOINTS, ignore_errors=True)
        return
    if existing is not None and store.checkpoints(args.out):
        before, now = existing.config.total_timesteps, spec.config.total_timesteps
        why = registry.depends_on_total(spec.config)
        if before != now and why:
            parser.error(
                f"--steps {now}: the run in --out {args.out} was started with "
                f"--steps {before}, and {why}, so it cannot be extended; use another "
                "folder"
            )


class _StopOnInterrupt:
    """SIGINT: with checkpoints, stop after the chunk (saved); again, or without, at once."""

    def __init__(self, checkpointing: bool):
        self.checkpointing, self.requested, self._previous = checkpointing, False, None

    def __enter__(self):
        self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *_):
        signal.signal(signal.SIGINT, self._previous)

    def _handle(self, signum, frame):
        if self.checkpointing and not self.requested:
            self.requested = True
            print(
                "interrupt: stopping once the current chunk is saved (Ctrl-C again to "
                "stop at once)",
                file=sys.stderr,
                flush=True,
            )
            return
        raise KeyboardInterrupt


def run(parser: _options.Parser, args: argparse.Namespace) -> int:
    import jax
    import jax.numpy as jnp

    from pgjax.runs import checkpoint, progress, registry, sharding, store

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
    env, env_params = _environment(parser, args.env)
    try:
        registry.check_acts_in(args.algo, env, env_params, args.env)
        trainer = algorithm.make_train(config, env, env_params)
    except ValueError as error:
        parser.error(str(error))
    if args.sweep:
        from pgjax.cli import sweep

        return sweep.run(parser, args, algorithm, config, env, env_params)
    mesh = _mesh(parser, args)
    seeds = list(range(args.seed, args.seed + args.seeds))
    spec = store.RunSpec(args.algo, args.env, config, tuple(seeds))
    writes = args.out is not None and jax.process_index() == 0
    if writes:
        _prepare_out(parser, args, spec)

    every = progress.chunk_length(trainer.num_updates)
    on_chunk = (
        None
        if args.quiet
        else progress.chunk_reporter(every, trainer.num_updates, trainer.steps_per_update)
    )
    chunk = args.checkpoint_every or (trainer.num_updates if args.quiet else every)
    keys = jax.vmap(jax.random.key)(jnp.asarray(seeds))
    extendable = registry.depends_on_total(config) is None
    identity = spec.as_dict()
    if extendable:
        identity["config"].pop("total_timesteps")
    checkpoints = args.out / store.CHECKPOINTS if args.checkpoint_every else None

    def log(message):
        print(message, file=sys.stderr, flush=True)

    try:
        if writes:
            store.write_status(args.out, spec, "running")
        with _StopOnInterrupt(checkpoints is not None) as interrupt:
            result = checkpoint.train_resumable(
                trainer,
                keys,
                checkpoints,
                chunk,
                seed_axis=sharding.SEED_AXIS,
                mesh=mesh,
                keep=keep,
                extendable=extendable,
                run_info=identity,
                stop_requested=lambda: interrupt.requested,
                log=log,
                on_chunk=on_chunk,
            )
    except checkpoint.CheckpointError as error:
        parser.error(str(error))
    except sharding.ShardingError as error:  # seeds or envs that do not divide over the mesh
        parser.error(f"the device mesh {dict(mesh.shape)}: {error}")
    except checkpoint.TrainingInterrupted as stop:
        if writes:
            store.write_status(args.out, spec, "interrupted", updates_done=stop.step)
        print(
            f"pgjax train: interrupted at update {stop.step} of {stop.num_updates}, saved to "
            f"{stop.path}; run the same command to resume",
            file=sys.stderr,
        )
        return 130
    except KeyboardInterrupt:
        newest = checkpoint.latest(checkpoints) if checkpoints else None
        where = (
            f"the newest checkpoint is {newest}; run the same command to resume"
            if newest
            else "nothing was saved (--checkpoint-every K makes a run resumable)"
        )
        if writes:
            store.write_status(args.out, spec, "interrupted")
        print(f"pgjax train: interrupted; {where}", file=sys.stderr)
        return 130
    except OSError as error:
        parser.fault(
            f"cannot write {error.filename or 'a file'}: {error.strerror}; "
            + (
                "the run resumes from its newest checkpoint when rerun"
                if checkpoints
                else "nothing of the run was saved"
            )
        )

    metrics = {name: np.asarray(values) for name, values in sharding.gather(result.metrics).items()}
    assert trainer.policy is not None  # every registered algorithm's trainer has one
    # a collective over the mesh, so every process takes part before all but one leave
    params = (
        sharding.gather(jax.jit(jax.vmap(trainer.policy.params_of))(result.state))
        if args.out is not None
        else None
    )
    if jax.process_index() != 0:  # one host reports and writes for all
        return 0
    steps_total = trainer.steps_per_update * np.arange(1, trainer.num_updates + 1)
    transitions = metrics.get("transitions")
    transitions_total = (
        np.cumsum(transitions, axis=1)
        if transitions is not None
        else np.broadcast_to(steps_total, (len(seeds), trainer.num_updates))
    )
    rows = _summary(
        seeds, metrics, int(steps_total[-1]), transitions_total[:, -1], result.wall_time_s
    )
    _print_summary(rows, transitions is not None)
    if not writes:
        return 0
    try:
        _write(
            args, spec, trainer, result, mesh, params, metrics, rows, steps_total, transitions_total
        )
    except OSError as error:
        parser.fault(
            f"cannot write {error.filename or 'to ' + str(args.out)}: "
            f"{error.strerror}"
            + (
                "; rerun the same command to write it from the last checkpoint"
                if checkpoints
                else ""
            )
        )
    return 0


def _write(
    args, spec, trainer, result, mesh, params, metrics, rows, steps_total, transitions_total
):

    from pgjax import output
    from pgjax.runs import registry, store

    store.save_policy(args.out / store.POLICY_FILE, spec, params, step=trainer.num_updates)
    run_info = {
        **spec.as_dict(),
        "mesh": dict(mesh.shape),
        "num_updates": trainer.num_updates,
        "steps_per_update": trainer.steps_per_update,
        "steps_counts": registry.get(spec.algo).steps,
        "wall_time_s": result.wall_time_s,
        "summary": rows,
    }
    output.write_json(
        args.out / "metrics.json",
        {
            **run_info,
            "steps_total": steps_total,
            "transitions_total": transitions_total,
            "metrics": {name: values.astype(np.float64) for name, values in metrics.items()},
        },
    )
    output.write_metrics_csv(
        args.out / "metrics.csv",
        spec.seeds,
        {"steps_total": steps_total, "transitions_total": transitions_total},
        metrics,
    )
    population = spec.algo in ("es", "cem")
    label = spec.algo.upper()
    if len(spec.seeds) == 1:
        label += f", seed {spec.seeds[0]}"
    output.plot_curves(
        args.out / "learning_curve.png",
        {label: (steps_total, metrics["episode_return"])},
        title=f"{spec.algo.upper()} on {spec.env}",
        xlabel="environment steps per seed (the --steps budget)",
        ylabel="policy's episode return" if population else "episode return",
        markers=population,
    )
    store.write_status(args.out, spec, "finished", wall_time_s=result.wall_time_s)
    print(f"wrote {args.out}/: policy.msgpack, metrics.json, metrics.csv, learning_curve.png")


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
