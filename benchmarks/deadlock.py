"""Which programs hang under XLA:CPU's concurrency-optimised scheduler, and why.

``pgjax.algos`` switches the scheduler off (``--xla_cpu_enable_concurrency_optimized_scheduler
=false``) because ``jax.jit(jax.vmap(train))`` of pgjax's loops hangs under it on jax 0.10
CPU. The cause, read off a hung process with ``gdb -p PID -batch -ex "thread apply all
bt"``: both threads of XLA:CPU's intra-op pool (one per core) are inside jaxlib's batched
LAPACK kernel ``lapack_sorgqr_ffi`` (``jax::OrthogonalQr``, the Q of a QR decomposition:
flax's orthogonal initialiser under ``vmap``), each blocked in ``ParallelBatchMap``'s
``BlockingCounter::Wait`` for sub-tasks it queued on that same pool. With every pool thread
waiting, nothing runs the sub-tasks: a nested-parallelism deadlock. The scheduler's part is
to make several such kernels ready at once, so that the thunk executor hands them to pool
threads side by side.

This script runs each program shape in ``--processes`` fresh processes with the scheduler
on (``PGJAX_NO_XLA_FLAGS=1``: pgjax leaves XLA alone) and ``--guarded`` with pgjax's guard,
``--parallel`` at a time, and counts the hangs. A process is hung when its CPU time
(summed over its threads, from /proc) has not moved for ``--idle`` seconds: a deadlocked
process sleeps in futex waits, a working one compiles or computes. Shapes:

- ``nested_scan_vmap``: pure JAX, ``jit(vmap)`` over 8 keys of two nested scans of small
  matrix products (no linear algebra kernel);
- ``orthogonal_init_vmap``: pure JAX, six orthogonal initialisations per key (the layers
  of pgjax's actor-critic MLP) inside a 200-step scan, 8 keys;
- ``ppo_8_seeds``, ``a2c_8_seeds``, ``es_8_seeds``: pgjax's loops on CartPole-v1, 8 seeds;
- ``a2c_8_seeds_linear``: A2C with the linear network, whose parameters start at 0 (no
  orthogonal initialisation, so no LAPACK kernel in the program);
- ``a2c_8_seeds_init_apart``: the MLP A2C with its initialisation compiled as its own
  program with the scheduler off (``compiler_options``), and the training program,
  ``vmap(trainer.run)``, compiled with the scheduler on.

    python benchmarks/deadlock.py                  # 20 processes per shape unguarded
    python benchmarks/deadlock.py --processes 3    # a smoke test
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import statistics
import subprocess
import sys
import time

FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"

NESTED_SCAN = """
import jax, jax.numpy as jnp
def train(key):
    w = jax.random.normal(key, (64, 64)) / 8
    def update(x, _):
        def step(y, _):
            return jnp.tanh(y @ w) + 0.01 * y, jnp.sum(y)
        x, sums = jax.lax.scan(step, x, None, length=32)
        return x, jnp.mean(sums)
    return jax.lax.scan(update, jnp.ones((16, 64)), None, length=200)
keys = jax.random.split(jax.random.key(0), 8)
jax.block_until_ready(jax.jit(jax.vmap(train))(keys))
"""

ORTHOGONAL_INIT = """
import jax, jax.numpy as jnp
shapes = [(4, 64), (64, 64), (64, 2), (4, 64), (64, 64), (64, 1)]
def train(key):
    def update(total, k):
        weights = [jax.nn.initializers.orthogonal(1.0)(k, shape)
                   for k, shape in zip(jax.random.split(k, 6), shapes)]
        return total + sum(jnp.sum(w) for w in weights), None
    return jax.lax.scan(update, 0.0, jax.random.split(key, 200))
jax.block_until_ready(jax.jit(jax.vmap(train))(jax.random.split(jax.random.key(0), 8)))
"""

LOOP = """
import jax, pgjax
from pgjax.algos import {module}
env, params = pgjax.envs.make("CartPole-v1")
trainer = {module}.make_train({module}.{config}({fields}), env, params)
keys = jax.random.split(jax.random.key(0), 8)
jax.block_until_ready(jax.jit(jax.vmap(trainer))(keys))
"""

INIT_APART = """
import jax, pgjax
from pgjax.algos import a2c
env, params = pgjax.envs.make("CartPole-v1")
trainer = a2c.make_train(a2c.A2CConfig(total_timesteps=200 * 40), env, params)
off = {"xla_cpu_enable_concurrency_optimized_scheduler": False}
keys = jax.random.split(jax.random.key(0), 8)
states = jax.jit(jax.vmap(trainer.init), compiler_options=off)(keys)
run = jax.jit(jax.vmap(lambda state: trainer.run(state, trainer.num_updates)))
jax.block_until_ready(run(states))
"""

SHAPES = {
    "nested_scan_vmap": NESTED_SCAN,
    "orthogonal_init_vmap": ORTHOGONAL_INIT,
    "ppo_8_seeds": LOOP.format(module="ppo", config="PPOConfig", fields="total_timesteps=20 * 512"),
    "a2c_8_seeds": LOOP.format(module="a2c", config="A2CConfig", fields="total_timesteps=200 * 40"),
    "a2c_8_seeds_linear": LOOP.format(
        module="a2c", config="A2CConfig", fields="total_timesteps=200 * 40, network='linear'"
    ),
    "a2c_8_seeds_init_apart": INIT_APART,
    "es_8_seeds": LOOP.format(
        module="es",
        config="ESConfig",
        fields="population_size=16, max_episode_steps=100, total_timesteps=10 * 17 * 100",
    ),
}


def environment(code: str, guarded: bool) -> dict:
    """This environment with the scheduler on, or with the guard: pgjax sets it itself
    where the program imports pgjax, a pure-JAX program gets the flag directly."""
    flags = " ".join(
        flag for flag in os.environ.get("XLA_FLAGS", "").split() if not flag.startswith(FLAG)
    )
    env = {**os.environ, "XLA_FLAGS": flags}
    env.pop("PGJAX_NO_XLA_FLAGS", None)
    if not guarded:
        env["PGJAX_NO_XLA_FLAGS"] = "1"
    elif "pgjax" not in code:
        env["XLA_FLAGS"] = f"{flags} {FLAG}=false".strip()
    return env


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process `pid`, summed over its threads (0 once it is gone)."""
    ticks = os.sysconf("SC_CLK_TCK")
    total = 0.0
    try:
        for thread in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{thread}/stat") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / ticks
    except (FileNotFoundError, ProcessLookupError):
        pass
    return total


def run_once(code: str, guarded: bool, idle: float, limit: float) -> tuple[str, float, float]:
    """``(outcome, wall seconds, CPU seconds)`` of one fresh process: "ok", or "hang" when
    its CPU time stood still for `idle` seconds (then killed), or "limit" past `limit`."""
    env = environment(code, guarded)
    start = time.perf_counter()
    process = subprocess.Popen(
        [sys.executable, "-c", code],
        env=env,
        text=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    used, moved_at = 0.0, time.perf_counter()
    while process.poll() is None:
        time.sleep(0.5)
        now, seconds = time.perf_counter(), cpu_seconds(process.pid)
        if seconds - used > 0.02:
            used, moved_at = seconds, now
        elif now - moved_at > idle or now - start > limit:
            process.kill()
            process.wait()
            return ("hang" if now - moved_at > idle else "limit"), now - start, used
    wall = time.perf_counter() - start
    if process.returncode:
        raise RuntimeError(f"a run failed ({process.returncode}):\n{process.stderr.read()[-2000:]}")
    return "ok", wall, used


def _seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--processes", type=int, default=20, help="unguarded, per shape")
    parser.add_argument("--guarded", type=int, default=3, help="guarded, per shape")
    parser.add_argument(
        "--parallel", type=int, default=4, help="processes at once (a hung one uses no CPU)"
    )
    parser.add_argument(
        "--idle", type=float, default=10.0, help="seconds without CPU progress that make a hang"
    )
    parser.add_argument("--limit", type=float, default=900.0, help="seconds any run may take")
    parser.add_argument("--shapes", nargs="*", default=list(SHAPES), choices=list(SHAPES))
    parser.add_argument("--json", default="benchmarks/results/deadlock.json")
    args = parser.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from estimators import machine

    from pgjax import output

    output.ensure_file(args.json)
    result = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": machine(),
        "idle_s": args.idle,
        "shapes": {},
    }
    print(
        f"{'shape':<24} {'unguarded hangs':>16} {'guarded hangs':>14} "
        f"{'CPU s at hang':>14} {'median s off':>13} {'median s on':>12}"
    )
    for name in args.shapes:
        jobs = [False] * args.processes + [True] * args.guarded
        with concurrent.futures.ThreadPoolExecutor(args.parallel) as pool:
            outcomes = list(
                pool.map(
                    run_once,
                    [SHAPES[name]] * len(jobs),
                    jobs,
                    [args.idle] * len(jobs),
                    [args.limit] * len(jobs),
                )
            )
        row = {}
        for guard, guarded in (("off", False), ("on", True)):
            mine = [outcome for outcome, job in zip(outcomes, jobs, strict=True) if job == guarded]
            walls = [wall for outcome, wall, _ in mine if outcome == "ok"]
            row[guard] = {
                "runs": len(mine),
                "hangs": sum(outcome == "hang" for outcome, _, _ in mine),
                "over_limit": sum(outcome == "limit" for outcome, _, _ in mine),
                "cpu_s_at_hang": [cpu for outcome, _, cpu in mine if outcome == "hang"],
                "walls_s": walls,
                "median_s": statistics.median(walls) if walls else None,
            }
        result["shapes"][name] = row
        output.write_json(args.json, result)  # each finished shape is kept

        off, on = (_seconds(row[guard]["median_s"]) for guard in ("off", "on"))
        at_hang = row["off"]["cpu_s_at_hang"]
        cpu = _seconds(statistics.median(at_hang)) if at_hang else "-"
        print(
            f"{name:<24} {row['off']['hangs']:>9}/{row['off']['runs']:<6} "
            f"{row['on']['hangs']:>7}/{row['on']['runs']:<6} {cpu:>14} {off:>13} {on:>12}",
            flush=True,
        )
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
