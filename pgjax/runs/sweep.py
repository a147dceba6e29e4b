"""Hyperparameter sweeps: the grid × seeds of any loop, trained as one compiled program.

A sweep trains every combination of the values given for some config fields, each with
the same seeds (so configs are compared on common random numbers). Fields split in two:

- **traced** fields — floats whose value only enters the arithmetic (learning rate, clip
  ε, loss weights, γ, λ, gradient clip, ES σ, …): the whole grid of them is one
  program. Each row of the vmapped batch is one (config, seed) pair; the loop is built
  inside the program with that row's values as traced scalars (:func:`trainer`), and
  the rows are laid over the devices like seeds.
- **static** fields — everything else: ints, bools, strings, tuples, and floats the
  loop turns into Python values or shapes (CEM's elite fraction becomes a number of
  elites). These change the program, so each combination of their values is a program
  of its own, run one after the other. Which float is which is found by tracing: a
  float field is traced unless building and stepping the loop with it traced fails
  (:func:`traceable`).

Every grid point is first built as an ordinary config, so each value passes the field's
check; the traced copies skip the checks their concrete twins passed. ::

    result = sweep.train("ppo", env, env_params, PPOConfig(),
                         {"learning_rate": [1e-3, 3e-4, 1e-4]}, seeds=range(4))
    for row in result.summary():
        print(row["values"], row["final_return_mean"], row["final_return_std"])
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
import os
import time
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

from pgjax.algos.layout import SEED_AXIS
from pgjax.algos.trainer import Trainer
from pgjax.runs import checkpoint, registry, sharding
from pgjax.runs import progress as progress_module

if TYPE_CHECKING:
    from gymnax.environments import environment

    from pgjax.algos.config import Part

_C = TypeVar("_C")  # a config class

FINAL_FRACTION = 0.1  # of the updates: the window of the final return


def final_and_best(returns: np.ndarray, episodes: np.ndarray) -> tuple[float, float]:
    """The mean return over the episodes of the last 10% of updates (weighted by their
    episode counts), and the best update's mean return; NaN where no episode ended."""
    window = max(1, math.ceil(FINAL_FRACTION * len(returns)))
    counts = episodes[-window:]
    total = np.sum(np.where(counts > 0, returns[-window:] * counts, 0.0))
    final = float(total / counts.sum()) if counts.sum() > 0 else math.nan
    best = float(np.max(returns[episodes > 0])) if (episodes > 0).any() else math.nan
    return final, best


def grid(sweeps: Mapping[str, Sequence]) -> list[dict[str, Any]]:
    """Every combination of the `sweeps` values, the last field varying fastest."""
    names = list(sweeps)
    return [dict(zip(names, values, strict=True)) for values in itertools.product(*sweeps.values())]


def with_values(config: _C, values: dict[str, Any]) -> _C:
    """A copy of `config` with `values` set as they are (traced scalars included), without
    the checks: the concrete config of each grid point passed them."""
    copied = copy.copy(config)
    for name, value in values.items():
        object.__setattr__(copied, name, value)
    return copied


def _is_float_field(config_class: type, name: str) -> bool:
    hint = typing.get_type_hints(config_class)[name]
    options = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
    return float in options and all(option in (float, type(None)) for option in options)


def trainer(
    make_train: Callable,
    config: Part,
    env: environment.Environment,
    env_params: environment.EnvParams,
    table: dict[str, jax.Array],
    num_seeds: int,
) -> Trainer:
    """The trainer of a whole grid: vmapped row r trains with ``table[name][r // num_seeds]``.

    Must run vmapped with ``axis_name=SEED_AXIS`` (``checkpoint.train_resumable`` or
    ``sharding.train`` with that seed axis), over ``len(grid) × num_seeds`` keys; the row's
    config is `config` with the traced values of its grid point.
    """

    def built():
        point = jax.lax.axis_index(SEED_AXIS) // num_seeds
        return make_train(
            with_values(config, {name: column[point] for name, column in table.items()}),
            env,
            env_params,
        )

    reference = make_train(config, env, env_params)
    return Trainer(
        lambda key: built().init(key),
        lambda state: built().update(state),
        reference.num_updates,
        reference.steps_per_update,
        reference.policy,
    )


def traceable(
    make_train: Callable,
    config: Part,
    env: environment.Environment,
    env_params: environment.EnvParams,
    name: str,
    value: float,
) -> bool:
    """Whether the loop builds and takes an update with field `name` traced (at `value`).

    Any failure to trace counts as "no": such a field runs as separate programs, which
    gives the same numbers, and an error of the loop itself shows there, concretely.
    """

    def one_update(traced_value, key):
        built = make_train(with_values(config, {name: traced_value}), env, env_params)
        return built.update(built.init(key))

    try:
        jax.eval_shape(one_update, jnp.float32(value), jax.random.key(0))
    except Exception:  # tracer conversions, and whatever else refuses a tracer
        return False
    return True


class Program(NamedTuple):
    """One compiled program of a sweep: its static values and its traced grid."""

    static: dict[str, Any]
    points: list[dict[str, Any]]  # the traced values of each of its grid points


def plan(
    algo: str,
    config: Part,
    env: environment.Environment,
    env_params: environment.EnvParams,
    sweeps: Mapping[str, Sequence],
) -> tuple[list[str], list[Program]]:
    """``(traced_fields, programs)``: which swept fields are traced, and the programs."""
    make_train = registry.get(algo).make_train
    traced = [
        name
        for name in sweeps
        if _is_float_field(type(config), name)
        and all(value is not None for value in sweeps[name])
        and traceable(make_train, config, env, env_params, name, sweeps[name][0])
    ]
    static = [name for name in sweeps if name not in traced]
    programs = [
        Program(values, grid({name: sweeps[name] for name in traced}))
        for values in grid({name: sweeps[name] for name in static})
    ]
    return traced, programs


@dataclasses.dataclass
class Result:
    """A sweep's outcome: per grid point its values, config and metrics ``[seeds, updates]``."""

    algo: str
    fields: list[str]  # the swept fields, in the order given
    traced: list[str]
    seeds: list[int]
    points: list[dict[str, Any]]  # every grid point's values, all swept fields
    configs: list[Any]
    metrics: list[dict[str, np.ndarray]]
    steps_total: list[np.ndarray]  # per point [updates]: env steps per seed after each update
    wall_time_s: list[float]  # per program, compilation included

    def summary(self) -> list[dict[str, Any]]:
        """The grid points ranked by final return, mean over seeds (± sd over seeds)."""
        rows = []
        for index, (values, metrics) in enumerate(zip(self.points, self.metrics, strict=True)):
            finals = np.array(
                [
                    final_and_best(returns, episodes)[0]
                    for returns, episodes in zip(
                        metrics["episode_return"], metrics["episodes"], strict=True
                    )
                ]
            )
            seen = finals[~np.isnan(finals)]
            rows.append(
                {
                    "point": index,
                    "values": values,
                    "final_return_mean": float(np.mean(seen)) if seen.size else math.nan,
                    "final_return_std": float(np.std(seen)) if seen.size else math.nan,
                    "final_returns": finals.tolist(),
                }
            )
        return sorted(
            rows,
            key=lambda row: (
                math.isnan(row["final_return_mean"]),
                -np.nan_to_num(row["final_return_mean"]),
            ),
        )


def train(
    algo: str,
    env: environment.Environment,
    env_params: environment.EnvParams,
    config: Part,
    sweeps: Mapping[str, Sequence],
    seeds: Sequence[int],
    *,
    devices: Sequence[jax.Device] | None = None,
    checkpoints: str | os.PathLike[str] | None = None,
    every: int | None = None,
    progress: bool = False,
    log: Callable[[str], None] | None = None,
    run_info: dict | None = None,
) -> Result:
    """Trains the grid `sweeps` × `seeds` of `algo` on `env`, one program per static combination.

    Args:
      algo: a registered loop (``pgjax.runs.registry.names()``).
      env, env_params: the environment.
      config: the base config; each grid point replaces the swept fields.
      sweeps: field name -> the values to try (each a value the field's check accepts).
      seeds: the seeds; every grid point trains with each of them.
      devices: the devices to lay the grid's rows over (default: every device); a
        program uses as many of them as divide its ``points × seeds`` rows.
      checkpoints: a folder for resumable runs (one subfolder per program), with `every`
        updates between checkpoints.
      progress: print progress lines on stderr, about every tenth of each program.
      log: receives one line per program and per resume.
      run_info: more identity for the checkpoints (e.g. the environment's name).

    Raises:
      ValueError: a swept field the config does not have, an empty list of values, or a
        value its check refuses (the message names the field).
    """
    fields = list(sweeps)
    if not fields:
        raise ValueError("sweep.train: sweeps names no field")
    known = {field.name for field in dataclasses.fields(config)}
    for name, values in sweeps.items():
        if name not in known:
            raise ValueError(f"sweep: {type(config).__name__} has no field {name!r}")
        if len(values) == 0:
            raise ValueError(f"sweep: no values for {name}")
    points = grid(sweeps)
    configs = [dataclasses.replace(config, **values) for values in points]  # checked here
    make_train = registry.get(algo).make_train
    traced, programs = plan(algo, config, env, env_params, sweeps)
    seeds = list(seeds)
    devices = list(jax.devices() if devices is None else devices)
    by_values, wall_times = {}, []
    for number, program in enumerate(programs):
        base = dataclasses.replace(
            config, **program.static, **(program.points[0] if program.points else {})
        )
        table = {
            name: jnp.asarray([point[name] for point in program.points], jnp.float32)
            for name in traced
        }
        rows = len(program.points) * len(seeds)
        program_trainer = trainer(make_train, base, env, env_params, table, len(seeds))
        report_every = progress_module.chunk_length(program_trainer.num_updates)
        on_chunk = (
            progress_module.chunk_reporter(
                report_every, program_trainer.num_updates, program_trainer.steps_per_update
            )
            if progress
            else None
        )
        keys = jax.vmap(jax.random.key)(jnp.asarray(seeds * len(program.points)))
        # on many processes every one must hold devices of the mesh (as in pgjax train)
        used = len(devices) if jax.process_count() > 1 else math.gcd(rows, len(devices))
        mesh = sharding.make_mesh(rows, env_shards=1, devices=devices[:used])
        if log is not None:
            log(
                f"sweep program {number + 1} of {len(programs)}: "
                f"{program.static or 'no static fields'}, {len(program.points)} traced "
                f"point(s) × {len(seeds)} seeds over {mesh.devices.size} device(s)"
            )
        started = time.perf_counter()
        directory = None if checkpoints is None else f"{checkpoints}/program-{number}"
        result = checkpoint.train_resumable(
            program_trainer,
            keys,
            directory,
            every or (report_every if progress else program_trainer.num_updates),
            seed_axis=SEED_AXIS,
            mesh=mesh,
            log=log,
            on_chunk=on_chunk,
            run_info={
                **(run_info or {}),
                "algo": algo,
                "config": base,
                "sweep_static": program.static,
                "sweep_traced": {name: [p[name] for p in program.points] for name in traced},
            },
        )
        metrics = {
            name: np.asarray(values) for name, values in sharding.gather(result.metrics).items()
        }
        wall_times.append(time.perf_counter() - started)
        steps_total = program_trainer.steps_per_update * np.arange(
            1, program_trainer.num_updates + 1
        )
        for index, point in enumerate(program.points or [{}]):
            rows_of_point = slice(index * len(seeds), (index + 1) * len(seeds))
            key = tuple(sorted({**program.static, **point}.items()))
            by_values[key] = (
                {name: values[rows_of_point] for name, values in metrics.items()},
                steps_total,
            )
    ordered = [by_values[tuple(sorted(point.items()))] for point in points]
    return Result(
        algo,
        fields,
        traced,
        seeds,
        points,
        configs,
        [m for m, _ in ordered],
        [steps for _, steps in ordered],
        wall_times,
    )
