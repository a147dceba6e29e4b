"""Progress reports of a training run: between its compiled chunks, or from inside the loop.

:func:`chunk_reporter` is what ``pgjax train`` uses. :func:`pgjax.runs.checkpoint.train_resumable`
runs the loop in chunks and hands each chunk's metrics to it on the host, so the compiled
program holds no callback and JAX's persistent compilation cache can keep it (JAX never
caches a program with host callbacks). Each report gives the updates done, the env
steps and the mean return of the episodes completed since the previous report, over all
seeds.

:func:`with_progress` reports from inside one compiled loop instead: it wraps a
:class:`~pgjax.algos.trainer.Trainer` so that its update calls ``jax.debug.callback``
every ``every`` updates and at the last one, with the same report. It is opt-in; plain
trainers (and so benchmarks) carry no callback.

Under ``jax.vmap`` JAX unrolls a debug callback into one call per seed. To get one report
for all seeds, vmap with an ``axis_name`` and pass it as `seed_axis`: the counts and
return sums are then reduced over seeds in the compiled program (``psum``), and the
callback fires once with the combined values. ::

    trainer = with_progress(ppo.make_train(config, env, env_params), every=10,
                            seed_axis="seeds")
    jax.jit(jax.vmap(trainer, axis_name="seeds"))(keys)
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from pgjax.algos.trainer import Trainer

REQUIRED_METRICS = ("episode_return", "episodes")
MAX_COUNTED_UPDATES = 2**31 - 1  # with_progress counts updates done in int32


class Progress(NamedTuple):
    """One report, as host Python numbers."""

    update: int  # updates done
    num_updates: int
    env_steps: int  # per seed
    mean_return: float  # of the episodes completed since the last report; NaN if none
    episodes: int  # completed since the last report, all reported seeds together
    num_seeds: int  # seeds this report combines


class ProgressState(NamedTuple):
    inner: Any  # the wrapped trainer's state
    updates: jax.Array  # updates done
    return_sum: jax.Array  # total return of the episodes completed since the last report
    episodes: jax.Array  # their number


def chunk_length(num_updates: int, reports: int = 10) -> int:
    """Updates per chunk for about `reports` progress reports over `num_updates`: a
    divisor of `num_updates` between a twentieth and a quarter of it (``n // 20`` to
    ``n // 4``) where there is one, so that every chunk has the same length and the chunk
    program compiles once (a shorter last chunk would be a second program, seconds of
    compiling); the nearest to ``n / reports``, the smaller on a tie. Else
    ``⌈n / reports⌉``.

    Exact integer arithmetic for any `num_updates` (no float, so no overflow), in O(1):
    a divisor d of that range is n / q for a cofactor q ≤ n / max(1, n // 20), which is
    below 40 once n ≥ 40, so the cofactors are searched, not the range.
    """
    low, high = max(1, num_updates // 20), num_updates // 4
    cofactors = range(1, num_updates // low + 1)
    divisors = [
        num_updates // q
        for q in cofactors
        if num_updates % q == 0 and low <= num_updates // q <= high
    ]
    if divisors:
        # |d − n/r| ordered as |d·r − n|: the same order, in integers
        return min(divisors, key=lambda d: (abs(d * reports - num_updates), d))
    return max(1, -(-num_updates // reports))


def chunk_reporter(
    every: int,
    num_updates: int,
    steps_per_update: int,
    report_fn: Callable[[Progress], None] | None = None,
) -> Callable[[int, dict], None]:
    """``on_chunk(updates_done, chunk_metrics)`` for ``train_resumable``: a report every
    `every` updates (at the first chunk end at or past each multiple) and at the last.

    `chunk_metrics` are host arrays ``[seeds, updates]`` (or ``[updates]`` for one
    unvmapped seed) with ``episode_return`` and ``episodes``.
    """
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be a positive int, got {every!r}")
    report_fn = report_fn or print_progress
    pending: dict[str, Any] = {"return_sum": 0.0, "episodes": 0, "next": every}

    def on_chunk(done: int, metrics: dict) -> None:
        import numpy as np

        episodes = np.asarray(metrics["episodes"], np.float64)
        returns = np.asarray(metrics["episode_return"], np.float64)
        pending["return_sum"] += float(np.sum(np.where(episodes > 0, returns * episodes, 0.0)))
        pending["episodes"] += int(np.sum(episodes))
        if done < pending["next"] and done < num_updates:
            return
        count = pending["episodes"]
        report_fn(
            Progress(
                update=done,
                num_updates=num_updates,
                env_steps=done * steps_per_update,
                mean_return=pending["return_sum"] / count if count else math.nan,
                episodes=count,
                num_seeds=episodes.shape[0] if episodes.ndim > 1 else 1,
            )
        )
        pending.update(return_sum=0.0, episodes=0, next=(done // every + 1) * every)

    return on_chunk


def print_progress(progress: Progress) -> None:
    """One line on stderr: updates, env steps, recent mean return."""
    episodes = f"{progress.episodes} episode{'' if progress.episodes == 1 else 's'}"
    seeds = f", {progress.num_seeds} seeds" if progress.num_seeds > 1 else ""
    print(
        f"update {progress.update}/{progress.num_updates}  env steps {progress.env_steps:,}  "
        f"mean return {progress.mean_return:.2f} ({episodes}{seeds})",
        file=sys.stderr,
        flush=True,
    )


def with_progress(
    trainer: Trainer,
    every: int,
    report_fn: Callable[[Progress], None] = print_progress,
    *,
    seed_axis: str | None = None,
) -> Trainer:
    """`trainer` whose update calls ``report_fn(Progress)`` every `every` updates and last.

    The state becomes a :class:`ProgressState` around the wrapped one (``state.inner``);
    the metrics are the wrapped trainer's, which must include ``episode_return`` (NaN
    when no episode completed) and ``episodes`` (how many completed that update).

    Args:
      trainer: any :class:`~pgjax.algos.trainer.Trainer`.
      every: updates between reports (a positive int).
      report_fn: called on the host with a :class:`Progress`.
      seed_axis: the ``axis_name`` of a ``jax.vmap`` over seeds to report over all seeds
        at once; None reports this trainer's own values (once per seed under vmap).
    """
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise ValueError(f"every must be a positive int, got {every!r}")
    if trainer.num_updates > MAX_COUNTED_UPDATES:
        raise ValueError(
            f"with_progress counts the updates in int32: the trainer's num_updates must be "
            f"at most {MAX_COUNTED_UPDATES:,}, got {trainer.num_updates:,}"
        )
    # the same reports (the last update is always one), with a period that fits int32
    every = min(every, trainer.num_updates)

    def init(key):
        zero = jnp.zeros((), jnp.float32)
        return ProgressState(trainer.init(key), jnp.zeros((), jnp.int32), zero, zero)

    def combined(updates, return_sum, episodes):
        """The values over all seeds (unbatched under the seed vmap), and how many seeds."""
        if seed_axis is None:
            return (updates, return_sum, episodes), 1
        return (
            (
                jax.lax.pmax(updates, seed_axis),
                jax.lax.psum(return_sum, seed_axis),
                jax.lax.psum(episodes, seed_axis),
            ),
            jax.lax.axis_size(seed_axis),
        )

    def update(state: ProgressState):
        inner, metrics = trainer.update(state.inner)
        missing = [name for name in REQUIRED_METRICS if name not in metrics]
        if missing:
            raise ValueError(f"with_progress needs the trainer's metrics to include {missing}")
        completed = metrics["episodes"]
        return_sum = state.return_sum + jnp.where(
            completed > 0, metrics["episode_return"] * completed, 0.0
        )
        episodes = state.episodes + completed
        updates = state.updates + 1
        (all_updates, all_return_sum, all_episodes), num_seeds = combined(
            updates, return_sum, episodes
        )

        def report(done, total_return, count):
            done, count = int(done), int(count)
            report_fn(
                Progress(
                    update=done,
                    num_updates=trainer.num_updates,
                    env_steps=done * trainer.steps_per_update,
                    mean_return=float(total_return) / count if count else math.nan,
                    episodes=count,
                    num_seeds=num_seeds,
                )
            )

        due = (all_updates % every == 0) | (all_updates == trainer.num_updates)
        jax.lax.cond(
            due,
            lambda: jax.debug.callback(report, all_updates, all_return_sum, all_episodes),
            lambda: None,
        )
        zero = jnp.zeros_like(return_sum)
        state = ProgressState(
            inner, updates, jnp.where(due, zero, return_sum), jnp.where(due, zero, episodes)
        )
        return state, metrics

    inner_policy = trainer.policy  # a name, so that the lambda's use is known not None
    policy = inner_policy and inner_policy._replace(
        params_of=lambda state: inner_policy.params_of(state.inner)
    )
    return Trainer(init, update, trainer.num_updates, trainer.steps_per_update, policy)
