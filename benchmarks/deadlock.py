"""Whether any pgjax program hangs under XLA:CPU's default (concurrency-optimised) scheduler.

Until issue 29, ``pgjax.algos`` switched that scheduler off, because
``jax.jit(jax.vmap(train))`` of pgjax's loops hung under it on jax 0.10 CPU. The cause,
read off hung processes with ``gdb -p PID -batch -ex "thread apply all bt"``: every thread
of XLA:CPU's intra-op pool inside jaxlib's batched LAPACK kernel ``lapack_sorgqr_ffi``
(the Q of a QR: flax's orthogonal initialiser under ``vmap``), each blocked in
``ParallelBatchMap``'s ``BlockingCounter::Wait`` for sub-tasks it queued on that same pool.
pgjax's initialiser (:func:`pgjax.algos.networks.orthogonal`) now runs the unbatched QR
once per key under ``vmap`` (``pgjax/_batching.py``), and pgjax sets no XLA flag.

This script runs each program shape in ``--processes`` fresh processes, ``--parallel``
at a time, with nothing set: no scheduler flag, no ``NPROC``. A process is hung when its
CPU time (summed over its threads, from /proc) has not moved for ``--idle`` seconds: a
deadlocked process sleeps in futex waits, a working one compiles or computes. The
processes of a study share JAX's persistent compilation cache (``--no-cache``: each
compiles): XLA's compilation is deterministic, so every process runs the same
executable either way, and the hang is a race at run time between the pool's threads,
which the cache leaves as it is; the cache only keeps each process to seconds. A hung
process's threads are read with gdb before it is killed, to say whether a LAPACK
kernel's ``ParallelBatchMap`` is waiting. Shapes:

- one per loop of ``pgjax.runs.registry.ALGORITHMS`` (all of them, MLP networks where the
  loop has a choice, REINFORCE with its least-squares baseline, whose normal equations
  are a Cholesky solve): ``jax.jit(jax.vmap(trainer))`` over 8 seeds, a tiny config;
- ``ppo_by_hand_purejaxrl_order``: PureJaxRL's order — gymnax imported and a JAX
  computation run before ``pgjax.algos`` — then ``jax.jit(jax.vmap(trainer))`` over 4
  PPO seeds written out by hand, warnings turned into errors;
- the pure-JAX controls, one program shape with two initialisers: six orthogonal
  initialisations per key (the layers of an actor-critic MLP) inside a 200-step scan,
  ``jit(vmap)`` over 8 keys, with jax's (= flax's) ``orthogonal`` (the batched LAPACK
  QR: it should still hang sometimes, which shows that the study can see a hang) and
  with pgjax's.

    python benchmarks/deadlock.py --parallel 2           # 20 processes per shape
    python benchmarks/deadlock.py --processes 2 --shapes ppo jax_orthogonal_init_vmap
"""

from __future__ import annotations

import argparse
import concurrent.futures
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

# Tiny configs, one per registered loop: each process compiles in seconds.
# the rest: CartPole-v1
ENVIRONMENTS = {"dpg": "Pendulum-v1", "apg": "Pendulum-v1", "grpo": "TokenReversal"}
FIELDS = {
    "ppo": dict(total_timesteps=3 * 4 * 16, num_envs=4, num_steps=16, num_minibatches=2),
    "a2c": dict(total_timesteps=3 * 4 * 5, num_envs=4, num_steps=5),
    "a3c": dict(total_timesteps=4 * 4 * 5, num_envs=4, num_steps=5, num_workers=2, staleness=1),
    "impala": dict(total_timesteps=4 * 4 * 5, num_envs=4, num_steps=5, num_workers=2, staleness=1),
    "trpo": dict(total_timesteps=2 * 4 * 16, num_envs=4, num_steps=16),
    "reinforce": dict(
        total_timesteps=3 * 4 * 20,
        num_envs=4,
        max_episode_steps=20,
        baseline="least_squares",
        network="mlp",
    ),
    "actor_critic": dict(total_timesteps=3 * 4 * 8, num_envs=4, num_steps=8, network="mlp"),
    "offpolicy_ac": dict(
        total_timesteps=3 * 32,
        num_envs=4,
        num_steps=8,
        buffer_size=256,
        minibatch_size=16,
        learning_starts=32,
    ),
    "dpg": dict(
        total_timesteps=4 * 16,
        num_envs=2,
        num_steps=8,
        buffer_size=64,
        minibatch_size=8,
        learning_starts=16,
    ),
    "apg": dict(total_timesteps=3 * 2 * 8, num_envs=2, max_episode_steps=8),
    "es": dict(population_size=8, max_episode_steps=20, total_timesteps=3 * 9 * 20),
    "cem": dict(population_size=8, max_episode_steps=20, total_timesteps=3 * 9 * 20),
    "grpo": dict(total_timesteps=3 * 16 * 8, num_envs=16, group_size=4, max_episode_steps=8),
}

LOOP = """
import jax, pgjax
from pgjax.runs import registry
algorithm = registry.ALGORITHMS[{name!r}]
env, params = pgjax.envs.make({env!r})
trainer = algorithm.make_train(algorithm.config_class(**{fields!r}), env, params)
keys = jax.random.split(jax.random.key(0), 8)
jax.block_until_ready(jax.jit(jax.vmap(trainer))(keys))
"""

BY_HAND = """
import warnings
warnings.simplefilter("error")  # any warning fails the run
import gymnax
import jax, jax.numpy as jnp
env, params = gymnax.make("CartPole-v1")
jnp.ones(3).sum().block_until_ready()  # the backend starts before pgjax.algos is imported
from pgjax.algos import ppo
config = ppo.PPOConfig(total_timesteps=4 * 4 * 64, num_envs=4, num_steps=64)
trainer = ppo.make_train(config, env, params)
jax.block_until_ready(jax.jit(jax.vmap(trainer))(jax.random.split(jax.random.key(0), 4)))
"""

ORTHOGONAL_INIT = """
import jax, jax.numpy as jnp
{setup}
shapes = [(4, 64), (64, 64), (64, 2), (4, 64), (64, 64), (64, 1)]
def train(key):
    def update(total, k):
        weights = [orthogonal(1.0)(k, shape) for k, shape in zip(jax.random.split(k, 6), shapes)]
        return total + sum(jnp.sum(w) for w in weights), None
    return jax.lax.scan(update, 0.0, jax.random.split(key, 200))
jax.block_until_ready(jax.jit(jax.vmap(train))(jax.random.split(jax.random.key(0), 8)))
"""

CONTROLS = {
    "jax_orthogonal_init_vmap": ORTHOGONAL_INIT.format(
        setup="orthogonal = jax.nn.initializers.orthogonal  # what flax re-exports"
    ),
    "pgjax_orthogonal_init_vmap": ORTHOGONAL_INIT.format(
        setup="from pgjax.algos.networks import orthogonal"
    ),
}


def shapes() -> dict[str, str]:
    """Every shape's program: every registered loop, PPO by hand, the controls."""
    from pgjax.runs import registry

    missing = set(registry.ALGORITHMS) - set(FIELDS)
    if missing:
        raise SystemExit(f"deadlock.py: no tiny config for {sorted(missing)}; add one to FIELDS")
    loops = {
        name: LOOP.format(name=name, env=ENVIRONMENTS.get(name, "CartPole-v1"), fields=FIELDS[name])
        for name in registry.ALGORITHMS
    }
    return {**loops, "ppo_by_hand_purejaxrl_order": BY_HAND, **CONTROLS}


def environment(cache: str | None) -> dict:
    """This environment less every setting that could hide the hang, with JAX's
    persistent compilation cache in `cache` (None: none)."""
    flags = " ".join(
        flag
        for flag in os.environ.get("XLA_FLAGS", "").split()
        if not flag.startswith("--xla_cpu_enable_concurrency_optimized_scheduler")
    )
    env = {k: v for k, v in os.environ.items() if k not in ("NPROC", "PGJAX_NO_XLA_FLAGS")}
    if cache is not None:
        env["JAX_COMPILATION_CACHE_DIR"] = cache
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
        env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    return {**env, "XLA_FLAGS": flags}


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


def lapack_waits(pid: int) -> bool | None:
    """Whether a thread of hung process `pid` waits in a LAPACK kernel's
    ``ParallelBatchMap`` (gdb's backtraces), or None without gdb."""
    try:
        out = subprocess.run(
            ["gdb", "-p", str(pid), "-batch", "-ex", "thread apply all bt"],
            capture_output=True,
            text=True,
            timeout=120,
        )
    except (FileNotFoundError, subprocess.TimeoutExpired):
        return None
    return "ParallelBatchMap" in out.stdout


def run_once(code: str, idle: float, limit: float, cache: str | None) -> dict:
    """One fresh process: its outcome ("ok"; "hang" when its CPU time stood still for
    `idle` seconds, then killed; "limit" past `limit`; "failed" with its error), wall
    and CPU seconds."""
    start = time.perf_counter()
    process = subprocess.Popen(
        [sys.executable, "-c", code],
        env=environment(cache),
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
            hung = now - moved_at > idle
            in_lapack = lapack_waits(process.pid) if hung else None
            process.kill()
            process.wait()
            return {
                "outcome": "hang" if hung else "limit",
                "wall_s": now - start,
                "cpu_s": used,
                "lapack_wait": in_lapack,
            }
    wall = time.perf_counter() - start
    if process.returncode:  # kept, and counted apart: a failure is neither ok nor a hang
        error = process.stderr.read()[-2000:]
        return {"outcome": "failed", "wall_s": wall, "cpu_s": used, "error": error}
    return {"outcome": "ok", "wall_s": wall, "cpu_s": used, "lapack_wait": None}


def load_average() -> float:
    return os.getloadavg()[0]


def summary(runs: list[dict], loads: list[float]) -> dict:
    """One shape's row: its runs, hangs (and how many of them waited in LAPACK), the
    median wall time of the finished runs, the 1-minute load average's range."""
    walls = [run["wall_s"] for run in runs if run["outcome"] == "ok"]
    hangs = [run for run in runs if run["outcome"] == "hang"]
    return {
        "runs": len(runs),
        "hangs": len(hangs),
        "hangs_waiting_in_lapack": sum(bool(run["lapack_wait"]) for run in hangs),
        "over_limit": sum(run["outcome"] == "limit" for run in runs),
        "failed": [run["error"] for run in runs if run["outcome"] == "failed"],
        "cpu_s_at_hang": [run["cpu_s"] for run in hangs],
        "walls_s": walls,
        "median_s": statistics.median(walls) if walls else None,
        "load_average": [min(loads), max(loads)],
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--processes", type=int, default=20, help="fresh processes per shape")
    parser.add_argument(
        "--parallel", type=int, default=2, help="processes at once (a hung one uses no CPU)"
    )
    parser.add_argument(
        "--idle", type=float, default=10.0, help="seconds without CPU progress that make a hang"
    )
    parser.add_argument("--limit", type=float, default=600.0, help="seconds any run may take")
    parser.add_argument("--shapes", nargs="*", default=None, help="default: every shape")
    parser.add_argument(
        "--no-cache",
        action="store_true",
        help="compile in every process (default: the processes share a compilation cache)",
    )
    parser.add_argument("--json", default="benchmarks/results/deadlock.json")
    args = parser.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from estimators import machine

    from pgjax import output

    programs = shapes()
    cache = None if args.no_cache else tempfile.mkdtemp(prefix="pgjax-deadlock-cache-")
    chosen = programs if args.shapes is None else {name: programs[name] for name in args.shapes}
    output.ensure_file(args.json)
    result = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": machine(),
        "idle_s": args.idle,
        "parallel": args.parallel,
        "scheduler": "XLA:CPU's default (concurrency-optimised); no flag, no NPROC",
        "compilation_cache": cache is not None,
        "shapes": {},
    }
    # Round-robin: round r runs process r of every shape, so that an interrupted study
    # (the JSON is rewritten after every process) has about as many runs of each shape.
    jobs = [name for _ in range(args.processes) for name in chosen]
    runs: dict[str, list[dict]] = {name: [] for name in chosen}
    loads: dict[str, list[float]] = {name: [] for name in chosen}
    with concurrent.futures.ThreadPoolExecutor(args.parallel) as pool:
        futures = {
            pool.submit(run_once, chosen[name], args.idle, args.limit, cache): name for name in jobs
        }
        for future in concurrent.futures.as_completed(futures):
            name = futures[future]
            runs[name].append(future.result())
            loads[name].append(load_average())
            result["shapes"][name] = summary(runs[name], loads[name])
            output.write_json(args.json, result)
    print(f"{'shape':<30} {'hangs':>7} {'in LAPACK':>10} {'median s':>9} {'load':>10}")
    for name, row in result["shapes"].items():
        median = "-" if row["median_s"] is None else f"{row['median_s']:.1f}"
        load = "{:.1f}-{:.1f}".format(*row["load_average"])
        print(
            f"{name:<30} {row['hangs']:>3}/{row['runs']:<3} "
            f"{row['hangs_waiting_in_lapack']:>10} {median:>9} {load:>10}"
        )
    if cache is not None:
        shutil.rmtree(cache, ignore_errors=True)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
