"""``pgjax train ALGO ENV --sweep FIELD=v1,v2,…``: a grid × seeds in as few programs as it takes.

The grid is trained by :func:`pgjax.runs.sweep.train`: the fields declared as leaves
(those that only enter the arithmetic) are one compiled program over the whole grid ×
seeds, laid over the devices; each combination of the static (shape-changing) fields is
a program of its own. The summary ranks the configs by final return, mean ± sd over
seeds. With ``--out DIR`` each config's final policy (every seed) is written to
``DIR/policies/point-K.msgpack``, K its ``point`` in the table and in sweep.json, so
``pgjax eval DIR/policies/point-K.msgpack`` evaluates it (the best is printed).
"""

from __future__ import annotations

import argparse
import sys
import typing
from typing import TYPE_CHECKING

import numpy as np

from pgjax.cli import _options

if TYPE_CHECKING:
    from gymnax.environments import environment

    from pgjax.algos.config import Part
    from pgjax.runs.registry import Algorithm

OUTPUTS = ("sweep.json", "sweep.csv", "learning_curves.png", "policies/")
POLICIES = "policies"


def policy_file(point: int) -> str:
    """Where, under --out, the final policy of grid point `point` is written."""
    return f"{POLICIES}/point-{point}.msgpack"


def parse(parser: _options.Parser, config_class: type, texts: list[str]) -> dict[str, list]:
    """``FIELD=v1,v2,…`` (tuple fields: ``FIELD=a,b/c,d``) -> field -> parsed values."""
    from pgjax.envs import did_you_mean

    hints = typing.get_type_hints(config_class)
    sweeps = {}
    for text in texts:
        name, equals, values = text.partition("=")
        name = name.strip()
        if not equals or not values.strip():
            parser.error(
                f"--sweep {text!r}: expected FIELD=v1,v2,…, e.g. --sweep learning_rate=1e-3,3e-4"
            )
        if name not in hints:
            parser.error(
                f"--sweep {text!r}: {config_class.__name__} has no field {name!r}"
                f"{did_you_mean(name, list(hints))}"
            )
        if name in sweeps:
            parser.error(f"--sweep {name}: given twice; list every value in one --sweep")
        tuple_field = typing.get_origin(hints[name]) is tuple
        try:
            sweeps[name] = [
                _options.parse_value(hints[name], value.strip())
                for value in values.split("/" if tuple_field else ",")
            ]
        except (ValueError, OverflowError):
            parser.error(
                f"--sweep {text!r}: every value of {name} must be of type "
                f"{_options.type_name(hints[name])}"
                + (" (tuples separated by /, e.g. 64,64/32,32)" if tuple_field else "")
            )
        parsed = sweeps[name]
        repeated = [value for i, value in enumerate(parsed) if value in parsed[:i]]
        if repeated:
            parser.error(
                f"--sweep {text!r}: {name}={_value_text(repeated[0])} is given "
                "twice; each value trains once"
            )
    return sweeps


def refuse_conflicts(parser: _options.Parser, args: argparse.Namespace, sweeps: dict) -> None:
    """A swept field also given by --set, or total_timesteps swept with --steps: one line."""
    for override in args.overrides:
        name = override.partition("=")[0].strip()
        if name in sweeps:
            parser.error(
                f"--sweep {name} and --set {override}: give {name} once (its values in "
                "--sweep, or one value with --set)"
            )
    if args.steps is not None and "total_timesteps" in sweeps:
        parser.error(
            f"--sweep total_timesteps and --steps {args.steps}: give the number of steps "
            "once (its values in --sweep, or one with --steps)"
        )


def run(
    parser: _options.Parser,
    args: argparse.Namespace,
    algorithm: Algorithm,
    config: Part,
    env: environment.Environment,
    env_params: environment.EnvParams,
) -> int:
    """Trains the sweep of ``args.sweep`` on top of `config`; prints and writes its results."""
    sweeps = _checked_sweeps(parser, args, config)
    if args.out is not None:
        _options.output_dir(parser, "--out", args.out)
        _options.hold_output_dir(parser, "--out", args.out)
    result = _train(parser, args, config, env, env_params, sweeps, _devices(parser, args))
    summary = result.summary()
    _print(result, summary)
    if args.out is not None:
        try:
            _write(args, result, summary)
        except OSError as error:
            parser.fault(
                f"cannot write {error.filename or 'to ' + str(args.out)}: {error.strerror}"
            )
    return 0


def _checked_sweeps(parser: _options.Parser, args: argparse.Namespace, config: Part) -> dict:
    """``--sweep``'s values by field, every grid point a valid config (a usage error else)."""
    import dataclasses

    from pgjax.runs import sweep

    sweeps = parse(parser, type(config), args.sweep)
    refuse_conflicts(parser, args, sweeps)
    for point in sweep.grid(sweeps):
        try:
            dataclasses.replace(config, **point)
        except ValueError as error:
            parser.error(f"--sweep {', '.join(f'{k}={v}' for k, v in point.items())}: {error}")
    return sweeps


def _train(parser, args, config, env, env_params, sweeps, devices):
    """The sweep trained (:func:`pgjax.runs.sweep.train`), progress on stderr."""
    from pgjax.runs import checkpoint, sweep

    def log(message):
        print(message, file=sys.stderr, flush=True)

    try:
        return sweep.train(
            args.algo,
            env,
            env_params,
            config,
            sweeps,
            list(range(args.seed, args.seed + args.seeds)),
            devices=devices,
            checkpoints=(args.out / "checkpoints") if args.checkpoint_every else None,
            every=args.checkpoint_every,
            progress=not args.quiet,
            log=log,
            run_info={"env": args.env},
        )
    except checkpoint.CheckpointError as error:
        parser.error(str(error))
    except OSError as error:
        parser.fault(f"cannot write {error.filename or 'a file'}: {error.strerror}")


def _devices(parser, args):
    import jax

    devices = jax.devices()
    if args.env_shards is not None:
        parser.error(
            "--env-shards: a sweep lays its configs × seeds over the devices, never "
            "the environments"
        )
    if args.devices is None:
        return devices
    if args.devices > len(devices):
        parser.error(
            f"--devices {args.devices}: only {len(devices)} "
            f"{jax.default_backend()} device(s) available"
        )
    return devices[: args.devices]


def _value_text(value: object) -> str:
    """A value as --sweep takes it (tuples comma-separated)."""
    return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)


def _label(values: dict) -> str:
    return ", ".join(f"{name}={value}" for name, value in values.items())


def _print(result, summary) -> None:
    width = max(len(_label(row["values"])) for row in summary)
    header = f"{'rank':>4}  {'config':<{width}}  {'final return':>12}  {'± sd':>8}  seeds"
    print(header)
    print("-" * len(header))
    for rank, row in enumerate(summary, 1):
        print(
            f"{rank:>4}  {_label(row['values']):<{width}}  {row['final_return_mean']:>12.2f}  "
            f"{row['final_return_std']:>8.2f}  {len(result.seeds)}"
        )
    print(
        f"final return: mean over the episodes of the last 10% of updates, then mean ± sd "
        f"over seeds; traced in one program: {', '.join(result.traced) or 'none'}; "
        f"{len(result.wall_time_s)} program(s), {sum(result.wall_time_s):.1f}s in all, "
        "compilation included"
    )


def _write(args, result, summary) -> None:
    """Every output of a sweep in ``--out`` (OUTPUTS), then the best policy's eval line."""
    policies = _save_policies(args, result)
    _write_json(args, result, summary, policies)
    _write_csv(args, result)
    _plot(args, result)
    print(f"wrote {args.out}/: {', '.join(OUTPUTS)}")
    best = summary[0]["point"]
    if policies[best]:
        print(f"the best config's policy: pgjax eval {args.out / policy_file(best)}")


def _save_policies(args, result) -> list[bool]:
    """Each config's final policy (``policies/point-K.msgpack``); whether each was saved."""
    from pgjax.runs import store

    (args.out / POLICIES).mkdir(exist_ok=True)
    return [
        params is not None
        and bool(
            store.save_policy(
                args.out / policy_file(index),
                store.RunSpec(result.algo, args.env, config, tuple(result.seeds)),
                params,
                step=len(steps),
            )
        )
        for index, (config, params, steps) in enumerate(
            zip(result.configs, result.policies, result.steps_total, strict=True)
        )
    ]


def _write_json(args, result, summary, policies: list[bool]) -> None:
    from pgjax import output
    from pgjax.runs import registry

    points = zip(
        result.points, result.configs, result.metrics, result.steps_total, policies, strict=True
    )
    output.write_json(
        args.out / "sweep.json",
        {
            "algo": result.algo,
            "env": args.env,
            "seeds": result.seeds,
            "sweep": {name: [point[name] for point in result.points] for name in result.fields},
            "traced": result.traced,
            "wall_time_s": result.wall_time_s,
            "summary": summary,
            "points": [
                {
                    "values": point,
                    "config": registry.config_as_dict(config),
                    "policy": policy_file(index) if saved else None,
                    "steps_total": steps,
                    "metrics": {
                        name: values.astype(np.float64) for name, values in metrics.items()
                    },
                }
                for index, (point, config, metrics, steps, saved) in enumerate(points)
            ],
        },
    )


def _write_csv(args, result) -> None:
    from pgjax import output

    text = []
    for index, (point, metrics, steps) in enumerate(
        zip(result.points, result.metrics, result.steps_total, strict=True)
    ):
        columns = {
            "point": np.full(len(steps), index),
            **{
                name: np.full(
                    len(steps), float(value) if isinstance(value, int | float) else np.nan
                )
                for name, value in point.items()
            },
            "steps_total": steps,
        }
        text.append(output.metrics_csv(result.seeds, columns, metrics, header=index == 0))
    output.write_text(args.out / "sweep.csv", "".join(text))


def _plot(args, result) -> None:
    from pgjax import output
    from pgjax.runs import registry

    output.plot_curves(
        args.out / "learning_curves.png",
        {
            _label(point): (steps, metrics["episode_return"])
            for point, metrics, steps in zip(
                result.points, result.metrics, result.steps_total, strict=True
            )
        },
        title=f"{result.algo.upper()} on {args.env}: sweep of {', '.join(result.fields)}",
        xlabel="environment steps per seed",
        ylabel="episode return",
        markers=registry.get(result.algo).kind == registry.POPULATION,
    )
