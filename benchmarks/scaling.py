"""How PPO's throughput and memory grow with envs, rollout length and seeds (CartPole-v1).

Where it stops scaling, and why (2-core shared Xeon, jax 0.10.2 CPU, load average 5.6–7.3
during the run, so absolute speeds are ±30% and only trends are firm; figures in
benchmarks/README.md):

- **num_envs**: PPO gains ×1.26 from 16 to 64 envs (16.1 → 12.8 µs per env step: the
  fixed cost of an update — 16 minibatch steps of Adam and small ops, the loop's
  bookkeeping — amortised over 4× the steps), is flat from 64 to 256 (12.8 → 12.7 µs:
  compute-bound, every batched product and elementwise op already wide enough to keep
  the cores busy) and then *falls*, ×0.72 to 1024 and ×0.85 to 4096 envs (17.6, 20.8 µs):
  consistent with the minibatches (32k and 131k samples, 8 and 32 MiB per 64-wide layer
  of activations, against 2 MiB at 256 envs) no longer staying in the 2 MiB of L2 per
  core (not isolated further). The random-action ceiling saturates at 256 envs (~3.3M
  steps/s). Best here: 64–256 envs.
- **num_steps**: a longer rollout widens nothing — each of its steps is still 16 envs
  wide — so it amortises only the per-update cost, which is already small at 16 steps;
  PPO's steps/s does not rise (72k at 16 steps, 62k at 128, 43k at 1024) and the ceiling
  stays at 0.5–0.9M.
- **seeds** (vmapped): ×1.30 from 1 to 4, ×1.11 to 16, ×1.03 to 64 seeds — the same
  compute-bound plateau as num_envs (69k steps/s at 64 seeds × 4 × 128 against 79k at 256
  envs × 128, the same 32,768 steps per update), while the ceiling keeps climbing to 3.1M.
- **memory**: compiled ≈ 1.6 MiB + 829 bytes per env step held by an update, ×3.9–4.0
  per ×4 of envs or seeds once past the fixed part: linear in seeds × num_envs ×
  num_steps, the stored rollout and what the update computes over all of it at once.
  The process peak RSS is a ~330 MiB floor after start-up plus ~300 MiB of compiling,
  and grows beyond that only when the program's own memory is comparable (1.5 GiB at
  4096 envs).

Three axes, each varied alone from a base point, PPO with ``PPOConfig()`` otherwise
(4 epochs × 4 minibatches, so a minibatch is a quarter of the batch; two 64-64 tanh
MLPs):

- ``num_envs`` 16, 64, 256, 1024, 4096 at 128 steps, one seed;
- ``num_steps`` (the rollout length) 16, 64, 128, 256, 1024 with 16 envs, one seed;
- ``seeds`` 1, 4, 16, 64 of ``PPOConfig()``'s 4 envs × 128 steps, vmapped
  (``jit(vmap(...))``; one seed is plain ``jit``, as a single run is).

Each point runs in a fresh process (``--worker``), so its peak RSS is its own. There
the loop (the trainer's update in a ``fori_loop``, ``_speed.update_loop``) and the
random-action ceiling of the same shape (``_speed.random_action_ceiling``) are compiled
(timed apart), the number of updates is calibrated so that a call of the loop takes
about ``--target-s`` seconds, and loop and ceiling then simulate the same env steps in
``--repeats`` alternating calls; medians. steps/s counts env steps (seeds × envs × steps
per update); ratio = PPO / ceiling.

Memory, two measures:

- **compiled** — XLA's memory analysis of the compiled update loop
  (``jax.jit(f).lower(...).compile().memory_analysis()``): argument + output + temp
  bytes. Arguments and outputs are the training state (parameters, Adam moments, the
  envs); temp is everything an update holds at once — the stored rollout, the GAE
  targets, a minibatch's activations and gradients. It is exact for the program and
  independent of how many updates run.
- **peak RSS** — ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` of the worker process at
  the end: Python, jax, XLA's compiler and its code, the buffers. The RSS after start-up
  (imports and backend, before compiling) is reported too; the difference is what
  compiling and running this point cost the process.

``--quick`` (two small points per axis, short calls, one repeat) measures in this
process instead, so its RSS column is this process's high-water mark so far.

    python benchmarks/scaling.py           # ~15 minutes on 2 loaded CPU cores
    python benchmarks/scaling.py --quick   # a smoke test, under a minute
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import subprocess
import sys
import time

import _speed  # benchmarks/ is on sys.path
import jax
import numpy as np
from estimators import machine

import pgjax
from pgjax import output
from pgjax.algos import ppo

ENV = "CartPole-v1"
MiB = 2**20


@dataclasses.dataclass(frozen=True)
class Axis:
    name: str  # the field varied: num_envs, num_steps or seeds
    values: tuple[int, ...]
    base: dict  # the other two at their base values


AXES = (
    Axis("num_envs", (16, 64, 256, 1024, 4096), {"num_steps": 128, "seeds": 1}),
    Axis("num_steps", (16, 64, 128, 256, 1024), {"num_envs": 16, "seeds": 1}),
    Axis("seeds", (1, 4, 16, 64), {"num_envs": 4, "num_steps": 128}),
)
QUICK_AXES = (
    Axis("num_envs", (16, 64), {"num_steps": 16, "seeds": 1}),
    Axis("num_steps", (16, 64), {"num_envs": 16, "seeds": 1}),
    Axis("seeds", (1, 2), {"num_envs": 16, "num_steps": 16}),
)


def points(axes) -> list[dict]:
    """Every distinct (num_envs, num_steps, seeds) of the axes, in order."""
    out = []
    for axis in axes:
        for value in axis.values:
            point = {**axis.base, axis.name: value}
            point = {k: point[k] for k in ("num_envs", "num_steps", "seeds")}
            if point not in out:
                out.append(point)
    return out


def ppo_config(num_envs: int, num_steps: int) -> ppo.PPOConfig:
    # total_timesteps sets only the learning-rate schedule's length here
    return ppo.PPOConfig(
        num_envs=num_envs, num_steps=num_steps, total_timesteps=max(500_000, num_envs * num_steps)
    )


def measure(point: dict, target_s: float, repeats: int) -> dict:
    """One point: compile, calibrate, PPO and ceiling alternating, memory."""
    rss_start = _speed.peak_rss_bytes()
    num_envs, num_steps, seeds = point["num_envs"], point["num_steps"], point["seeds"]
    env, env_params = pgjax.envs.make(ENV)
    trainer = ppo.make_train(ppo_config(num_envs, num_steps), env, env_params)
    loop = _speed.update_loop(trainer)
    ceiling = _speed.random_action_ceiling(env, env_params, num_envs, num_steps)
    keys = jax.random.split(jax.random.key(0), seeds)
    ceiling_key = jax.random.key(1)
    if seeds == 1:
        state = jax.jit(trainer.init)(keys[0])
    else:
        loop = jax.vmap(loop, in_axes=(0, None))
        ceiling = jax.vmap(ceiling, in_axes=(0, None))
        state = jax.jit(jax.vmap(trainer.init))(keys)
        ceiling_key = jax.random.split(ceiling_key, seeds)
    start = time.perf_counter()
    loop = jax.jit(loop).lower(state, 1).compile()
    compile_s = time.perf_counter() - start
    ceiling = jax.jit(ceiling).lower(ceiling_key, 1).compile()
    updates = _speed.calibrate(loop, lambda n: (state, n), target_s)
    times = _speed.alternate(
        {"ppo": (loop, (state, updates)), "ceiling": (ceiling, (ceiling_key, updates))}, repeats
    )
    steps = seeds * updates * trainer.steps_per_update
    ppo_s, ceiling_s = _speed.median(times["ppo"]), _speed.median(times["ceiling"])
    return {
        **point,
        "batch": seeds * trainer.steps_per_update,
        "updates": updates,
        "steps": steps,
        "compile_s": compile_s,
        "ppo_s": ppo_s,
        "ceiling_s": ceiling_s,
        "ms_per_update": 1e3 * ppo_s / updates,
        "ppo_steps_per_s": steps / ppo_s,
        "ceiling_steps_per_s": steps / ceiling_s,
        "ratio": ceiling_s / ppo_s,
        "samples": times,
        "memory": _speed.compiled_memory(loop),
        "ceiling_memory": _speed.compiled_memory(ceiling),
        "rss_start": rss_start,
        "rss_peak": _speed.peak_rss_bytes(),
    }


def measure_in_fresh_process(point: dict, target_s: float, repeats: int) -> dict:
    done = subprocess.run(
        [
            sys.executable,
            os.path.abspath(__file__),
            "--worker",
            json.dumps(point),
            "--target-s",
            str(target_s),
            "--repeats",
            str(repeats),
        ],
        capture_output=True,
        text=True,
        env=os.environ,
    )
    if done.returncode != 0:
        raise RuntimeError(f"worker for {point} failed ({done.returncode}):\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def axis_rows(rows: list[dict], axis: dict) -> list[dict]:
    """The measured points of one axis (an :class:`Axis` as a dict), in its order."""

    def at(value):
        point = {**axis["base"], axis["name"]: value}
        return next(r for r in rows if all(r[k] == v for k, v in point.items()))

    return [at(value) for value in axis["values"]]


def growth(rows: list[dict], axis: dict) -> list[dict]:
    """Each step along one axis: how much throughput and compiled memory grew."""
    on_axis = axis_rows(rows, axis)
    return [
        {
            "from": a[axis["name"]],
            "to": b[axis["name"]],
            "ppo_gain": b["ppo_steps_per_s"] / a["ppo_steps_per_s"],
            "ceiling_gain": b["ceiling_steps_per_s"] / a["ceiling_steps_per_s"],
            "memory_gain": b["memory"]["total"] / a["memory"]["total"],
        }
        for a, b in itertools.pairwise(on_axis)
    ]


def memory_per_step(rows: list[dict]) -> dict | None:
    """Least-squares line compiled bytes = a + b · (env steps held per update); None
    with fewer than two batch sizes."""
    if len({r["batch"] for r in rows}) < 2:
        return None
    x = np.array([r["batch"] for r in rows], np.float64)
    y = np.array([r["memory"]["total"] for r in rows], np.float64)
    slope, intercept = np.polyfit(x, y, 1)
    return {"bytes_per_env_step": float(slope), "fixed_bytes": float(intercept)}


def print_table(results: dict) -> None:
    header = (
        f"{'axis':<10}{'envs':>6}{'steps':>6}{'seeds':>6}{'batch':>9}{'updates':>8}"
        f"{'ms/upd':>9}{'PPO steps/s':>13}{'ceiling st/s':>14}{'ratio':>7}"
        f"{'compile s':>10}{'compiled MiB':>13}{'temp MiB':>9}{'RSS MiB':>9}"
    )
    print(header)
    print("-" * len(header))
    for axis in results["axes"]:
        for r in axis_rows(results["rows"], axis):
            m = r["memory"]
            print(
                f"{axis['name']:<10}{r['num_envs']:>6}{r['num_steps']:>6}{r['seeds']:>6}"
                f"{r['batch']:>9,}{r['updates']:>8,}{r['ms_per_update']:>9.2f}"
                f"{r['ppo_steps_per_s']:>13,.0f}{r['ceiling_steps_per_s']:>14,.0f}"
                f"{r['ratio']:>7.0%}{r['compile_s']:>10.1f}{m['total'] / MiB:>13.2f}"
                f"{m['temp'] / MiB:>9.2f}{r['rss_peak'] / MiB:>9.0f}"
            )
    print(
        f"(batch: env steps per update, seeds × envs × steps; compiled: argument + output "
        f"+ temp bytes of the compiled update loop; RSS: peak resident set of "
        f"{results['rss_scope']})"
    )
    for axis in results["axes"]:
        steps = ", ".join(
            f"{g['from']}→{g['to']}: PPO ×{g['ppo_gain']:.2f}, ceiling "
            f"×{g['ceiling_gain']:.2f}, memory ×{g['memory_gain']:.2f}"
            for g in axis["growth"]
        )
        print(f"{axis['name']}: {steps}")
    fit = results["memory_fit"]
    if fit is None:
        return
    print(
        f"compiled memory ≈ {fit['fixed_bytes'] / MiB:.2f} MiB + "
        f"{fit['bytes_per_env_step']:.0f} bytes × env steps per update (least squares over "
        "all points)"
    )


def plot(results: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes_info = results["axes"]
    fig, grid = plt.subplots(2, len(axes_info), figsize=(4.6 * len(axes_info), 7.2), squeeze=False)
    for column, axis in enumerate(axes_info):
        rows = axis_rows(results["rows"], axis)
        x = [r[axis["name"]] for r in rows]
        top, bottom = grid[0, column], grid[1, column]
        top.plot(x, [r["ppo_steps_per_s"] for r in rows], "o-", label="PPO")
        top.plot(
            x,
            [r["ceiling_steps_per_s"] for r in rows],
            "s--",
            color="tab:gray",
            label="env ceiling (random actions)",
        )
        top.set_ylabel("env steps / s")
        bottom.plot(
            x,
            [r["memory"]["total"] / MiB for r in rows],
            "o-",
            label="compiled: argument + output + temp",
        )
        bottom.plot(
            x, [r["memory"]["temp"] / MiB for r in rows], "^:", label="compiled: temp alone"
        )
        bottom.plot(
            x, [r["rss_peak"] / MiB for r in rows], "s--", color="tab:red", label="process peak RSS"
        )
        bottom.plot(
            x,
            [(r["rss_peak"] - r["rss_start"]) / MiB for r in rows],
            "d-.",
            color="tab:purple",
            label="peak RSS − RSS after start-up",
        )
        bottom.set_ylabel("MiB")
        others = ", ".join(f"{k} {v}" for k, v in axis["base"].items())
        for ax in (top, bottom):
            ax.set_xscale("log", base=2)
            ax.set_yscale("log")
            ax.set_xlabel(f"{axis['name']} ({others})")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
    info = results["machine"]
    fig.suptitle(
        f"PPO on {ENV}: throughput and memory — {info['cpu']}, {info['cores']} "
        f"cores, jax {info['jax']}",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="two small points per axis, 0.1 s calls, 1 repeat, measured in "
        "this process: a smoke test",
    )
    parser.add_argument(
        "--repeats", type=int, default=3, help="alternating calls per point (default: %(default)s)"
    )
    parser.add_argument(
        "--target-s",
        type=float,
        default=1.0,
        help="seconds per timed PPO call (default: %(default)s)",
    )
    parser.add_argument(
        "--json",
        default="benchmarks/results/scaling.json",
        help="where to write the results (default: %(default)s)",
    )
    parser.add_argument(
        "--plot",
        default="benchmarks/results/scaling.png",
        help="where to draw the figure (default: %(default)s)",
    )
    parser.add_argument("--worker", metavar="POINT", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    output.check_destinations(files=[args.json, args.plot], on_error=parser.error)
    if args.worker:  # one point in this fresh process, one JSON line out
        print(json.dumps(measure(json.loads(args.worker), args.target_s, args.repeats)))
        return
    axes, repeats, target_s = AXES, args.repeats, args.target_s
    run_point = measure_in_fresh_process
    if args.quick:
        axes, repeats, target_s, run_point = QUICK_AXES, 1, 0.1, measure
    info = machine()
    print(
        f"PPO scaling on {ENV} — {info['cpu']}, {info['cores']} cores, jax {info['jax']}; "
        f"load average {_speed.load_average()}"
    )
    results = {
        "machine": info,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "env": ENV,
        "quick": args.quick,
        "repeats": repeats,
        "target_s": target_s,
        "load_average": {"start": _speed.load_average()},
        "rss_scope": (
            "this process so far (--quick)" if args.quick else "a fresh process per point"
        ),
        "axes": [dataclasses.asdict(a) for a in axes],
        "rows": [],
    }
    for point in points(axes):
        row = run_point(point, target_s, repeats)
        results["rows"].append(row)
        print(
            f"  {point}: PPO {row['ppo_steps_per_s']:,.0f} steps/s, ceiling "
            f"{row['ceiling_steps_per_s']:,.0f}, compiled {row['memory']['total'] / MiB:.1f}"
            f" MiB, peak RSS {row['rss_peak'] / MiB:.0f} MiB",
            file=sys.stderr,
        )
    results["load_average"]["end"] = _speed.load_average()
    for axis in results["axes"]:
        axis["growth"] = growth(results["rows"], axis)
    results["memory_fit"] = memory_per_step(results["rows"])
    print_table(results)
    print(
        f"load average (1, 5, 15 min) at start {results['load_average']['start']}, at end "
        f"{results['load_average']['end']}"
    )
    _speed.save(results, args.json, args.plot, lambda path: plot(results, path))


if __name__ == "__main__":
    main()
