"""Timing pieces shared by ``throughput.py`` and ``scaling.py``: a training loop run for
any number of updates, the random-action ceiling of its environment, and the alternating
timer.

:func:`update_loop` turns a :class:`~pgjax.algos.trainer.Trainer` into
``run(state, num_updates) -> (state, checksum)``: the trainer's own ``update``, repeated
in a ``lax.fori_loop`` whose trip count is an argument, so one compilation serves a short
calibration call and the timed calls alike. The metrics of every update are summed into
the checksum instead of being stacked: nothing the loop computes (an ES generation's
evaluation of its mean policy, say) is dead code that XLA could drop, and the memory
measured is that of an update, not of a metric history.

:func:`random_action_ceiling` steps the same environment in the same ``num_envs ×
num_steps`` shape per update with uniformly random actions: gymnax's auto-reset, one
batched ``env.step`` per step, the keys of a rollout split before its scan as pgjax's
rollout does. It is the speed of the environment alone, which no training loop of that
shape can beat by much.
"""

from __future__ import annotations

import os
import resource
import statistics
import time

import jax
import jax.numpy as jnp

import pgjax.algos  # noqa: F401  sets pgjax's XLA flag; importing gymnax starts the backend
from pgjax import output


def update_loop(trainer):
    """``run(state, num_updates) -> (state, checksum)``: `num_updates` of the trainer's
    updates, the trip count traced (one compilation for every count)."""

    def run(state, num_updates):
        def body(_, carry):
            state, checksum = carry
            state, metrics = trainer.update(state)
            for leaf in jax.tree.leaves(metrics):
                checksum = checksum + jnp.sum(jnp.nan_to_num(jnp.asarray(leaf, jnp.float32)))
            return state, checksum

        return jax.lax.fori_loop(0, num_updates, body, (state, jnp.float32(0)))

    return run


def rollout_shape(config, trainer) -> tuple[int, int]:
    """``(num_envs, num_steps)`` of the env steps one update simulates: the rollout of
    the on-policy and replay loops (one worker's for A3C), ``num_envs`` whole episodes
    for REINFORCE and Monte-Carlo actor-critic, the population's episodes for ES/CEM."""
    if hasattr(config, "population_size"):
        num_envs = config.population_size * config.num_episodes
    else:
        num_envs = config.num_envs
    num_steps, rest = divmod(trainer.steps_per_update, num_envs)
    if rest:
        raise ValueError(
            f"steps_per_update {trainer.steps_per_update} is not a multiple of "
            f"{num_envs} environments"
        )
    return num_envs, num_steps


def random_action_ceiling(env, env_params, num_envs: int, num_steps: int):
    """``run(key, num_updates) -> total reward``: `num_envs` environments stepped
    `num_steps` times per update with uniformly random actions."""
    from gymnax.environments import spaces

    space = env.action_space(env_params)
    step_envs = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def actions(key):
        if isinstance(space, spaces.Discrete):
            return jax.random.randint(key, (num_envs,), 0, space.n)
        return jax.random.uniform(
            key, (num_envs, *space.shape), minval=space.low, maxval=space.high
        )

    def env_step(carry, keys):
        env_state, total = carry
        action_key, env_keys = keys
        _, env_state, reward, *_ = step_envs(env_keys, env_state, actions(action_key), env_params)
        return (env_state, total + jnp.sum(reward)), None

    def run(key, num_updates):
        reset_key, key = jax.random.split(key)
        _, env_state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(reset_key, num_envs), env_params
        )

        def update(i, carry):
            action_key, env_key = jax.random.split(jax.random.fold_in(key, i))
            keys = (
                jax.random.split(action_key, num_steps),
                jax.random.split(env_key, (num_steps, num_envs)),
            )
            return jax.lax.scan(env_step, carry, keys)[0]

        return jax.lax.fori_loop(0, num_updates, update, (env_state, jnp.float32(0)))[1]

    return run


def seconds(compiled, *args) -> float:
    """Wall seconds of one call of a compiled function, until its outputs are ready."""
    start = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    return time.perf_counter() - start


def calibrate(compiled, args_for, target_s: float, max_updates: int = 1_000_000) -> int:
    """Updates for one call of ``compiled(*args_for(n))`` to take about `target_s`.

    A warm-up call of one update, then one update timed, then a longer call timed to
    correct for the fixed cost of a call, which dominates a single short update.
    """
    seconds(compiled, *args_for(1))
    per_update = seconds(compiled, *args_for(1))
    updates = max(1, min(max_updates, round(target_s / per_update)))
    if updates > 1:
        trial = max(1, updates // 4)
        per_update = seconds(compiled, *args_for(trial)) / trial
        updates = max(1, min(max_updates, round(target_s / per_update)))
    return updates


def alternate(calls: dict, repeats: int) -> dict:
    """``{name: [seconds of each repeat]}``, the calls ``{name: (compiled, args)}`` taken
    in turn `repeats` times, so drift on a shared machine hits all of them alike."""
    times = {name: [] for name in calls}
    for _ in range(repeats):
        for name, (compiled, args) in calls.items():
            times[name].append(seconds(compiled, *args))
    return times


def median(values) -> float:
    return statistics.median(values)


def load_average() -> list[float]:
    """The 1-, 5- and 15-minute load averages (runnable processes) of the machine."""
    return [round(x, 2) for x in os.getloadavg()]


def compiled_memory(compiled) -> dict:
    """XLA's memory analysis of a compiled program, in bytes: its arguments, outputs and
    temporaries, and ``total`` = their sum, the most the program holds at once (an
    upper bound: ``alias``, what outputs share with donated arguments, is 0 here)."""
    analysis = compiled.memory_analysis()
    out = {
        name: int(getattr(analysis, f"{name}_size_in_bytes"))
        for name in ("argument", "output", "temp", "alias", "generated_code")
    }
    out["total"] = out["argument"] + out["output"] + out["temp"]
    return out


def peak_rss_bytes() -> int:
    """The peak resident set size of this process so far (Linux reports kilobytes)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def save(result: dict, json_path: str, plot_path: str, draw) -> None:
    """Writes `result` as JSON and ``draw(path)``'s figure, creating their folders."""
    for path in (json_path, plot_path):
        output.ensure_file(path)
    output.write_json(json_path, result)
    draw(plot_path)
    print(f"wrote {json_path} and {plot_path}")
