"""Learning results: final returns and time-to-threshold of pgjax's training loops.

Each task trains several seeds at once (``jax.jit(jax.vmap(trainer))``, the seeds laid
over one XLA:CPU device per core as ``pgjax train`` does) and reports,
per seed, the final return — the mean over the completed episodes of the last 10% of
updates — and the env step at which the running mean return (completed episodes of
the last 10,000 env steps, and at least 10 updates) first reached the task's
threshold. A task passes when at least ``need`` of its seeds end at or above the
threshold. Curves of every seed go to a PNG.

The seeds judged are split from ``jax.random.key(0)``. Each task's ``need`` follows by one
rule from its solve count on 16 other seeds (split from key 1, never judged; recorded in
``Task.calibrated`` by ``benchmarks/calibrate_learning.py``):

    p̂ = (s + 1) / (16 + 2)                          Laplace's rule on s of 16 solved
    need = max{k : P(Bin(n, p̂) ≥ k) ≥ 1 − α / T}    n seeds judged, α = 0.05,
                                                     T tasks with s > 0

so that a run of every task with no loop changed fails somewhere with probability at most
5% (Bonferroni) if the rates are p̂: a change that moves a loop's random draws (another
initialisation, a reordered split) gives the judged seeds a fresh draw of the same
algorithm, and the bar must let that pass. A task never solved in calibration, or whose
bar does not measure it (``Task.calibrated`` None), has need 0: it records, it claims
nothing.

    python benchmarks/learning.py                 # every task, 8 seeds (~30 minutes, 2 cores)
    python benchmarks/learning.py --seeds 4 --tasks ppo-breakout a2c-breakout
    python benchmarks/learning.py --tasks ppo-cartpole --seeds 2
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time

import jax
import numpy as np
from estimators import machine  # benchmarks/ is on sys.path when run as a script

import pgjax

if __name__ == "__main__":  # as a script: one XLA:CPU device per core, before gymnax
    pgjax.use_cpu_cores()  # starts JAX's backend (imported, e.g. by throughput.py: as is)

from pgjax import output
from pgjax.algos import (
    a2c,
    a3c,
    actor_critic,
    apg,
    cem,
    dpg,
    es,
    group,
    impala,
    offpolicy_ac,
    ppo,
    reinforce,
    trpo,
)
from pgjax.runs import sharding

FAMILY_ALPHA = 0.05
CALIBRATION_KEY = 1
CALIBRATION_SEEDS = 16


@dataclasses.dataclass(frozen=True)
class Task:
    algo: object  # the algorithm module (make_train)
    config: object
    env: str
    threshold: float
    # of the 16 calibration seeds (key 1), those that ended at or above the threshold;
    # None: the bar does not measure this loop (it records). calibrate_learning.py, 2026-12-22
    calibrated: int | None


TASKS = {
    "ppo-cartpole": Task(ppo, ppo.PPOConfig(total_timesteps=500_000), "CartPole-v1", 475.0, 16),
    "ppo-acrobot": Task(ppo, ppo.PPOConfig(total_timesteps=500_000), "Acrobot-v1", -100.0, 16),
    "ppo-pendulum": Task(
        ppo,
        ppo.PPOConfig(
            total_timesteps=1_000_000,
            num_envs=16,
            num_steps=128,
            update_epochs=10,
            num_minibatches=16,
            learning_rate=1e-3,
            gamma=0.95,
            ent_coef=0.0,
        ),
        "Pendulum-v1",
        -300.0,
        16,
    ),
    "a2c-cartpole": Task(a2c, a2c.A2CConfig(total_timesteps=500_000), "CartPole-v1", 475.0, 16),
    "a3c-cartpole": Task(a3c, a3c.A3CConfig(total_timesteps=500_000), "CartPole-v1", 475.0, 16),
    "a3c-stale8-cartpole": Task(
        a3c, a3c.A3CConfig(total_timesteps=500_000, staleness=8), "CartPole-v1", 475.0, 16
    ),
    # IMPALA with its actors 8 updates behind the learner (A3C's stale8 lag), V-trace at
    # the paper's ρ̄ = c̄ = 1; benchmarks/impala.py compares lags and no correction
    "impala-cartpole": Task(
        impala,
        impala.IMPALAConfig(total_timesteps=500_000, staleness=8),
        "CartPole-v1",
        475.0,
        15,  # calibrate_learning.py, 2026-12-24
    ),
    "trpo-cartpole": Task(trpo, trpo.TRPOConfig(total_timesteps=300_000), "CartPole-v1", 475.0, 13),
    "trpo-pendulum": Task(
        trpo,
        trpo.TRPOConfig(
            total_timesteps=1_000_000, num_steps=512, gamma=0.95, gae_lambda=0.95, max_kl=0.02
        ),
        "Pendulum-v1",
        -300.0,
        16,
    ),
    "reinforce-lsq-cartpole": Task(
        reinforce,
        reinforce.ReinforceConfig(total_timesteps=300_000, baseline="least_squares"),
        "CartPole-v1",
        475.0,
        16,
    ),
    "reinforce-v-cartpole": Task(
        reinforce, reinforce.ReinforceConfig(total_timesteps=500_000), "CartPole-v1", 475.0, 10
    ),
    "qac-cartpole": Task(
        actor_critic,
        actor_critic.ActorCriticVariantConfig(
            actor_weight="q", network="linear", total_timesteps=1_000_000
        ),
        "CartPole-v1",
        40.0,
        16,
    ),
    "td-ac-cartpole": Task(
        actor_critic,
        actor_critic.ActorCriticVariantConfig(total_timesteps=1_000_000),
        "CartPole-v1",
        475.0,
        16,
    ),
    "td-ac-kstep-linear-cartpole": Task(
        actor_critic,
        actor_critic.ActorCriticVariantConfig(
            network="linear",
            value_critic="linear",
            critic_target="n_step",
            n=16,
            num_steps=32,
            total_timesteps=3_000_000,
        ),
        "CartPole-v1",
        200.0,
        16,
    ),
    "offpolicy-ac-cartpole": Task(
        offpolicy_ac,
        offpolicy_ac.OffPolicyACConfig(total_timesteps=200_000),
        "CartPole-v1",
        475.0,
        10,
    ),
    # derivative-free, linear policy; env steps count every simulated step of the population
    "es-cartpole": Task(es, es.ESConfig(), "CartPole-v1", 475.0, 16),
    "cem-cartpole": Task(cem, cem.CEMConfig(), "CartPole-v1", 475.0, 16),
    # Acrobot-v1 (random play ≈ −500, the time limit; −100 is gym's reward threshold):
    # each loop's CartPole configuration, unchanged
    "a2c-acrobot": Task(a2c, a2c.A2CConfig(total_timesteps=500_000), "Acrobot-v1", -100.0, 16),
    "a3c-acrobot": Task(a3c, a3c.A3CConfig(total_timesteps=500_000), "Acrobot-v1", -100.0, 16),
    "impala-acrobot": Task(
        impala,
        impala.IMPALAConfig(total_timesteps=500_000, staleness=8),
        "Acrobot-v1",
        -100.0,
        15,  # calibrate_learning.py, 2026-12-24
    ),
    "trpo-acrobot": Task(trpo, trpo.TRPOConfig(total_timesteps=500_000), "Acrobot-v1", -100.0, 16),
    "reinforce-v-acrobot": Task(
        reinforce, reinforce.ReinforceConfig(total_timesteps=500_000), "Acrobot-v1", -100.0, 4
    ),
    "td-ac-acrobot": Task(
        actor_critic,
        actor_critic.ActorCriticVariantConfig(total_timesteps=1_000_000),
        "Acrobot-v1",
        -100.0,
        16,
    ),
    "offpolicy-ac-acrobot": Task(
        offpolicy_ac,
        offpolicy_ac.OffPolicyACConfig(total_timesteps=200_000),
        "Acrobot-v1",
        -100.0,
        16,
    ),
    "es-acrobot": Task(es, es.ESConfig(), "Acrobot-v1", -100.0, 16),
    "cem-acrobot": Task(cem, cem.CEMConfig(), "Acrobot-v1", -100.0, 16),
    # Pendulum-v1 (random play ≈ −1200): the continuous-action loops, γ = 0.95 as for PPO
    # and TRPO above, one configuration each, not tuned. The bar stays PPO's −300; most of
    # these solve too few calibration seeds for 8 judged ones to test (need 0): those rows
    # record, they do not claim a solve
    "a2c-pendulum": Task(
        a2c,
        a2c.A2CConfig(
            total_timesteps=1_000_000,
            num_envs=16,
            num_steps=16,
            gamma=0.95,
            gae_lambda=0.95,
            learning_rate=1e-3,
            normalize_advantages=True,
        ),
        "Pendulum-v1",
        -300.0,
        0,
    ),
    "a3c-pendulum": Task(
        a3c,
        a3c.A3CConfig(
            total_timesteps=1_000_000,
            num_envs=4,
            num_steps=16,
            gamma=0.95,
            gae_lambda=0.95,
            learning_rate=1e-3,
            normalize_advantages=True,
        ),
        "Pendulum-v1",
        -300.0,
        1,
    ),
    "reinforce-v-pendulum": Task(
        reinforce,
        reinforce.ReinforceConfig(total_timesteps=1_000_000, gamma=0.95),
        "Pendulum-v1",
        -300.0,
        0,
    ),
    "td-ac-pendulum": Task(
        actor_critic,
        actor_critic.ActorCriticVariantConfig(total_timesteps=1_000_000, gamma=0.95),
        "Pendulum-v1",
        -300.0,
        0,
    ),
    "es-mlp-pendulum": Task(es, es.ESConfig(network="mlp"), "Pendulum-v1", -300.0, 8),
    "cem-mlp-pendulum": Task(cem, cem.CEMConfig(network="mlp"), "Pendulum-v1", -300.0, 0),
    # the first-order loops at their defaults (their docstrings: greedy returns about −140
    # over 200-step episodes in 2-seed trials). APG's episode_return is that of its 50-step
    # unrolls from random starts, not of a 200-step episode, so the −300 bar does not
    # measure it: it records (None); benchmarks/pathwise.py evaluates both greedily
    "apg-pendulum": Task(apg, apg.APGConfig(), "Pendulum-v1", -300.0, None),
    "dpg-pendulum": Task(dpg, dpg.DPGConfig(), "Pendulum-v1", -300.0, 16),
    # Breakout-MinAtar (the networks flatten its [10, 10, 4] frames; random play ≈ 0.4, one wall
    # of bricks is 30): ReLU MLPs, 64 environments; need 0 as for Pendulum where no
    # calibration seed solved it. TRPO (16 × 128, 1M: 6.2 ± 0.4, 0/4) and off-policy AC
    # (defaults, 300k: 6.2 ± 0.2, 0/4) took ~400 s and ~630 s for 4 seeds, so they are
    # not tasks; see benchmarks/README.md
    "ppo-breakout": Task(
        ppo,
        ppo.PPOConfig(
            total_timesteps=1_000_000,
            num_envs=64,
            num_steps=128,
            num_minibatches=8,
            learning_rate=5e-3,
            activation="relu",
        ),
        "Breakout-MinAtar",
        15.0,
        15,
    ),
    "a2c-breakout": Task(
        a2c,
        a2c.A2CConfig(total_timesteps=5_000_000, num_envs=64, ent_coef=0.01, activation="relu"),
        "Breakout-MinAtar",
        15.0,
        0,
    ),
    "td-ac-breakout": Task(
        actor_critic,
        actor_critic.ActorCriticVariantConfig(
            total_timesteps=2_000_000, num_envs=64, activation="relu"
        ),
        "Breakout-MinAtar",
        15.0,
        0,
    ),
    "es-breakout": Task(es, es.ESConfig(), "Breakout-MinAtar", 15.0, 0),
    "cem-breakout": Task(cem, cem.CEMConfig(), "Breakout-MinAtar", 15.0, 0),
    # token generation: reverse 3 binary symbols and stop (reward 1 for the exact answer;
    # a uniform policy earns (1/3)⁴ ≈ 0.012); 150 updates of 8 prompts × 8 completions
    "grpo-reversal": Task(
        group,
        group.GRPOConfig(total_timesteps=150 * 64 * 8, max_episode_steps=8),
        "TokenReversal",
        0.9,
        15,  # calibrate_learning.py, 2026-12-24
    ),
}


def binomial_tail(k: int, n: int, p: float) -> float:
    """P(Bin(n, p) ≥ k)."""
    return sum(math.comb(n, j) * p**j * (1 - p) ** (n - j) for j in range(k, n + 1))


def solve_rate(solved: int, seeds: int = CALIBRATION_SEEDS) -> float:
    """Laplace's estimate (s + 1) / (K + 2) of a solve rate from s solved of K seeds."""
    return (solved + 1) / (seeds + 2)


def calibrated_tasks(tasks=None) -> int:
    """T: the tasks whose calibration seeds solved them at least once."""
    return sum(1 for t in (tasks or TASKS).values() if t.calibrated)


def need(task: Task, seeds: int = 8, tasks: int | None = None) -> int:
    """The largest k with P(Bin(seeds, p̂) ≥ k) ≥ 1 − α/T; 0 for a task that records."""
    if not task.calibrated:
        return 0
    p = solve_rate(task.calibrated)
    floor = 1 - FAMILY_ALPHA / (tasks or calibrated_tasks())
    return max(k for k in range(seeds + 1) if binomial_tail(k, seeds, p) >= floor)


def _weighted_mean(returns, counts):
    """Mean return over the completed episodes of a window of updates (NaN if none)."""
    total = np.nansum(returns * counts, axis=-1)
    n = counts.sum(axis=-1)
    return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def summarize(metrics, steps_per_update: int, threshold: float, window_steps: int = 10_000):
    window = max(10, -(-window_steps // steps_per_update))
    returns = np.asarray(metrics["episode_return"], np.float64)
    counts = np.asarray(metrics["episodes"], np.float64)
    returns = np.where(counts > 0, returns, 0.0)
    updates = returns.shape[1]
    tail = max(1, updates // 10)
    final = _weighted_mean(returns[:, -tail:], counts[:, -tail:])
    running = np.stack(
        [
            _weighted_mean(
                returns[:, max(0, u - window + 1) : u + 1],
                counts[:, max(0, u - window + 1) : u + 1],
            )
            for u in range(updates)
        ],
        axis=1,
    )
    reached = np.nan_to_num(running, nan=-np.inf) >= threshold
    first = np.where(reached.any(axis=1), reached.argmax(axis=1), -1)
    steps_to_threshold = [int((u + 1) * steps_per_update) if u >= 0 else None for u in first]
    return final, running, steps_to_threshold


def train_over_seeds(trainer, keys):
    """`trainer` for every key, as ``pgjax train`` lays seeds out (over every core they
    divide), compiled once: ``(final states, metrics, compile s, wall s)``, both pytrees
    gathered to this host, the wall time counting the compile."""
    start = time.perf_counter()
    mesh = sharding.make_mesh(len(keys), env_shards=1)
    with sharding.on_mesh(keys, mesh) as placed_keys:
        compiled = jax.jit(sharding.vmap_seeds(trainer)).lower(placed_keys).compile()
        compile_s = time.perf_counter() - start
        states, metrics = compiled(placed_keys)
        metrics = sharding.gather(metrics)
        states = sharding.gather(states)
    return states, metrics, compile_s, time.perf_counter() - start


def run_task(name: str, task: Task, seeds: int, key, judge: bool = True):
    env, env_params = pgjax.envs.make(task.env)
    trainer = task.algo.make_train(task.config, env, env_params)
    _, metrics, compile_s, wall_s = train_over_seeds(trainer, jax.random.split(key, seeds))
    final, running, steps_to = summarize(metrics, trainer.steps_per_update, task.threshold)
    solved = int(np.sum(final >= task.threshold))
    needed = need(task, seeds) if judge else None
    return {
        "task": name,
        "algo": task.algo.__name__.rsplit(".", 1)[-1],
        "env": task.env,
        "config": dataclasses.asdict(task.config),
        "threshold": task.threshold,
        "seeds": seeds,
        "solved": solved,
        "needed": needed,
        "passed": None if needed is None else solved >= needed,
        "final_return": final.tolist(),
        "steps_to_threshold": steps_to,
        "compile_s": compile_s,
        "wall_s": wall_s,
        "env_steps_per_s": seeds
        * trainer.num_updates
        * trainer.steps_per_update
        / (wall_s - compile_s),
        "curve_steps": ((np.arange(running.shape[1]) + 1) * trainer.steps_per_update).tolist(),
        "curve": running.tolist(),
    }


def table_header() -> str:
    header = (
        f"{'task':<29}{'env':<13}{'solved':>7}{'need':>10}{'final return (mean ± sd)':>27}"
        f"{'median steps to thr.':>22}{'compile s':>11}{'wall s':>9}"
    )
    return header + "\n" + "-" * len(header)


def table_row(r) -> str:
    final = np.asarray(r["final_return"])
    steps = [s for s in r["steps_to_threshold"] if s is not None]
    median = f"{int(np.median(steps)):,}" if steps else "never"
    judged = (
        "" if r["needed"] is None else (f"{r['needed']:>3} {'ok' if r['passed'] else 'FAIL':<4}")
    )
    return (
        f"{r['task']:<29}{r['env']:<13}{r['solved']:>4}/{r['seeds']:<2}{judged:>10}"
        f"{np.nanmean(final):>18.1f} ± {np.nanstd(final):<6.1f}{median:>22}"
        f"{r['compile_s']:>11.1f}{r['wall_s']:>9.1f}"
    )


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = min(4, len(rows))
    grid_rows = -(-len(rows) // columns)
    fig, axes = plt.subplots(
        grid_rows, columns, figsize=(4.5 * columns, 3.4 * grid_rows), squeeze=False
    )
    for ax in axes.flat[len(rows) :]:
        ax.set_visible(False)
    for ax, r in zip(axes.flat, rows, strict=False):  # spare panels hidden above
        steps = np.asarray(r["curve_steps"])
        curves = np.asarray(r["curve"], np.float64)
        for curve in curves:
            ax.plot(steps, curve, color="tab:blue", alpha=0.35, lw=1)
        every_seed = np.isfinite(curves).all(axis=0)
        ax.plot(
            steps[every_seed],
            curves[:, every_seed].mean(axis=0),
            color="tab:blue",
            lw=2,
            label="mean of seeds",
        )
        ax.axhline(r["threshold"], color="tab:red", ls="--", lw=1, label="threshold")
        ax.set_title(f"{r['task']} ({r['solved']}/{r['seeds']} solved)", fontsize=10)
        ax.set_xlabel("env steps")
        ax.set_ylabel("episode return")
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument(
        "--out",
        default="benchmarks/results",
        help="folder for learning.json and learning.png (default: %(default)s)",
    )
    args = parser.parse_args(argv)
    output.check_destinations(folders=[args.out], on_error=parser.error)
    info = machine()
    print(
        f"pgjax learning results — {info['cpu']}, {info['cores']} cores, jax {info['jax']}, "
        f"{args.seeds} seeds per task\n"
    )
    print(table_header(), flush=True)
    json_path = os.path.join(args.out, "learning.json")
    rows = []
    for name in args.tasks:  # each row printed and saved as it ends: a long run loses nothing
        rows.append(run_task(name, TASKS[name], args.seeds, jax.random.key(0)))
        print(table_row(rows[-1]), flush=True)
        output.write_json(
            json_path, {"machine": info, "complete": len(rows) == len(args.tasks), "results": rows}
        )
    plot(rows, os.path.join(args.out, "learning.png"))
    print(f"\nwrote {args.out}/learning.json and learning.png")


if __name__ == "__main__":
    main()
