"""PPO training throughput on CartPole-v1: pgjax beside rejax, seeds in parallel, time to solve.

Four measurements, all with ``PPOConfig()`` (the PureJaxRL CartPole settings: 4 envs ×
128 steps, 4 epochs × 4 minibatches, two 64-64 tanh MLPs, 500k steps):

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

Set-up of the rejax environment (the versions that resolve together, pinned):

    python3 -m venv /tmp/rejax_venv
    /tmp/rejax_venv/bin/pip install rejax==0.1.3 gymnax==0.0.9 jax==0.10.2 jaxlib==0.10.2 \\
        flax==0.12.8 optax==0.2.9 distrax==0.1.9

Usage:

    python benchmarks/throughput.py            # full run, ~10 minutes on 2 CPU cores
    python benchmarks/throughput.py --quick    # 40 updates, 1 repeat: a smoke test
    python benchmarks/throughput.py --rejax-python /path/to/python   # another rejax venv
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
from _timing import compile_and_run, run_record, timed_call  # benchmarks/ is on sys.path
from estimators import machine

import pgjax
from pgjax.algos import ppo, rollout

ENV = "CartPole-v1"
SOLVED = 475.0  # CartPole-v1's reward threshold
WINDOW = 10  # updates averaged for "the mean return over the last 10 updates"
NUM_SEEDS = 8
REJAX_WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_rejax_ppo.py")
DEFAULT_REJAX_PYTHON = "/tmp/rejax_venv/bin/python"


def rejax_settings(config: ppo.PPOConfig) -> dict:
    """The PPOConfig fields the rejax worker maps onto rejax's PPO, by pgjax's names."""
    if config.network != "mlp" or config.shared_torso:
        raise ValueError("the rejax comparison needs two separate MLPs")
    fields = ("num_envs", "num_steps", "update_epochs", "num_minibatches", "learning_rate",
              "anneal_lr", "gamma", "gae_lambda", "clip_eps", "clip_value", "ent_coef",
              "vf_coef", "max_grad_norm", "normalize_advantages", "hidden", "activation")
    return {"env": ENV, "total_timesteps": config.num_updates * config.batch_size,
            **{name: getattr(config, name) for name in fields}}


def final_return(episode_return) -> float:
    """Mean return of the episodes completed in the last WINDOW updates."""
    return float(np.nanmean(np.asarray(episode_return)[..., -WINDOW:]))


def pgjax_run(config: ppo.PPOConfig, env, env_params, seed: int) -> dict:
    """One fresh compile and one single-seed training run."""
    trainer = ppo.make_train(config, env, env_params)
    (_, metrics), compile_s, run_s = compile_and_run(trainer, jax.random.key(seed))
    return run_record(f"pgjax {pgjax.__version__}", seed,
                      trainer.num_updates * trainer.steps_per_update, compile_s, run_s,
                      final_return(metrics["episode_return"]))


def rejax_run(python: str, settings: dict, seed: int) -> dict:
    """The same, by the rejax worker in its own process (and virtual environment)."""
    done = subprocess.run(
        [python, REJAX_WORKER, "--settings", json.dumps(settings), "--seed", str(seed)],
        capture_output=True, text=True, env=os.environ,  # XLA_FLAGS as pgjax set them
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
    out = {"settings": settings, "runs": runs,
           "median": {name: medians(rows) for name, rows in runs.items() if rows}}
    if rejax_python:
        out["ratio_steps_per_s"] = (out["median"]["pgjax"]["steps_per_s"]
                                    / out["median"]["rejax"]["steps_per_s"])
        out["pair_ratios"] = [p["steps_per_s"] / r["steps_per_s"]
                              for p, r in zip(runs["pgjax"], runs["rejax"], strict=True)]
    return out


def medians(rows: list[dict]) -> dict:
    keys = ("compile_s", "run_s", "steps_per_s", "final_return")
    return {"library": rows[0]["library"],
            **{k: statistics.median(r[k] for r in rows) for k in keys},
            "solved_runs": sum(r["final_return"] >= SOLVED for r in rows), "runs": len(rows)}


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
    return {"seeds": NUM_SEEDS, "steps": steps, "parallel_s": parallel,
            "sequential_s": sequential, "parallel_steps_per_s": steps / parallel,
            "sequential_steps_per_s": steps / sequential, "speedup": sequential / parallel,
            "samples": {"parallel_s": parallel_s, "sequential_s": sequential_s}}


def first_solved(returns: np.ndarray) -> int | None:
    """First update whose mean return over the last WINDOW updates is ≥ SOLVED."""
    for update in range(WINDOW - 1, len(returns)):
        window = returns[update - WINDOW + 1:update + 1]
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
        return {"update": done, "env_steps": done * trainer.steps_per_update,
                "wall_s_estimate": compile_s + run_s * done / trainer.num_updates}

    return {"seeds": NUM_SEEDS, "compile_s": compile_s, "run_s": run_s,
            "total_s": compile_s + run_s, "num_updates": trainer.num_updates,
            "final_return": [final_return(r) for r in returns],
            "per_seed": [at(u) for u in per_seed],
            "all_seeds": at(None if None in per_seed else max(per_seed)),
            "seed_mean": at(first_solved(np.nanmean(returns, axis=0)))}


def random_action_env(config, env, env_params, num_updates: int):
    """`seed -> total reward` stepping `env` like the training loop, actions at random."""
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))
    num_actions = env.action_space(env_params).n

    def env_step(carry, key):
        env_state, total = carry
        action_key, step_key = jax.random.split(key)
        actions = jax.random.randint(action_key, (config.num_envs,), 0, num_actions)
        _, env_state, reward, *_ = step(jax.random.split(step_key, config.num_envs), env_state,
                                        actions, env_params)
        return (env_state, total + jnp.sum(reward)), None

    def one_rollout(carry, key):
        return jax.lax.scan(env_step, carry, jax.random.split(key, config.num_steps))[0], None

    def run(key):
        reset_key, key = jax.random.split(key)
        env_state = rollout.reset(reset_key, env, env_params, config.num_envs).env_state
        carry = (env_state, jnp.zeros((), jnp.float32))
        (_, total), _ = jax.lax.scan(one_rollout, carry, jax.random.split(key, num_updates))
        return total

    return run


def env_ceiling(config, env, env_params, repeats: int) -> dict:
    steps = config.num_updates * config.batch_size
    run = random_action_env(config, env, env_params, config.num_updates)
    keys = jax.random.split(jax.random.key(2), NUM_SEEDS)
    out = {}
    for name, fn, arg, seeds in (("one_seed", run, keys[0], 1),
                                 ("seeds", jax.vmap(run), keys, NUM_SEEDS)):
        compiled = jax.jit(fn).lower(arg).compile()
        seconds = statistics.median(timed_call(compiled, arg)[1] for _ in range(repeats))
        out[name] = {"seeds": seeds, "run_s": seconds, "steps_per_s": seeds * steps / seconds}
    return out


def print_table(results: dict) -> None:
    sbs, par, solve, ceiling = (results[k] for k in ("side_by_side", "seeds_in_parallel",
                                                     "time_to_solve", "env_ceiling"))
    print(f"\n1. One seed, {sbs['settings']['total_timesteps']:,} env steps, median of "
          f"{results['repeats']} alternating runs")
    print(f"   {'':<16}{'steps/s':>11}{'compile s':>11}{'run s':>9}{'final return':>14}"
          f"{'solved':>9}")
    for m in sbs["median"].values():
        print(f"   {m['library']:<16}{m['steps_per_s']:>11,.0f}{m['compile_s']:>11.1f}"
              f"{m['run_s']:>9.2f}{m['final_return']:>14.1f}"
              f"{m['solved_runs']:>6}/{m['runs']}")
    if "ratio_steps_per_s" in sbs:
        pairs = ", ".join(f"{r:.2f}" for r in sbs["pair_ratios"])
        print(f"   pgjax / rejax steps/s: {sbs['ratio_steps_per_s']:.2f}× (run by run: {pairs})")
    else:
        print(f"   rejax skipped: {results['rejax_skipped']}")
    print(f"   (final return: pgjax, completed training episodes of the last {WINDOW} updates;"
          f" rejax, 128 evaluation episodes of the final policy; solved: ≥ {SOLVED:.0f})")

    print(f"\n2. {par['seeds']} seeds, compile excluded")
    for label, kind in (("jit(vmap(trainer))", "parallel"),
                        (f"{par['seeds']} × jit(trainer)", "sequential")):
        print(f"   {label:<22} {par[kind + '_s']:8.2f} s {par[kind + '_steps_per_s']:>11,.0f}"
              " steps/s")
    print(f"   speed-up of vmap: {par['speedup']:.2f}× (target ≥ 1.5×)")

    print(f"\n3. Time to solve, {solve['seeds']} seeds vmapped (mean return over the last "
          f"{WINDOW} updates ≥ {SOLVED:.0f})")
    print(f"   compile {solve['compile_s']:.1f} s + run {solve['run_s']:.1f} s "
          f"({solve['num_updates']} updates) = {solve['total_s']:.1f} s wall")
    for seed, at in enumerate(solve["per_seed"]):
        where = (f"update {at['update']:4d}, {at['env_steps']:>8,} env steps, "
                 f"~{at['wall_s_estimate']:.1f} s wall" if at else "not solved")
        print(f"   seed {seed}: {where}   (final return {solve['final_return'][seed]:.1f})")
    for label, key in (("every seed solved", "all_seeds"), ("mean of the seeds", "seed_mean")):
        at = solve[key]
        where = (f"update {at['update']}, {at['env_steps']:,} env steps, ~"
                 f"{at['wall_s_estimate']:.1f} s wall incl. compile" if at else "not reached")
        print(f"   {label}: {where}")

    print("\n4. Environment ceiling: CartPole-v1 with random actions, same vmap and scans")
    for key, train in (("one_seed", sbs["median"]["pgjax"]["steps_per_s"]),
                       ("seeds", par["parallel_steps_per_s"])):
        c = ceiling[key]
        print(f"   {c['seeds']} seed{'s' if c['seeds'] > 1 else ' '}   env alone "
              f"{c['steps_per_s']:>11,.0f} steps/s; training {train:>9,.0f} steps/s = "
              f"{train / c['steps_per_s']:.0%} of it")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="40 updates and 1 repeat: a smoke test, not a measurement")
    parser.add_argument("--repeats", type=int, default=3,
                        help="alternating runs per measurement (default: %(default)s)")
    parser.add_argument("--rejax-python", default=(DEFAULT_REJAX_PYTHON if os.path.exists(
        DEFAULT_REJAX_PYTHON) else None), help="python of a virtual environment with rejax "
        "(default: %(default)s; rejax is skipped without one)")
    parser.add_argument("--json", default="benchmarks/results/throughput.json",
                        help="where to write the results (default: %(default)s)")
    args = parser.parse_args(argv)
    config = ppo.PPOConfig()
    repeats = args.repeats
    if args.quick:
        config = dataclasses.replace(config, total_timesteps=40 * config.batch_size)
        repeats = 1
    env, env_params = pgjax.envs.make(ENV)
    info = machine()
    print(f"PPO throughput on {ENV} — {info['cpu']}, {info['cores']} cores, jax {info['jax']}, "
          f"{info['device']}")
    results = {"machine": info, "xla_flags": os.environ.get("XLA_FLAGS", ""),
               "quick": args.quick, "repeats": repeats, "config": dataclasses.asdict(config)}
    if not args.rejax_python:
        results["rejax_skipped"] = (f"no rejax python given and {DEFAULT_REJAX_PYTHON} not "
                                    "found; set one up as this script's docstring says")
        print(f"Skipping rejax: {results['rejax_skipped']}", file=sys.stderr)
    results["env_ceiling"] = env_ceiling(config, env, env_params, repeats)
    results["side_by_side"] = side_by_side(config, env, env_params, repeats, args.rejax_python)
    results["seeds_in_parallel"] = seeds_in_parallel(config, env, env_params, repeats)
    results["time_to_solve"] = time_to_solve(config, env, env_params)
    print_table(results)
    os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(results, f, indent=2)
    print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
