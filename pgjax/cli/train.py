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

import numpy as np

from pgjax.cli import _options

PROGRESS_REPORTS = 10  # per run, about
FINAL_FRACTION = 0.1  # of the updates, for the summary's final return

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


def add_parser(commands, algorithms) -> argparse.ArgumentParser:
    from pgjax.runs import registry

    steps_help = "".join(f"  {name:<13} {algorithms[name].steps}\n" for name in sorted(algorithms))
    train = commands.add_parser(
        "train", help="train an algorithm on an environment over many seeds",
        description="Train ALGO on ENV, all seeds at once under jit(vmap): progress on "
                    "stderr while it runs, then a summary table per seed. Ctrl-C stops "
                    "it (with --checkpoint-every: after saving; run the same command to "
                    "resume).",
        epilog=OUTPUTS + steps_help, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    train.add_argument("algo", metavar="ALGO",
                       help=f"the algorithm: {', '.join(registry.names())} (`pgjax algos`)")
    train.add_argument("env", metavar="ENV",
                       help="an environment: one of pgjax's (ShortCorridor, …) or gymnax's "
                            "(CartPole-v1, …); `pgjax envs` lists them")
    train.add_argument("--seeds", type=_options.positive_int, default=1, metavar="N",
                       help="number of seeds trained together (default 1)")
    train.add_argument("--seed", type=_options.int_at_least(0), default=0, metavar="S",
                       help="the first seed; the seeds are S, S+1, …, S+N-1 (default 0)")
    train.add_argument("--steps", type=_options.positive_int, metavar="STEPS",
                       help="the config's total_timesteps per seed; what it counts depends "
                            "on the algorithm (see below)")
    train.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                       dest="overrides",
                       help="override a config field, parsed by its type (repeatable); "
                            "bools take true/false, tuples comma-separated values "
                            "(hidden=64,64), optional fields none")
    train.add_argument("--out", type=pathlib.Path, metavar="DIR",
                       help="write the run's files here (created if missing; see below)")
    train.add_argument("--overwrite", action="store_true",
                       help="replace a different run already in --out DIR")
    train.add_argument("--checkpoint-every", type=_options.positive_int, metavar="K",
                       help="save a checkpoint to DIR/checkpoints every K updates and "
                            "resume from it when rerun (needs --out)")
    train.add_argument("--keep-checkpoints", default="2", metavar="K|all",
                       help="how many checkpoints to keep, newest first, or all of them "
                            "(a series to study along training; default 2)")
    train.add_argument("--devices", type=_device_count, default=1, metavar="N",
                       help="train over N devices (an int, or 'all'; default 1): the seeds "
                            "and then the environments are split across them (CPU: emulate "
                            "N devices with XLA_FLAGS=--xla_force_host_platform_device_count=N)")
    train.add_argument("--env-shards", type=_options.positive_int, metavar="K",
                       help="of the devices, K split each seed's environments (or ES/CEM "
                            "population) and average gradients; the rest split the seeds "
                            "(default: as many devices as divide --seeds go to seeds)")
    train.add_argument("--distributed", action="store_true",
                       help="first call jax.distributed.initialize() (many hosts: run the "
                            "same command on every host; see docs/scaling.md)")
    train.add_argument("--quiet", action="store_true",
                       help="no progress reports (by default about every 10%% of the "
                            "updates, on stderr)")
    return train


def _device_count(text: str) -> int | None:
    """A positive int, or None for ``all``."""
    return None if text == "all" else _options.positive_int(text)


def _keep(parser, args) -> int | None:
    if args.keep_checkpoints == "all":
        return None
    try:
        keep = _options.positive_int(args.keep_checkpoints)
    except argparse.ArgumentTypeError:
        parser.error(f"--keep-checkpoints {args.keep_checkpoints}: expected a positive int "
                     "or 'all'")
    return keep


def _mesh(parser, args):
    """The device mesh of ``--devices`` / ``--env-shards``; a usage error if it cannot be."""
    import jax

    from pgjax.runs import sharding

    devices = jax.devices()
    wanted = len(devices) if args.devices is None else args.devices
    if wanted > len(devices):
        hint = (" (on CPU, emulate devices by starting with "
                f"XLA_FLAGS=--xla_force_host_platform_device_count={wanted})"
                if jax.default_backend() == "cpu" else "")
        parser.error(f"--devices {wanted}: only {len(devices)} "
                     f"{jax.default_backend()} device(s) available{hint}")
    try:
        return sharding.make_mesh(args.seeds, env_shards=args.env_shards,
                                  devices=devices[:wanted])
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
            parser.error(f"--out {args.out} holds another run ({existing.algo} on "
                         f"{existing.env}, seeds {list(existing.seeds)}, other settings); "
                         "use another folder, or --overwrite to replace it")
    if args.overwrite and existing is not None and not existing.same_run(spec):
        shutil.rmtree(args.out / store.CHECKPOINTS, ignore_errors=True)
        return
    if existing is not None and store.checkpoints(args.out):
        before, now = existing.config.total_timesteps, spec.config.total_timesteps
        why = registry.depends_on_total(spec.config)
        if before != now and why:
            parser.error(f"--steps {now}: the run in --out {args.out} was started with "
                         f"--steps {before}, and {why}, so it cannot be extended; use another "
                         "folder")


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
            print("interrupt: stopping once the current chunk is saved (Ctrl-C again to "
                  "stop at once)", file=sys.stderr, flush=True)
            return
        raise KeyboardInterrupt


def run(parser, args) -> int:
    import jax
    import jax.numpy as jnp

    from pgjax.runs import checkpoint, progress, registry, sharding, store

    if args.distributed:
        jax.distributed.initialize()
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
    mesh = _mesh(parser, args)
    seeds = list(range(args.seed, args.seed + args.seeds))
    spec = store.RunSpec(args.algo, args.env, config, tuple(seeds))
    writes = args.out is not None and jax.process_index() == 0
    if writes:
        _prepare_out(parser, args, spec)

    every = max(1, math.ceil(trainer.num_updates / PROGRESS_REPORTS))
    report = (lambda _: None) if args.quiet else progress.print_progress
    trainer = progress.with_progress(trainer, every, report, seed_axis=sharding.SEED_AXIS)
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
                trainer, keys, checkpoints, args.checkpoint_every or trainer.num_updates,
                seed_axis=sharding.SEED_AXIS, mesh=mesh, keep=keep, extendable=extendable,
                run_info=identity, stop_requested=lambda: interrupt.requested, log=log)
            jax.effects_barrier()  # the last progress report before the summary
    except checkpoint.CheckpointError as error:
        parser.error(str(error))
    except sharding.ShardingError as error:  # seeds or envs that do not divide over the mesh
        parser.error(f"the device mesh {dict(mesh.shape)}: {error}")
    except checkpoint.TrainingInterrupted as stop:
        if writes:
            store.write_status(args.out, spec, "interrupted", updates_done=stop.step)
        print(f"pgjax train: interrupted at update {stop.step} of {stop.num_updates}, saved to "
              f"{stop.path}; run the same command to resume", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        newest = checkpoint.latest(checkpoints) if checkpoints else None
        where = (f"the newest checkpoint is {newest}; run the same command to resume"
                 if newest else "nothing was saved (--checkpoint-every K makes a run "
                                "resumable)")
        if writes:
            store.write_status(args.out, spec, "interrupted")
        print(f"pgjax train: interrupted; {where}", file=sys.stderr)
        return 130
    except OSError as error:
        parser.fault(f"cannot write {error.filename or 'a file'}: {error.strerror}; "
                     + ("the run resumes from its newest checkpoint when rerun"
                        if checkpoints else "nothing of the run was saved"))

    metrics = {name: np.asarray(values)
               for name, values in sharding.gather(result.metrics).items()}
    if jax.process_index() != 0:  # one host reports and writes for all
        return 0
    steps_total = trainer.steps_per_update * np.arange(1, trainer.num_updates + 1)
    transitions = metrics.get("transitions")
    transitions_total = (np.cumsum(transitions, axis=1) if transitions is not None
                         else np.broadcast_to(steps_total, (len(seeds), trainer.num_updates)))
    rows = _summary(seeds, metrics, int(steps_total[-1]), transitions_total[:, -1],
                    result.wall_time_s)
    _print_summary(rows, transitions is not None)
    if not writes:
        return 0
    try:
        _write(args, spec, trainer, result, mesh, metrics, rows, steps_total, transitions_total)
    except OSError as error:
        parser.fault(f"cannot write {error.filename or 'to ' + str(args.out)}: "
                     f"{error.strerror}" + ("; rerun the same command to write it from the "
                                            "last checkpoint" if checkpoints else ""))
    return 0


def _write(args, spec, trainer, result, mesh, metrics, rows, steps_total, transitions_total):
    import jax

    from pgjax import output
    from pgjax.runs import registry, sharding, store

    params = jax.jit(jax.vmap(trainer.policy.params_of))(result.state)
    store.save_policy(args.out / store.POLICY_FILE, spec, sharding.gather(params),
                     step=trainer.num_updates)
    run_info = {**spec.as_dict(), "mesh": dict(mesh.shape),
                "num_updates": trainer.num_updates, "steps_per_update": trainer.steps_per_update,
                "steps_counts": registry.get(spec.algo).steps,
                "wall_time_s": result.wall_time_s, "summary": rows}
    output.write_json(args.out / "metrics.json", {
        **run_info, "steps_total": steps_total, "transitions_total": transitions_total,
        "metrics": {name: values.astype(np.float64) for name, values in metrics.items()}})
    output.write_metrics_csv(args.out / "metrics.csv", spec.seeds,
                             {"steps_total": steps_total, "transitions_total": transitions_total},
                             metrics)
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
        markers=population)
    store.write_status(args.out, spec, "finished", wall_time_s=result.wall_time_s)
    print(f"wrote {args.out}/: policy.msgpack, metrics.json, metrics.csv, learning_curve.png")


def _final_and_best(returns: np.ndarray, episodes: np.ndarray) -> tuple[float, float]:
    """Mean return over the episodes of the last 10% of updates, and the best update's."""
    window = max(1, math.ceil(FINAL_FRACTION * len(returns)))
    counts = episodes[-window:]
    total = np.sum(np.where(counts > 0, returns[-window:] * counts, 0.0))
    final = float(total / counts.sum()) if counts.sum() > 0 else math.nan
    best = float(np.max(returns[episodes > 0])) if (episodes > 0).any() else math.nan
    return final, best


def _summary(seeds, metrics, steps: int, transitions, wall_time: float) -> list[dict]:
    rows = []
    for index, seed in enumerate(seeds):
        final, best = _final_and_best(metrics["episode_return"][index],
                                      metrics["episodes"][index])
        rows.append({"seed": seed, "final_return": final, "best_return": best,
                     "steps": steps, "transitions": int(transitions[index]),
                     "wall_time_s": wall_time})
    return rows


def _print_summary(rows: list[dict], masked: bool) -> None:
    header = (f"{'seed':>6}  {'final return':>12}  {'best return':>11}  {'steps':>11}  "
              f"{'transitions':>11}  {'wall time':>9}")
    print(header)
    print("-" * len(header))
    for row in rows:
        print(f"{row['seed']:>6}  {row['final_return']:>12.2f}  {row['best_return']:>11.2f}  "
              f"{row['steps']:>11,}  {row['transitions']:>11,}  {row['wall_time_s']:>8.1f}s")
    finals = np.array([row["final_return"] for row in rows])
    if len(rows) > 1 and not np.isnan(finals).all():
        print(f"{'mean':>6}  {np.nanmean(finals):>12.2f}  ± {np.nanstd(finals):.2f} (std "
              "over seeds)")
    print(f"final return: mean over the episodes of the last {FINAL_FRACTION:.0%} of updates; "
          "steps: the --steps budget spent" + ("; transitions: the env steps that really "
                                              "happened (the rest were simulated and masked)"
                                              if masked else "")
          + "; wall time: the whole run over every invocation, compilation included")
