"""The ``pgjax`` command: train algorithms over many seeds, compare gradient estimators.

    pgjax train ppo CartPole-v1 --seeds 8 --out runs/ppo
    pgjax train a2c CartPole-v1 --steps 200000 --set learning_rate=1e-3 --set hidden=32,32
    pgjax variance ShortCorridor --episodes 10,100,1000 --json v.json --plot v.png

All seeds train at once under ``jax.jit(jax.vmap(trainer))``, over ``--devices`` devices
(:mod:`pgjax.algos.sharding`: seeds and environments laid out over a device mesh, one
host or many with ``--distributed``); progress is reported from inside the compiled
loop (:mod:`pgjax.algos.progress`) unless ``--quiet``; with ``--checkpoint-every`` the
run is saved and resumed by :mod:`pgjax.algos.checkpoint`.
This module only parses options and writes files; training lives in :mod:`pgjax.algos`.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib
import json
import math
import pathlib
import sys
import time
import types
import typing
import warnings

import jax
import jax.numpy as jnp
import numpy as np

import pgjax
from pgjax.algos import (
    a2c,
    a3c,
    actor_critic,
    cem,
    checkpoint,
    es,
    networks,
    offpolicy_ac,
    ppo,
    progress,
    reinforce,
    sharding,
    trpo,
)

# name -> (config dataclass, make_train(config, env, env_params) -> Trainer)
ALGORITHMS = {
    "ppo": (ppo.PPOConfig, ppo.make_train),
    "a2c": (a2c.A2CConfig, a2c.make_train),
    "a3c": (a3c.A3CConfig, a3c.make_train),
    "trpo": (trpo.TRPOConfig, trpo.make_train),
    "reinforce": (reinforce.ReinforceConfig, reinforce.make_train),
    "actor_critic": (actor_critic.ActorCriticVariantConfig, actor_critic.make_train),
    "offpolicy_ac": (offpolicy_ac.OffPolicyACConfig, offpolicy_ac.make_train),
    "es": (es.ESConfig, es.make_train),
    "cem": (cem.CEMConfig, cem.make_train),
}
SEED_AXIS = sharding.SEED_AXIS
PROGRESS_REPORTS = 10  # per run, about
FINAL_FRACTION = 0.1  # of the updates, for the summary's final return

_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")

OUTPUTS = """\
files written to --out DIR:
  metrics.json        the run (algorithm, environment, config, seeds, wall time), the
                      summary, and every metric as [seed][update] lists (NaN as null)
  metrics.csv         long format: one row per (seed, update) with columns seed, update,
                      env_steps and one per metric; empty where a value is NaN (no
                      episode completed in that update)
  learning_curve.png  episode return vs env steps: mean over seeds, min-max band
  checkpoints/        with --checkpoint-every K: the newest checkpoint; rerunning the
                      same command resumes from it
"""


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line, ``pgjax train: error: ...``, exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _int(text: str) -> int:
    """An int from ``100000``, ``100_000`` or ``1e5``; ValueError for ``2.5`` or ``two``."""
    try:
        return int(text)
    except ValueError:
        value = float(text)
        if not value.is_integer():
            raise
        return int(value)


def _device_count(text: str) -> int | None:
    """A positive int, or None for ``all``."""
    return None if text == "all" else _positive_int(text)


def _positive_int(text: str) -> int:
    try:
        value = _int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive int, got {text!r}")
    return value


def _parsers() -> tuple[_Parser, dict[str, argparse.ArgumentParser]]:
    """The ``pgjax`` parser and its sub-commands' parsers, by name."""
    parser = _Parser(prog="pgjax", description="Policy-gradient training with pgjax.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    train = commands.add_parser(
        "train", help="train an algorithm on an environment over many seeds",
        description="Train ALGO on ENV, all seeds at once under jit(vmap): progress on "
                    "stderr while it runs, then a summary table per seed.",
        epilog=OUTPUTS, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    train.add_argument("algo", metavar="ALGO", choices=sorted(ALGORITHMS),
                       help=f"the algorithm: {', '.join(sorted(ALGORITHMS))}")
    train.add_argument("env", metavar="ENV",
                       help="an environment name for pgjax.envs.make: one of pgjax's "
                            "(ShortCorridor, AliasedGridworld, …) or gymnax's "
                            "(CartPole-v1, …)")
    train.add_argument("--seeds", type=_positive_int, default=1, metavar="N",
                       help="number of seeds trained together (default 1)")
    train.add_argument("--seed", type=int, default=0, metavar="S",
                       help="the first seed; the seeds are S, S+1, …, S+N-1 (default 0)")
    train.add_argument("--steps", type=_positive_int, metavar="STEPS",
                       help="total environment steps per seed (the config's total_timesteps)")
    train.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                       dest="overrides",
                       help="override a config field, parsed by its type (repeatable); "
                            "bools take true/false, tuples comma-separated values "
                            "(hidden=64,64), optional fields none")
    train.add_argument("--out", type=pathlib.Path, metavar="DIR",
                       help="write metrics.json, metrics.csv and learning_curve.png here")
    train.add_argument("--checkpoint-every", type=_positive_int, metavar="K",
                       help="save a checkpoint to DIR/checkpoints every K updates and "
                            "resume from it when rerun (needs --out)")
    train.add_argument("--devices", type=_device_count, default=1, metavar="N",
                       help="train over N devices (an int, or 'all'; default 1): the seeds "
                            "and then the environments are split across them (CPU: emulate "
                            "N devices with XLA_FLAGS=--xla_force_host_platform_device_count=N)")
    train.add_argument("--env-shards", type=_positive_int, metavar="K",
                       help="of the devices, K split each seed's environments (or ES/CEM "
                            "population) and average gradients; the rest split the seeds "
                            "(default: as many devices as divide --seeds go to seeds)")
    train.add_argument("--distributed", action="store_true",
                       help="first call jax.distributed.initialize() (many hosts: run the "
                            "same command on every host; see docs/scaling.md)")
    train.add_argument("--quiet", action="store_true",
                       help="no progress reports (by default about every 10%% of the "
                            "updates, on stderr)")
    variance = _add_variance_parser(commands)
    bench = commands.add_parser(
        "bench", help="run one of the benchmark scripts of benchmarks/",
        description="Run benchmarks/NAME.py with the given options (each prints a table and "
                    "writes JSON and a plot; `pgjax bench NAME --help` for its options). "
                    "Needs the source checkout: pip install -e . from a clone of pgjax.",
        epilog="benchmarks: " + ", ".join(BENCHMARKS),
    )
    bench.add_argument("name", metavar="NAME", choices=BENCHMARKS,
                       help=f"the benchmark: {', '.join(BENCHMARKS)}")
    bench.add_argument("options", nargs=argparse.REMAINDER,
                       help="passed to the benchmark (e.g. --quick)")
    return parser, {"train": train, "variance": variance, "bench": bench}


BENCHMARKS = ("estimators", "throughput", "scaling", "devices", "floor", "learning",
              "reinforce", "population", "variance")


def _bench(parser, args) -> int:
    directory = pathlib.Path(pgjax.__file__).resolve().parents[1] / "benchmarks"
    if not (directory / f"{args.name}.py").is_file():
        parser.error(f"no {directory / (args.name + '.py')}: pgjax bench runs the scripts of a "
                     "source checkout (git clone, then pip install -e .)")
    sys.path.insert(0, str(directory))  # the scripts import their shared helpers
    module = importlib.import_module(args.name)
    module.main(args.options)
    return 0


TABULAR_DEFAULT = ("episode_return", "reward_to_go", "reward_to_go_gamma_t", "mean_baseline",
                   "optimal_baseline", "true_v_baseline", "learned_v_baseline", "n_step(4)",
                   "gae(0)", "gae(0.9)", "qac_true_q")


def _sizes(text: str) -> list[int]:
    try:
        sizes = [_int(item) for item in text.split(",") if item.strip()]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"expected positive ints, comma-separated, got {text!r}")
    return sizes


def _add_variance_parser(commands) -> argparse.ArgumentParser:
    from pgjax.variance import sampled, tabular

    variance = commands.add_parser(
        "variance", help="compare the bias and variance of gradient estimators",
        description="Compare policy-gradient estimators at one policy: bias against a "
                    "reference gradient (exact on pgjax's tabular worlds, a very-large-"
                    "sample mean elsewhere), covariance trace, SNR and cosine similarity, "
                    "each with a standard error, over sample sizes.",
        epilog="estimators on tabular worlds: " + ", ".join(tabular.names())
               + "\nestimators elsewhere: " + ", ".join(sampled.names()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    variance.add_argument("env", metavar="ENV",
                          help="ShortCorridor, AliasedGridworld, RockPaperScissors, OneStepMDP "
                               "(exact reference) or a gymnax name such as CartPole-v1")
    variance.add_argument("--theta", choices=("0", "random"), default="0",
                          help="the policy: 0 (zero parameters of the linear softmax policy "
                               "on tabular worlds: the uniform policy) or random (normal, "
                               "σ 0.5, from --seed; on gymnax envs flax's initialisation of "
                               "a 64-64 actor-critic) (default 0)")
    variance.add_argument("--checkpoint", type=pathlib.Path, metavar="DIR",
                          help="gymnax: the policy of seed 0 of a finished `pgjax train ... "
                               "--out DIR --checkpoint-every K` run (ppo, a2c, a3c, trpo, "
                               "reinforce, actor_critic), its network included; instead of "
                               "--theta")
    variance.add_argument("--estimators", type=lambda t: [x.strip() for x in t.split(";")
                                                          if x.strip()],
                          metavar="A;B;…", help="which estimators, ';'-separated (default: "
                          "ten on tabular worlds, all elsewhere)")
    variance.add_argument("--episodes", type=_sizes, metavar="N[,N…]",
                          help="tabular: episodes per estimate, several for a curve "
                               "(default 10,100,1000)")
    variance.add_argument("--samples", type=_sizes, metavar="N[,N…]",
                          help="gymnax: state-action samples per estimate (default "
                               "1024,8192,65536)")
    variance.add_argument("--repeats", type=_positive_int, metavar="R",
                          help="independent estimates per estimator and size (default 1000 "
                               "tabular, 64 elsewhere)")
    variance.add_argument("--reference-samples", type=_positive_int, default=1_048_576,
                          metavar="N", help="gymnax: samples in the large-sample reference "
                                            "(default 1,048,576)")
    variance.add_argument("--max-steps", type=_positive_int, default=128, metavar="T",
                          help="tabular: episode length cap (default 128)")
    variance.add_argument("--seed", type=int, default=0, metavar="S")
    variance.add_argument("--quiet", action="store_true",
                          help="no progress lines (by default one per estimator and size, "
                               "on stderr)")
    variance.add_argument("--json", type=pathlib.Path, metavar="PATH",
                          help="write every figure of the table, per estimator, as JSON")
    variance.add_argument("--plot", type=pathlib.Path, metavar="PATH",
                          help="write a PNG: variance per estimator, cosine vs sample size")
    variance.add_argument("--out", type=pathlib.Path, metavar="DIR",
                          help="write both, as DIR/variance.json and DIR/variance.png (as "
                               "train writes its files under --out)")
    return variance


CHECKPOINTED_POLICIES = ("ppo", "a2c", "a3c", "trpo", "reinforce", "actor_critic")


def _checkpointed_policy(parser, directory: pathlib.Path, env_name: str):
    """``(model, params, config)`` of seed 0 of a finished checkpointed ``pgjax train`` run."""
    try:
        run = json.loads((directory / "metrics.json").read_text())
    except (OSError, ValueError):
        parser.error(f"--checkpoint {directory}: no metrics.json of a finished pgjax train run")
    if run["algo"] not in CHECKPOINTED_POLICIES:
        parser.error(f"--checkpoint: a {run['algo']} run has no actor-critic policy; use one "
                     f"of {', '.join(CHECKPOINTED_POLICIES)}")
    if run["env"] != env_name:
        parser.error(f"--checkpoint: the run trained on {run['env']}, not {env_name}")
    config_class, make_train = ALGORITHMS[run["algo"]]
    config = config_class(**{name: tuple(value) if isinstance(value, list) else value
                             for name, value in run["config"].items()})
    env, env_params = pgjax.envs.make(env_name)
    path = checkpoint.latest(directory / "checkpoints")
    if path is None:
        parser.error(f"--checkpoint: no checkpoint in {directory / 'checkpoints'}")
    keys = jax.vmap(jax.random.key)(jnp.asarray(run["seeds"]))
    like = jax.eval_shape(jax.vmap(make_train(config, env, env_params).init), keys)
    state = checkpoint.restore(path, like).state
    params = jax.tree.map(lambda leaf: leaf[0], state.params)
    return networks.for_env(env, env_params, config), params, config


def _variance(parser, args) -> None:
    from pgjax import variance
    from pgjax.variance import report, sampled, tabular

    key = jax.random.key(args.seed)
    try:
        tabular_env = hasattr(pgjax.envs.make(args.env)[0], "tabular")
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    start = time.perf_counter()
    if tabular_env:
        if args.samples or args.checkpoint:
            parser.error("--samples and --checkpoint are for gymnax environments; on "
                         "tabular worlds use --episodes and --theta")
        problem = tabular.tabular_problem(args.env, max_steps=args.max_steps)
        theta = (jnp.zeros(problem.num_parameters) if args.theta == "0" else
                 0.5 * jax.random.normal(key, (problem.num_parameters,)))
        try:
            chosen = tabular.estimators(problem, args.estimators or TABULAR_DEFAULT)
        except ValueError as error:
            parser.error(str(error))
        sizes, repeats = args.episodes or [10, 100, 1000], args.repeats or 1000
        reference, reference_kind = tabular.exact_gradient(problem, theta), "exact ∇J₁"
    else:
        if args.episodes:
            parser.error("--episodes is for pgjax's tabular worlds; use --samples here")
        problem = sampled.sampled_problem(args.env)
        if args.checkpoint is not None:
            model, theta, config = _checkpointed_policy(parser, args.checkpoint, args.env)
            problem = problem._replace(model=model, gamma=config.gamma)
        else:
            theta = (sampled.init_params(problem, key) if args.theta == "random" else
                     jax.tree.map(jnp.zeros_like, sampled.init_params(problem, key)))
        try:
            chosen = sampled.estimators(problem, args.estimators)
        except ValueError as error:
            parser.error(str(error))
        sizes, repeats = args.samples or [1024, 8192, 65536], args.repeats or 64
        bad = [n for n in [*sizes, args.reference_samples] if n % problem.num_envs]
        if bad:
            parser.error(f"--samples and --reference-samples must be multiples of "
                         f"{problem.num_envs} (the parallel envs), got {bad}")
        family = chosen["sampled"]
        first = family.names[0]
        per_repeat = min(args.reference_samples, 65536)
        reference, _ = variance.large_sample_reference(
            lambda k, p, n: family.estimate(k, p, n)[first], theta, num_samples=per_repeat,
            repeats=max(1, args.reference_samples // per_repeat), key=jax.random.fold_in(key, 1))
        reference_kind = f"mean of {args.reference_samples:,} samples of {first}"
    steps = iter(range(1, len(chosen) * len(sizes) + 1))

    def report_progress(name, n):
        print(f"{name} at n = {n:,}: done ({next(steps)}/{len(chosen) * len(sizes)}, "
              f"{time.perf_counter() - start:.1f} s)", file=sys.stderr, flush=True)

    results = variance.compare(chosen, theta, num_samples=sizes, repeats=repeats,
                               key=jax.random.fold_in(key, 2), reference=reference,
                               on_progress=None if args.quiet else report_progress)
    wall = time.perf_counter() - start
    point = f"checkpoint {args.checkpoint}" if args.checkpoint else f"θ = {args.theta}"
    print(f"{args.env}, {point}, reference: {reference_kind}; {repeats} repeats "
          f"per estimator and size, {wall:.1f} s")
    print(report.table(results))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        args.json = args.json or args.out / "variance.json"
        args.plot = args.plot or args.out / "variance.png"
    if args.json is not None:
        args.json.write_text(report.to_json(
            results, env=args.env, theta=point, reference=reference_kind,
            reference_gradient=np.asarray(jax.flatten_util.ravel_pytree(reference)[0]).tolist(),
            repeats=repeats, wall_time_s=wall))
        print(f"wrote {args.json}")
    if args.plot is not None:
        report.plot(results, args.plot,
                    title=f"{args.env}: gradient estimators at {point} ({reference_kind})")
        print(f"wrote {args.plot}")


def _parse_value(annotation, text: str):
    """`text` as a value of the type `annotation`; ValueError when it is not one."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.lower() in ("none", "null"):
            return None
        for option in args:
            if option is not type(None):
                try:
                    return _parse_value(option, text)
                except ValueError:
                    continue
        raise ValueError
    if origin is tuple:
        items = [item.strip() for item in text.split(",") if item.strip()]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_parse_value(args[0], item) for item in items)
        if len(items) != len(args):
            raise ValueError
        return tuple(_parse_value(arg, item) for arg, item in zip(args, items, strict=True))
    if annotation is bool:
        if text.lower() in _TRUE + _FALSE:
            return text.lower() in _TRUE
        raise ValueError
    if annotation is int:
        return _int(text)
    if annotation in (float, str):
        return annotation(text)
    raise ValueError


def _type_name(annotation) -> str:
    return annotation.__name__ if isinstance(annotation, type) else str(annotation)


def _config(parser, config_class, overrides: list[str], steps: int | None):
    """The config with `--set` overrides and `--steps` applied; usage errors otherwise."""
    hints = typing.get_type_hints(config_class)
    fields = [field.name for field in dataclasses.fields(config_class)]
    valid = ", ".join(f"{name} ({_type_name(hints[name])})" for name in fields)
    values = {}
    for override in overrides:
        name, equals, text = override.partition("=")
        name = name.strip()
        if not equals or name not in hints:
            parser.error(f"--set {override!r}: no {config_class.__name__} field "
                         f"{name!r}; valid fields are {valid}")
        try:
            values[name] = _parse_value(hints[name], text.strip())
        except ValueError:
            parser.error(f"--set {override!r}: {name} must be of type "
                         f"{_type_name(hints[name])}")
    if steps is not None:
        if "total_timesteps" in values:
            parser.error("give the number of steps once: --steps or --set total_timesteps")
        values["total_timesteps"] = steps
    try:
        return config_class(**values)
    except ValueError as error:
        parser.error(str(error))


def _final_and_best(returns: np.ndarray, episodes: np.ndarray) -> tuple[float, float]:
    """Mean return over the episodes of the last 10% of updates, and the best update's."""
    window = max(1, math.ceil(FINAL_FRACTION * len(returns)))
    counts = episodes[-window:]
    total = np.sum(np.where(counts > 0, returns[-window:] * counts, 0.0))
    final = float(total / counts.sum()) if counts.sum() > 0 else math.nan
    best = float(np.max(returns[episodes > 0])) if (episodes > 0).any() else math.nan
    return final, best


def _summary(seeds, metrics, env_steps: int, wall_time: float) -> list[dict]:
    rows = []
    for index, seed in enumerate(seeds):
        final, best = _final_and_best(metrics["episode_return"][index],
                                      metrics["episodes"][index])
        rows.append({"seed": seed, "final_return": final, "best_return": best,
                     "env_steps": env_steps, "wall_time_s": wall_time})
    return rows


def _print_summary(rows: list[dict]) -> None:
    header = f"{'seed':>6}  {'final return':>12}  {'best return':>11}  {'env steps':>11}  " \
             f"{'wall time':>9}"
    print(header)
    print("-" * len(header))
    for row in rows:
        print(f"{row['seed']:>6}  {row['final_return']:>12.2f}  {row['best_return']:>11.2f}  "
              f"{row['env_steps']:>11,}  {row['wall_time_s']:>8.1f}s")
    if len(rows) > 1:
        finals = np.array([row["final_return"] for row in rows])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # no seed finished an episode
            print(f"{'mean':>6}  {np.nanmean(finals):>12.2f}  ± {np.nanstd(finals):.2f} (std "
                  "over seeds)")
    print(f"final return: mean over the episodes of the last {FINAL_FRACTION:.0%} of updates; "
          f"wall time: the whole run, compilation included (all seeds train together)")


def _nan_as_none(value):
    """`value` with every NaN float, at any depth of lists and dicts, replaced by None."""
    if isinstance(value, dict):
        return {key: _nan_as_none(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_nan_as_none(item) for item in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def _write_json(path, run: dict, metrics: dict) -> None:
    as_lists = {name: values.astype(np.float64).tolist() for name, values in metrics.items()}
    contents = _nan_as_none({**run, "metrics": as_lists})
    path.write_text(json.dumps(contents, indent=1, allow_nan=False))


def _write_csv(path, seeds, env_steps: np.ndarray, metrics: dict) -> None:
    names = sorted(metrics)
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["seed", "update", "env_steps", *names])
        for index, seed in enumerate(seeds):
            for update, steps in enumerate(env_steps):
                values = (metrics[name][index, update] for name in names)
                writer.writerow([seed, update + 1, int(steps),
                                 *("" if np.isnan(value) else str(value) for value in values)])


def _plot(path, title: str, env_steps: np.ndarray, returns: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN updates: a gap
        mean = np.nanmean(returns, axis=0)
        low, high = np.nanmin(returns, axis=0), np.nanmax(returns, axis=0)
    figure, axes = plt.subplots(figsize=(7, 4))
    axes.fill_between(env_steps, low, high, alpha=0.25, label="min–max over seeds")
    axes.plot(env_steps, mean, label=f"mean over {returns.shape[0]} seeds")
    axes.set(xlabel="environment steps (per seed)", ylabel="episode return", title=title)
    axes.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def _mesh(parser, args):
    """The device mesh of ``--devices`` / ``--env-shards``; a usage error if it cannot be."""
    devices = jax.devices()
    wanted = len(devices) if args.devices is None else args.devices
    if wanted > len(devices):
        hint = (" (on CPU, emulate devices by starting with "
                f"XLA_FLAGS=--xla_force_host_platform_device_count={wanted})"
                if jax.default_backend() == "cpu" else "")
        parser.error(f"--devices {wanted}: only {len(devices)} "
                     f"{jax.default_backend()} device(s) available{hint}")
    try:
        mesh = sharding.make_mesh(args.seeds, env_shards=args.env_shards,
                                  devices=devices[:wanted])
    except ValueError as error:
        parser.error(f"--env-shards {args.env_shards}: {error}")
    return mesh


def _train(parser, args) -> None:
    if args.distributed:
        jax.distributed.initialize()
    config_class, make_train = ALGORITHMS[args.algo]
    config = _config(parser, config_class, args.overrides, args.steps)
    if args.checkpoint_every and args.out is None:
        parser.error("--checkpoint-every needs --out DIR (checkpoints go to DIR/checkpoints)")
    try:
        env, env_params = pgjax.envs.make(args.env)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    mesh = _mesh(parser, args)
    trainer = make_train(config, env, env_params)
    if not args.quiet:
        every = max(1, math.ceil(trainer.num_updates / PROGRESS_REPORTS))
        trainer = progress.with_progress(trainer, every, seed_axis=SEED_AXIS)
    seeds = list(range(args.seed, args.seed + args.seeds))
    keys = jax.vmap(jax.random.key)(jnp.asarray(seeds))

    start = time.perf_counter()
    try:
        if args.checkpoint_every:
            run_info = {"algo": args.algo, "env": args.env, "config": config,
                        "progress": not args.quiet}
            _, metrics = checkpoint.train_with_checkpoints(
                trainer, keys, args.out / "checkpoints", args.checkpoint_every,
                seed_axis=SEED_AXIS, run_info=run_info, mesh=mesh)
        else:
            _, metrics = sharding.train(trainer, keys, mesh=mesh)
    except checkpoint.CheckpointMismatchError as error:
        parser.error(str(error))
    except sharding.ShardingError as error:  # seeds or envs that do not divide over the mesh
        parser.error(f"the device mesh {dict(mesh.shape)}: {error}")
    metrics = {name: np.asarray(values) for name, values in sharding.gather(metrics).items()}
    jax.effects_barrier()  # the last progress report before the summary
    wall_time = time.perf_counter() - start
    if jax.process_index() != 0:  # one host reports and writes for all
        return

    env_steps = trainer.steps_per_update * np.arange(1, trainer.num_updates + 1)
    rows = _summary(seeds, metrics, int(env_steps[-1]), wall_time)
    _print_summary(rows)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        run = {"algo": args.algo, "env": args.env, "config": dataclasses.asdict(config),
               "seeds": seeds, "mesh": dict(mesh.shape), "num_updates": trainer.num_updates,
               "steps_per_update": trainer.steps_per_update, "wall_time_s": wall_time,
               "summary": rows}
        _write_json(args.out / "metrics.json", run, metrics)
        _write_csv(args.out / "metrics.csv", seeds, env_steps, metrics)
        _plot(args.out / "learning_curve.png",
              f"{args.algo.upper()} on {args.env}", env_steps, metrics["episode_return"])
        print(f"wrote {args.out}/metrics.json, metrics.csv, learning_curve.png")


def main(argv: list[str] | None = None) -> int:
    """Runs the ``pgjax`` command line on `argv` (default ``sys.argv[1:]``)."""
    parser, commands = _parsers()
    args = parser.parse_args(argv)
    run = {"train": _train, "variance": _variance, "bench": _bench}[args.command]
    return run(commands[args.command], args) or 0  # errors name the sub-command
