"""Training throughput on CartPole-v1: PPO beside rejax, seeds in parallel, time to solve,
and every training loop of pgjax against the speed of its environment.

Measurements 1–4 use ``PPOConfig()`` (the PureJaxRL CartPole settings: 4 envs × 128
steps, 4 epochs × 4 minibatches, two 64-64 tanh MLPs, 500k steps):

1. **pgjax vs rejax, one seed.** rejax's PPO with the same settings runs in its own
   process and virtual environment (``_rejax_ppo.py``; rejax 0.1.3 needs gymnax < 1.0).
   Runs alternate, pgjax, rejax, pgjax, … `--repeats` times each, so drift on a shared
   machine hits both; each run compiles afresh (timed apart) and trains once. Medians
   and the ratio of env steps per second; the final returns show the same task solved.
   Both processes run jax with the same XLA flags: the rejax worker inherits this
   process's environment, including the scheduler flag ``import pgjax`` sets.
2. **Seeds in parallel.** ``jit(vmap(trainer))`` over 8 seeds against 8 sequential runs
   of ``jit(trainer)``, both compiled beforehand, alternating.
3. **Time to solve.** 8 seeds, compile plus run, and from the metrics the update at
   which each seed's mean return over its last 10 updates first reaches 475.
4. **Environment ceiling.** CartPole-v1 alone under the same vmap and scans (4 envs ×
   128 steps, gymnax's auto-reset, uniformly random actions): how close training gets
   to the speed of its environment.
5. **Every loop against its ceiling.** Each algorithm of ``pgjax train`` (``LOOPS``), one
   seed, with the config of its CartPole-v1 task in ``learning.py``, beside the
   random-action ceiling of the same ``num_envs × num_steps`` shape per update
   (``_speed.py``). Both are compiled first (the loop's compilation is timed and
   reported apart); the number of updates is calibrated once so that a call of the loop
   takes about ``--target-s`` seconds, and the loop and its ceiling then simulate the same
   env steps in ``--repeats`` alternating calls. steps/s counts the env steps the loop
   simulates, ``trainer.steps_per_update`` per update (``COUNTED`` says what that is for
   each loop: for REINFORCE and ES/CEM whole 500-step episodes including the steps
   after an episode ended, which are simulated and masked); ratio = loop / ceiling,
   medians of the alternating calls. A bar chart goes to ``--plot``.

Set-up of the rejax environment (the versions that resolve together, pinned):

    python3 -m venv /tmp/rejax_venv
    /tmp/rejax_venv/bin/pip install rejax==0.1.3 gymnax==0.0.9 jax==0.10.2 jaxlib==0.10.2 \\
        flax==0.12.8 optax==0.2.9 distrax==0.1.9

Usage:

    python benchmarks/throughput.py            # full run, ~15 minutes on 2 CPU cores
    python benchmarks/throughput.py --quick    # 40 updates, 1 repeat: a smoke test
    python benchmarks/throughput.py --rejax-python /path/to/python   # another rejax venv
    python benchmarks/throughput.py --parts loops --loops ppo a2c    # part 5, two loops
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time

import _speed  # benchmarks/ is on sys.path
import jax
import numpy as np
from _timing import compile_and_run, run_record, timed_call
from estimators import machine
from learning import TASKS

import pgjax
from pgjax import output
from pgjax.algos import ppo

ENV = "CartPole-v1"
SOLVED = 475.0  # CartPole-v1's reward threshold
WINDOW = 10  # updates averaged for "the mean return over the last 10 updates"
NUM_SEEDS = 8
REJAX_WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_rejax_ppo.py")
DEFAULT_REJAX_PYTHON = "/tmp/rejax_venv/bin/python"
PARTS = ("rejax", "seeds", "solve", "ceiling", "loops")  # measurements 1–5

# Part 5: each algorithm of `pgjax train` -> its CartPole-v1 task of learning.py
LOOPS = {
    "ppo": "ppo-cartpole",
    "a2c": "a2c-cartpole",
    "a3c": "a3c-cartpole",
    "impala": "impala-cartpole",
    "trpo": "trpo-cartpole",
    "reinforce": "reinforce-v-cartpole",
    "actor_critic": "td-ac-cartpole",
    "offpolicy_ac": "offpolicy-ac-cartpole",
    "es": "es-cartpole",
    "cem": "cem-cartpole",
    # token generation: the reversal task
    "grpo": "grpo-reversal",
    # continuous actions only: on Pendulum-v1
    "apg": "apg-pendulum",
    "dpg": "dpg-pendulum",
}
# What one update's steps_per_update counts, per loop (the ceiling steps as many)
COUNTED = {
    "ppo": "rollout num_envs × num_steps",
    "a2c": "rollout num_envs × num_steps",
    "a3c": "one worker's rollout per update (workers take turns)",
    "impala": "one actor's rollout per update (actors take turns)",
    "trpo": "rollout num_envs × num_steps",
    "reinforce": "num_envs episodes × 500 steps, masked steps after an episode's end included",
    "actor_critic": "rollout num_envs × num_steps (online: 1 step)",
    "offpolicy_ac": "rollout num_envs × num_steps (replay gradient steps not counted)",
    "es": "population × 500 steps, masked steps included; the mean policy's own 500-step "
    "evaluation per generation is run but not counted",
    "cem": "population × 500 steps, masked steps included; the mean policy's own 500-step "
    "evaluation per generation is run but not counted",
    "grpo": "num_envs completions × 8 tokens, masked steps after a completion's end included",
    "apg": "num_envs unrolls × H = 50 steps, differentiated through (backward pass not counted)",
    "dpg": "rollout num_envs × num_steps (replay gradient steps not counted)",
}


def rejax_settings(config: ppo.PPOConfig) -> dict:
    """The PPOConfig fields the rejax worker maps onto rejax's PPO, by pgjax's names."""
    if config.network != "mlp" or config.shared_torso:
        raise ValueError("the rejax comparison needs two separate MLPs")
    fields = (
        "num_envs",
        "num_steps",
        "update_epochs",
        "num_minibatches",
        "learning_rate",
        "anneal_lr",
        "gamma",
        "gae_lambda",
        "clip_eps",
        "clip_value",
        "ent_coef",
        "vf_coef",
        "max_grad_norm",
        "normalize_advantages",
        "hidden",
        "activation",
    )
    return {
        "env": ENV,
        "total_timesteps": config.num_updates * config.batch_size,
        **{name: getattr(config, name) for name in fields},
    }


def final_return(episode_return) -> float:
    """Mean return of the episodes completed in the last WINDOW updates."""
    return float(np.nanmean(np.asarray(episode_return)[..., -WINDOW:]))


def pgjax_run(config: ppo.PPOConfig, env, env_params, seed: int) -> dict:
    """One fresh compile and one single-seed training run."""
    trainer = ppo.make_train(config, env, env_params)
    (_, metrics), compile_s, run_s = compile_and_run(trainer, jax.random.key(seed))
    return run_record(
        f"pgjax {pgjax.__version__}",
        seed,
        trainer.num_updates * trainer.steps_per_update,
        compile_s,
        run_s,
        final_return(metrics["episode_return"]),
    )


def rejax_run(python: str, settings: dict, seed: int) -> dict:
    """The same, by the rejax worker in its own process (and virtual environment)."""
    done = subprocess.run(
        [python, REJAX_WORKER, "--settings", json.dumps(settings), "--seed", str(seed)],
        capture_output=True,
        text=True,
        env=os.environ,  # XLA_FLAGS as pgjax set them
    )
    if done.returncode != 0:
        raise RuntimeError(f"rejax worker failed ({done.returncode}):\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def side_by_side(config, env, env_params, repeats: int, rejax_python: str | None) -> dict:
    settings = rejax_settings(config)
    runs = {"pgjax": [], "rejax": []}
    for seed in range(repeats):
        runs["pgjax"].append(pgjax_run(config, env, env_params, seed))
        if rejax_python:
            runs["rejax"].append(rejax_run(rejax_python, settings, seed))
    out = {
        "settings": settings,
        "runs": runs,
        "median": {name: medians(rows) for name, rows in runs.items() if rows},
    }
    if rejax_python:
        out["ratio_steps_per_s"] = (
            out["median"]["pgjax"]["steps_per_s"] / out["median"]["rejax"]["steps_per_s"]
        )
        out["pair_ratios"] = [
            p["steps_per_s"] / r["steps_per_s"]
            for p, r in zip(runs["pgjax"], runs["rejax"], strict=True)
        ]
    return out


def medians(rows: list[dict]) -> dict:
    keys = ("compile_s", "run_s", "steps_per_s", "final_return")
    return {
        "library": rows[0]["library"],
        **{k: statistics.median(r[k] for r in rows) for k in keys},
        "solved_runs": sum(r["final_return"] >= SOLVED for r in rows),
        "runs": len(rows),
    }


def seeds_in_parallel(config, env, env_params, repeats: int) -> dict:
    trainer = ppo.make_train(config, env, env_params)
    keys = jax.random.split(jax.random.key(0), NUM_SEEDS)
    vmapped = jax.jit(jax.vmap(trainer)).lower(keys).compile()
    single = jax.jit(trainer).lower(keys[0]).compile()
    parallel_s, sequential_s = [], []
    for _ in range(repeats):
        parallel_s.append(timed_call(vmapped, keys)[1])
        sequential_s.append(sum(timed_call(single, key)[1] for key in keys))
    steps = NUM_SEEDS * trainer.num_updates * trainer.steps_per_update
    parallel, sequential = statistics.median(parallel_s), statistics.median(sequential_s)
    return {
        "seeds": NUM_SEEDS,
        "steps": steps,
        "parallel_s": parallel,
        "sequential_s": sequential,
        "parallel_steps_per_s": steps / parallel,
        "sequential_steps_per_s": steps / sequential,
        "speedup": sequential / parallel,
        "samples": {"parallel_s": parallel_s, "sequential_s": sequential_s},
    }


def first_solved(returns: np.ndarray) -> int | None:
    """First update whose mean return over the last WINDOW updates is ≥ SOLVED."""
    for update in range(WINDOW - 1, len(returns)):
        window = returns[update - WINDOW + 1 : update + 1]
        if np.any(np.isfinite(window)) and np.nanmean(window) >= SOLVED:
            return update
    return None


def time_to_solve(config, env, env_params) -> dict:
    trainer = ppo.make_train(config, env, env_params)
    keys = jax.random.split(jax.random.key(1), NUM_SEEDS)
    (_, metrics), compile_s, run_s = compile_and_run(jax.vmap(trainer), keys)
    returns = np.asarray(metrics["episode_return"])
    per_seed = [first_solved(r) for r in returns]

    def at(update):
        if update is None:
            return None
        done = update + 1
        return {
            "update": done,
            "env_steps": done * trainer.steps_per_update,
            "wall_s_estimate": compile_s + run_s * done / trainer.num_updates,
        }

    return {
        "seeds": NUM_SEEDS,
        "compile_s": compile_s,
        "run_s": run_s,
        "total_s": compile_s + run_s,
        "num_updates": trainer.num_updates,
        "final_return": [final_return(r) for r in returns],
        "per_seed": [at(u) for u in per_seed],
        "all_seeds": at(None if None in per_seed else max(per_seed)),
        "seed_mean": at(first_solved(np.nanmean(returns, axis=0))),
    }


def env_ceiling(config, env, env_params, repeats: int) -> dict:
    steps = config.num_updates * config.batch_size
    run = _speed.random_action_ceiling(env, env_params, config.num_envs, config.num_steps)
    keys = jax.random.split(jax.random.key(2), NUM_SEEDS)
    out = {}
    for name, fn, arg, seeds in (
        ("one_seed", run, keys[0], 1),
        ("seeds", jax.vmap(run, in_axes=(0, None)), keys, NUM_SEEDS),
    ):
        compiled = jax.jit(fn).lower(arg, config.num_updates).compile()
        seconds = statistics.median(
            timed_call(compiled, arg, config.num_updates)[1] for _ in range(repeats)
        )
        out[name] = {"seeds": seeds, "run_s": seconds, "steps_per_s": seeds * steps / seconds}
    return out


def loop_against_ceiling(algo: str, repeats: int, target_s: float) -> dict:
    """Part 5 for one loop: compile, calibrate, then loop and ceiling alternating."""
    task = TASKS[LOOPS[algo]]
    env, env_params = pgjax.envs.make(task.env)
    trainer = task.algo.make_train(task.config, env, env_params)
    num_envs, num_steps = _speed.rollout_shape(task.config, trainer)
    state = jax.jit(trainer.init)(jax.random.key(0))
    start = time.perf_counter()
    loop = jax.jit(_speed.update_loop(trainer)).lower(state, 1).compile()
    compile_s = time.perf_counter() - start
    key = jax.random.key(1)
    ceiling = (
        jax.jit(_speed.random_action_ceiling(env, env_params, num_envs, num_steps))
        .lower(key, 1)
        .compile()
    )
    updates = _speed.calibrate(loop, lambda n: (state, n), target_s)
    times = _speed.alternate(
        {"loop": (loop, (state, updates)), "ceiling": (ceiling, (key, updates))}, repeats
    )
    steps = updates * trainer.steps_per_update
    loop_s, ceiling_s = _speed.median(times["loop"]), _speed.median(times["ceiling"])
    return {
        "algo": algo,
        "task": LOOPS[algo],
        "env": task.env,
        "config": dataclasses.asdict(task.config),
        "num_envs": num_envs,
        "num_steps": num_steps,
        "steps_per_update": trainer.steps_per_update,
        "counted": COUNTED[algo],
        "compile_s": compile_s,
        "updates": updates,
        "steps": steps,
        "loop_s": loop_s,
        "ceiling_s": ceiling_s,
        "ms_per_update": 1e3 * loop_s / updates,
        "loop_steps_per_s": steps / loop_s,
        "ceiling_steps_per_s": steps / ceiling_s,
        "ratio": ceiling_s / loop_s,
        "pair_ratios": [c / t for t, c in zip(times["loop"], times["ceiling"], strict=True)],
        "samples": times,
    }


def every_loop(algos, repeats: int, target_s: float) -> dict:
    rows = []
    for algo in algos:
        rows.append(loop_against_ceiling(algo, repeats, target_s))
        r = rows[-1]
        print(
            f"   {algo}: {r['loop_steps_per_s']:,.0f} steps/s, ceiling "
            f"{r['ceiling_steps_per_s']:,.0f} ({r['ratio']:.0%})",
            file=sys.stderr,
        )
    return {"target_s": target_s, "repeats": repeats, "rows": rows}


def print_side_by_side(sbs: dict, results: dict) -> None:
    print(
        f"\n1. One seed, {sbs['settings']['total_timesteps']:,} env steps, median of "
        f"{results['repeats']} alternating runs"
    )
    print(
        f"   {'':<16}{'steps/s':>11}{'compile s':>11}{'run s':>9}{'final return':>14}{'solved':>9}"
    )
    for m in sbs["median"].values():
        print(
            f"   {m['library']:<16}{m['steps_per_s']:>11,.0f}{m['compile_s']:>11.1f}"
            f"{m['run_s']:>9.2f}{m['final_return']:>14.1f}"
            f"{m['solved_runs']:>6}/{m['runs']}"
        )
    if "ratio_steps_per_s" in sbs:
        pairs = ", ".join(f"{r:.2f}" for r in sbs["pair_ratios"])
        print(f"   pgjax / rejax steps/s: {sbs['ratio_steps_per_s']:.2f}× (run by run: {pairs})")
    else:
        print(f"   rejax skipped: {results['rejax_skipped']}")
    print(
        f"   (final return: pgjax, completed training episodes of the last {WINDOW} updates;"
        f" rejax, 128 evaluation episodes of the final policy; solved: ≥ {SOLVED:.0f})"
    )


def print_seeds_in_parallel(par: dict) -> None:
    print(f"\n2. {par['seeds']} seeds, compile excluded")
    for label, kind in (
        ("jit(vmap(trainer))", "parallel"),
        (f"{par['seeds']} × jit(trainer)", "sequential"),
    ):
        print(
            f"   {label:<22} {par[kind + '_s']:8.2f} s {par[kind + '_steps_per_s']:>11,.0f} steps/s"
        )
    print(f"   speed-up of vmap: {par['speedup']:.2f}× (target ≥ 1.5×)")


def print_time_to_solve(solve: dict) -> None:
    print(
        f"\n3. Time to solve, {solve['seeds']} seeds vmapped (mean return over the last "
        f"{WINDOW} updates ≥ {SOLVED:.0f})"
    )
    print(
        f"   compile {solve['compile_s']:.1f} s + run {solve['run_s']:.1f} s "
        f"({solve['num_updates']} updates) = {solve['total_s']:.1f} s wall"
    )
    for seed, at in enumerate(solve["per_seed"]):
        where = (
            f"update {at['update']:4d}, {at['env_steps']:>8,} env steps, "
            f"~{at['wall_s_estimate']:.1f} s wall"
            if at
            else "not solved"
        )
        print(f"   seed {seed}: {where}   (final return {solve['final_return'][seed]:.1f})")
    for label, key in (("every seed solved", "all_seeds"), ("mean of the seeds", "seed_mean")):
        at = solve[key]
        where = (
            f"update {at['update']}, {at['env_steps']:,} env steps, ~"
            f"{at['wall_s_estimate']:.1f} s wall incl. compile"
            if at
            else "not reached"
        )
        print(f"   {label}: {where}")


def print_env_ceiling(ceiling: dict, results: dict) -> None:
    print("\n4. Environment ceiling: CartPole-v1 with random actions, same vmap and scans")
    training = {
        "one_seed": results.get("side_by_side", {}).get("median", {}).get("pgjax"),
        "seeds": results.get("seeds_in_parallel"),
    }
    for key, train in (
        ("one_seed", training["one_seed"] and training["one_seed"]["steps_per_s"]),
        ("seeds", training["seeds"] and training["seeds"]["parallel_steps_per_s"]),
    ):
        c = ceiling[key]
        versus = (
            f"; training {train:>9,.0f} steps/s = {train / c['steps_per_s']:.0%} of it"
            if train
            else ""
        )
        print(
            f"   {c['seeds']} seed{'s' if c['seeds'] > 1 else ' '}   env alone "
            f"{c['steps_per_s']:>11,.0f} steps/s{versus}"
        )


def print_every_loop(loops: dict) -> None:
    print(
        f"\n5. Every loop against its env ceiling, one seed, CartPole-v1: medians of "
        f"{loops['repeats']} alternating calls of ~{loops['target_s']:g} s, compile excluded"
    )
    header = (
        f"   {'loop':<13}{'envs × steps':>13}{'updates':>9}{'ms/update':>11}"
        f"{'loop steps/s':>14}{'ceiling steps/s':>17}{'ratio':>7}{'compile s':>11}"
    )
    print(header)
    print("   " + "-" * (len(header) - 3))
    for r in loops["rows"]:
        shape = f"{r['num_envs']} × {r['num_steps']}"
        print(
            f"   {r['algo']:<13}{shape:>13}{r['updates']:>9,}{r['ms_per_update']:>11.3f}"
            f"{r['loop_steps_per_s']:>14,.0f}{r['ceiling_steps_per_s']:>17,.0f}"
            f"{r['ratio']:>7.0%}{r['compile_s']:>11.1f}"
        )
    print("   steps counted per update (the ceiling steps as many, random actions):")
    for r in loops["rows"]:
        print(f"     {r['algo']:<13}{r['counted']}")


def plot_every_loop(loops: dict, info: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = loops["rows"]
    y = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(8, 0.55 * len(rows) + 2.0))
    ax.barh(
        y - 0.2,
        [r["ceiling_steps_per_s"] for r in rows],
        0.4,
        color="tab:gray",
        label="env ceiling (random actions, same envs × steps)",
    )
    ax.barh(
        y + 0.2, [r["loop_steps_per_s"] for r in rows], 0.4, color="tab:blue", label="training loop"
    )
    for i, r in enumerate(rows):
        ax.text(r["loop_steps_per_s"] * 1.08, i + 0.2, f"{r['ratio']:.0%}", va="center", fontsize=8)
    ax.set_yticks(y, [f"{r['algo']} ({r['num_envs']}×{r['num_steps']})" for r in rows])
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("env steps / s (log scale); label: loop / ceiling")
    ax.set_title(
        f"pgjax training loops on CartPole-v1, one seed\n{info['cpu']}, "
        f"{info['cores']} cores, jax {info['jax']}",
        fontsize=9,
    )
    ax.set_xlim(right=max(max(r["loop_steps_per_s"], r["ceiling_steps_per_s"]) for r in rows) * 2)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="40 updates, 1 repeat, ~0.1 s calls: a smoke test, not a measurement",
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="alternating runs per measurement (default: %(default)s)",
    )
    parser.add_argument(
        "--parts",
        nargs="+",
        choices=PARTS,
        default=list(PARTS),
        help="which measurements: 1 rejax (pgjax vs rejax), 2 seeds, 3 solve, "
        "4 ceiling, 5 loops (default: all)",
    )
    parser.add_argument(
        "--loops",
        nargs="+",
        choices=list(LOOPS),
        default=list(LOOPS),
        help="the training loops of part 5 (default: all)",
    )
    parser.add_argument(
        "--target-s",
        type=float,
        default=1.5,
        help="seconds per timed call of a loop in part 5 (default: %(default)s; --quick: 0.1)",
    )
    parser.add_argument(
        "--rejax-python",
        default=(DEFAULT_REJAX_PYTHON if os.path.exists(DEFAULT_REJAX_PYTHON) else None),
        help="python of a virtual environment with rejax "
        "(default: %(default)s; rejax is skipped without one)",
    )
    parser.add_argument(
        "--json",
        default="benchmarks/results/throughput.json",
        help="where to write the results (default: %(default)s)",
    )
    parser.add_argument(
        "--plot",
        default="benchmarks/results/throughput.png",
        help="bar chart of part 5 (default: %(default)s)",
    )
    args = parser.parse_args(argv)
    output.check_destinations(files=[args.json, args.plot], on_error=parser.error)
    config = ppo.PPOConfig()
    repeats, target_s = args.repeats, args.target_s
    if args.quick:
        config = dataclasses.replace(config, total_timesteps=40 * config.batch_size)
        repeats, target_s = 1, 0.1
    env, env_params = pgjax.envs.make(ENV)
    info = machine()
    print(
        f"Training throughput on {ENV} — {info['cpu']}, {info['cores']} cores, jax "
        f"{info['jax']}, {info['device']}; load average {_speed.load_average()}"
    )
    results = {
        "machine": info,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "load_average": {"start": _speed.load_average()},
        "quick": args.quick,
        "repeats": repeats,
        "parts": args.parts,
        "config": dataclasses.asdict(config),
    }
    if "rejax" in args.parts and not args.rejax_python:
        results["rejax_skipped"] = (
            f"no rejax python given and {DEFAULT_REJAX_PYTHON} not "
            "found; set one up as this script's docstring says"
        )
        print(f"Skipping rejax: {results['rejax_skipped']}", file=sys.stderr)
    if "ceiling" in args.parts:
        results["env_ceiling"] = env_ceiling(config, env, env_params, repeats)
    if "rejax" in args.parts:
        results["side_by_side"] = side_by_side(config, env, env_params, repeats, args.rejax_python)
    if "seeds" in args.parts:
        results["seeds_in_parallel"] = seeds_in_parallel(config, env, env_params, repeats)
    if "solve" in args.parts:
        results["time_to_solve"] = time_to_solve(config, env, env_params)
    if "loops" in args.parts:
        results["every_loop"] = every_loop(args.loops, repeats, target_s)
    results["load_average"]["end"] = _speed.load_average()
    for key, show in (
        ("side_by_side", lambda r: print_side_by_side(r, results)),
        ("seeds_in_parallel", print_seeds_in_parallel),
        ("time_to_solve", print_time_to_solve),
        ("env_ceiling", lambda r: print_env_ceiling(r, results)),
        ("every_loop", print_every_loop),
    ):
        if key in results:
            show(results[key])
    print(
        f"\nload average (1, 5, 15 min) at start {results['load_average']['start']}, "
        f"at end {results['load_average']['end']}"
    )
    output.write_json(args.json, results)
    print(f"wrote {args.json}")
    if "every_loop" in results:
        plot_every_loop(results["every_loop"], info, args.plot)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
