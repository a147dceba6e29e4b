"""Which programs hang under XLA:CPU's concurrency-optimised scheduler; what the guard costs.

``pgjax.algos`` switches the scheduler off (``--xla_cpu_enable_concurrency_optimized_scheduler
=false``) because ``jax.jit(jax.vmap(train))`` of a PPO-style loop hangs under it on jax
0.10 CPU: every thread idle in a futex wait. This script runs each program shape in
``--processes`` fresh processes with the scheduler on (``PGJAX_NO_XLA_FLAGS=1``: pgjax
leaves XLA alone) and a few with pgjax's guard, each with a time limit far above its
normal run, and counts the hangs. Shapes, from a minimal pure-JAX program up:

- ``nested_scan_vmap``: ``jit(vmap(f))`` over 8 keys of two nested ``lax.scan`` s of
  small matrix products, nothing of pgjax or gymnax (the candidate minimal reproducer);
- ``nested_scan_single``: the same without the vmap;
- ``ppo_8_seeds`` / ``ppo_1_seed``: pgjax's PPO on CartPole-v1, 8 vmapped seeds or one;
- ``a2c_8_seeds``, ``es_8_seeds``: the other loop shapes (no minibatch epochs; a
  population evaluation).

A process that has not finished within ``--timeout`` seconds is killed and counted as a
hang. Wall times of the finished runs (process start to exit) give the guard's cost.

    python benchmarks/deadlock.py                  # 20 processes per shape unguarded
    python benchmarks/deadlock.py --processes 3    # a smoke test
"""

from __future__ import annotations

import argparse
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
jax.block_until_ready(jax.jit(jax.vmap(train) if VMAP else train)(keys if VMAP else keys[0]))
"""

LOOP = """
import jax, pgjax
from pgjax.algos import {module}
env, params = pgjax.envs.make("CartPole-v1")
trainer = {module}.make_train({module}.{config}({fields}), env, params)
keys = jax.random.split(jax.random.key(0), {seeds})
run = jax.jit(jax.vmap(trainer)) if {seeds} > 1 else jax.jit(trainer)
jax.block_until_ready(run(keys if {seeds} > 1 else keys[0]))
"""

SHAPES = {
    "nested_scan_vmap": "VMAP = True\n" + NESTED_SCAN,
    "nested_scan_single": "VMAP = False\n" + NESTED_SCAN,
    "ppo_8_seeds": LOOP.format(module="ppo", config="PPOConfig", seeds=8,
                               fields="total_timesteps=20 * 512"),
    "ppo_1_seed": LOOP.format(module="ppo", config="PPOConfig", seeds=1,
                              fields="total_timesteps=20 * 512"),
    "a2c_8_seeds": LOOP.format(module="a2c", config="A2CConfig", seeds=8,
                               fields="total_timesteps=200 * 40"),
    "es_8_seeds": LOOP.format(module="es", config="ESConfig", seeds=8,
                              fields="population_size=16, max_episode_steps=100, "
                                     "total_timesteps=10 * 17 * 100"),
}


def environment(code: str, guarded: bool) -> dict:
    """This environment with the scheduler on, or with the guard: pgjax sets it itself
    where the program imports pgjax, a pure-JAX program gets the flag directly."""
    flags = " ".join(flag for flag in os.environ.get("XLA_FLAGS", "").split()
                     if not flag.startswith(FLAG))
    env = {**os.environ, "XLA_FLAGS": flags}
    env.pop("PGJAX_NO_XLA_FLAGS", None)
    if not guarded:
        env["PGJAX_NO_XLA_FLAGS"] = "1"
    elif "pgjax" not in code:
        env["XLA_FLAGS"] = f"{flags} {FLAG}=false".strip()
    return env


def run_once(code: str, guarded: bool, timeout: float) -> tuple[str, float]:
    env = environment(code, guarded)
    start = time.perf_counter()
    try:
        done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "hang", time.perf_counter() - start
    wall = time.perf_counter() - start
    if done.returncode:
        raise RuntimeError(f"a run failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return "ok", wall


def _seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--processes", type=int, default=20, help="unguarded, per shape")
    parser.add_argument("--guarded", type=int, default=3, help="guarded, per shape")
    parser.add_argument("--timeout", type=float, default=60.0)
    parser.add_argument("--shapes", nargs="*", default=list(SHAPES))
    parser.add_argument("--json", default="benchmarks/results/deadlock.json")
    args = parser.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from estimators import machine

    result = {"date": time.strftime("%Y-%m-%d"), "machine": machine(),
              "timeout_s": args.timeout, "shapes": {}}
    print(f"{'shape':<20} {'unguarded hangs':>16} {'guarded hangs':>14} "
          f"{'median s off':>13} {'median s on':>12}")
    for name in args.shapes:
        runs = {"off": [], "on": []}
        # alternate so drift on a shared machine falls on both
        for index in range(max(args.processes, args.guarded)):
            if index < args.processes:
                runs["off"].append(run_once(SHAPES[name], False, args.timeout))
            if index < args.guarded:
                runs["on"].append(run_once(SHAPES[name], True, args.timeout))
        row = {}
        for guard, outcomes in runs.items():
            walls = [wall for outcome, wall in outcomes if outcome == "ok"]
            row[guard] = {"runs": len(outcomes),
                          "hangs": sum(outcome == "hang" for outcome, _ in outcomes),
                          "walls_s": walls,
                          "median_s": statistics.median(walls) if walls else None}
        result["shapes"][name] = row

        off, on = (_seconds(row[guard]["median_s"]) for guard in ("off", "on"))
        print(f"{name:<20} {row['off']['hangs']:>9}/{row['off']['runs']:<6} "
              f"{row['on']['hangs']:>7}/{row['on']['runs']:<6} {off:>13} {on:>12}", flush=True)
    from pgjax import output

    output.ensure_file(args.json)
    output.write_json(args.json, result)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
