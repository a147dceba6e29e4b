"""Hyperparameter sweeps: the grid × seeds of any loop, trained as one compiled program.

A sweep trains every combination of the values given for some config fields, each with
the same seeds (so configs are compared on common random numbers). Each field's
declaration (:mod:`pgjax.algos.config`) says which of two kinds it is:

- **leaf** fields — the values that only enter the arithmetic (learning rate, clip ε,
  loss weights, γ, λ, gradient clip, ES σ, …): the whole grid of them is one program.
  Configs are pytrees whose leaves are these fields; :func:`stack` lays the grid's
  configs into one config whose swept leaves are ``[points]`` arrays, and each row of
  the vmapped batch — one (config, seed) pair — trains with its point's slice of them
  (:func:`trainer`). The rows are laid over the devices like seeds.
- **static** fields — shapes and control flow: ints, bools, strings, widths, and the
  floats a loop turns into Python values (CEM's elite fraction becomes a number of
  elites). Each combination of their values is a program of its own, run one after the
  other; asking one program to vary one is the one-line error its declaration gives
  (``CEMConfig.elite_fraction is static (it sets the number of elites, a shape), so it
  cannot vary inside one compiled program``). A leaf swept with ``None`` among its
  values (``max_grad_norm=None`` selects no clipping) is static for that sweep.

Every grid point is first built as an ordinary config, so each value passes the field's
check; the stacked config is built from those checked configs. Each grid point's final
policy is kept (:attr:`Result.policies`), so the best config can be evaluated or saved
(``pgjax train --sweep … --out DIR`` writes ``DIR/policies/point-K.msgpack``). ::

    result = sweep.train("ppo", env, env_params, PPOConfig(),
                         {"learning_rate": [1e-3, 3e-4, 1e-4]}, seeds=range(4))
    for row in result.summary():
        print(row["values"], row["final_return_mean"], row["final_return_std"])
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

from pgjax.algos import config as config_module
from pgjax.algos.layout import SEED_AXIS
from pgjax.algos.trainer import Trainer
from pgjax.runs import checkpoint, registry, sharding
from pgjax.runs import progress as progress_module

if TYPE_CHECKING:
    from gymnax.environments import environment

    from pgjax.algos.config import Part

_C = TypeVar("_C", bound="Part")  # a config class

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


def with_leaves(config: _C, values: Mapping[str, Any]) -> _C:
    """`config` with the leaf fields `values` replaced (arrays or tracers included) by
    rebuilding its pytree, so without the checks; a static field is refused.

    Raises:
      ValueError: a field of `values` is static (its declaration's one-line error).
    """
    for name in values:
        config_module.require_leaf(type(config), name)
    return jax.tree_util.tree_map_with_path(
        lambda path, leaf: values.get(path[0].name, leaf), config
    )


def stack(configs: Sequence[_C], fields: Sequence[str]) -> _C:
    """One config of `configs`' common values whose leaf `fields` are ``[len(configs)]``
    float32 arrays, row i holding ``configs[i]``'s value (the layout :func:`trainer`
    reads).

    Raises:
      ValueError: configs of different classes, a static field that differs among them
        (its declaration's error), a listed field that is None in some, or a leaf that
        differs but is not in `fields`; each one line naming the field.
    """
    first = configs[0]
    config_class = type(first)
    if any(type(other) is not config_class for other in configs):
        raise ValueError("sweep.stack: the configs are not all of one class")
    for field in dataclasses.fields(first):
        values = [getattr(other, field.name) for other in configs]
        if field.name in fields:
            config_module.require_leaf(config_class, field.name)
            if any(value is None for value in values):
                raise ValueError(
                    f"{config_class.__name__}.{field.name}: None selects other code than "
                    "a number, so it cannot vary inside one compiled program"
                )
        elif any(value != values[0] for value in values):
            config_module.require_leaf(config_class, field.name)
            raise ValueError(
                f"{config_class.__name__}.{field.name} differs among the configs but is "
                "not one of the stacked fields"
            )
    return with_leaves(
        first,
        {
            name: jnp.asarray([getattr(other, name) for other in configs], jnp.float32)
            for name in fields
        },
    )


def trainer(
    make_train: Callable,
    stacked: Part,
    env: environment.Environment,
    env_params: environment.EnvParams,
    fields: Sequence[str],
    num_seeds: int,
) -> Trainer:
    """The trainer of a whole grid: vmapped row r trains the config of point
    ``r // num_seeds`` of `stacked` (:func:`stack`'s output over `fields`).

    Must run vmapped with ``axis_name=SEED_AXIS`` (``checkpoint.train_resumable`` or
    ``sharding.train`` with that seed axis), over ``points × num_seeds`` keys. The loop is
    built from the row's config once per trace of ``init`` and of ``update`` (its leaves
    are traced values, so it cannot be built outside them); building it is Python only,
    nothing compiles twice.
    """

    def built() -> Trainer:
        point = jax.lax.axis_index(SEED_AXIS) // num_seeds
        row = with_leaves(stacked, {name: getattr(stacked, name)[point] for name in fields})
        return make_train(row, env, env_params)

    reference = make_train(
        with_leaves(stacked, {name: getattr(stacked, name)[0] for name in fields}),
        env,
        env_params,
    )
    return Trainer(
        lambda key: built().init(key),
        lambda state: built().update(state),
        reference.num_updates,
        reference.steps_per_update,
        reference.policy,
    )


class Program(NamedTuple):
    """One compiled program of a sweep: its static values and its traced grid."""

    static: dict[str, Any]
    points: list[dict[str, Any]]  # the traced values of each of its grid points


def plan(config: Part, sweeps: Mapping[str, Sequence]) -> tuple[list[str], list[Program]]:
    """``(traced_fields, programs)``: the swept leaf fields (by their declarations; a leaf
    swept with None among its values is static here), and the programs — one per
    combination of the static swept fields' values."""
    traced = [
        name
        for name in sweeps
        if config_module.static_reason(type(config), name) is None
        and all(value is not None for value in sweeps[name])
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
    # per point its final policy parameters, leading axis the seeds (None: no policy)
    policies: list[Any] = dataclasses.field(default_factory=list)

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
      ValueError: a swept field the config does not have, an empty list of values, a
        value given twice, or a value its check refuses (the message names the field).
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
        repeated = [value for i, value in enumerate(values) if value in list(values)[:i]]
        if repeated:
            raise ValueError(f"sweep: {name}={repeated[0]} is given twice; each value trains once")
    points = grid(sweeps)
    configs = [dataclasses.replace(config, **values) for values in points]  # checked here
    make_train = registry.get(algo).make_train
    traced, programs = plan(config, sweeps)
    seeds = list(seeds)
    devices = list(jax.devices() if devices is None else devices)
    by_values, wall_times = {}, []
    for number, program in enumerate(programs):
        program_configs = [
            configs[points.index({**program.static, **point})] for point in (program.points or [{}])
        ]
        stacked = stack(program_configs, traced)
        rows = len(program_configs) * len(seeds)
        program_trainer = trainer(make_train, stacked, env, env_params, traced, len(seeds))
        report_every = progress_module.chunk_length(program_trainer.num_updates)
        on_chunk = (
            progress_module.chunk_reporter(
                report_every, program_trainer.num_updates, program_trainer.steps_per_update
            )
            if progress
            else None
        )
        keys = jax.vmap(jax.random.key)(jnp.asarray(seeds * len(program_configs)))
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
                "config": program_configs[0],
                "sweep_static": program.static,
                "sweep_traced": {name: [p[name] for p in program.points] for name in traced},
            },
        )
        metrics = {
            name: np.asarray(values) for name, values in sharding.gather(result.metrics).items()
        }
        policy = program_trainer.policy
        params = policy and sharding.gather(
            jax.jit(jax.vmap(policy.params_of, axis_name=SEED_AXIS))(result.state)
        )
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
                params and jax.tree.map(lambda leaf, rows=rows_of_point: leaf[rows], params),
            )
    ordered = [by_values[tuple(sorted(point.items()))] for point in points]
    return Result(
        algo,
        fields,
        traced,
        seeds,
        points,
        configs,
        [m for m, _, _ in ordered],
        [steps for _, steps, _ in ordered],
        wall_times,
        [params for _, _, params in ordered],
    )
