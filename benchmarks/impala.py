"""IMPALA's V-trace against no correction, at actor lags 0, 4 and 16, on CartPole and Acrobot.

Each row trains 8 seeds of :mod:`pgjax.algos.impala` at once (``learning.run_task``: the
seeds over the cores, ``jax.random.key(0)``), its actors ``staleness`` updates behind the
learner, with ``correction="vtrace"`` (ρ̄ = c̄ = ρ̄_pg = 1, λ = 1) or ``"none"`` (the same
learner's A2C step at the current θ on the stale data, no ratios). Everything else is
IMPALAConfig's defaults (4 actors × 2 envs × 5 steps, A2C's learning rate) at ``STEPS``
env steps, less than the learning tasks' 500,000 so that all twelve rows fit in about 25
minutes on 2 shared cores. Reported: the solve rate at the learning task's threshold
(the final return, the mean over the completed episodes of the last 10% of updates, at or
above it), the final return's mean ± standard error over the seeds, the mean importance
ratio, the fraction of steps with w > ρ̄ and the estimated KL(μ ‖ π) over the run (the
gap the correction faces, measured under either correction; the printed table shows the
last two, the mean ratio is 1 in expectation), and the wall time with compilation.

    python benchmarks/impala.py               # 12 rows × 8 seeds
    python benchmarks/impala.py --quick       # CartPole, lag 4, 2 seeds, 800 steps (a smoke test)
"""

from __future__ import annotations

import argparse
import dataclasses
import os

import jax
import numpy as np
from estimators import machine  # benchmarks/ is on sys.path when run as a script

import pgjax

if __name__ == "__main__":
    pgjax.use_cpu_cores()

import learning

from pgjax import output
from pgjax.algos import impala

ENVS = {"CartPole-v1": 475.0, "Acrobot-v1": -100.0}  # learning.py's thresholds
LAGS = (0, 4, 16)
STEPS = 250_000
SEEDS = 8


def run(env_name: str, staleness: int, correction: str, seeds: int, steps: int) -> dict:
    """One row: `seeds` seeds of IMPALA at that lag and correction
    (``learning.train_over_seeds``), its metrics kept for the ratios."""
    config = impala.IMPALAConfig(total_timesteps=steps, staleness=staleness, correction=correction)
    env, env_params = pgjax.envs.make(env_name)
    trainer = impala.make_train(config, env, env_params)
    keys = jax.random.split(jax.random.key(0), seeds)
    _, metrics, compile_s, wall_s = learning.train_over_seeds(trainer, keys)
    threshold = ENVS[env_name]
    final, _, steps_to = learning.summarize(metrics, trainer.steps_per_update, threshold)
    return {
        "env": env_name,
        "staleness": staleness,
        "correction": correction,
        "seeds": seeds,
        "threshold": threshold,
        "solved": int(np.sum(final >= threshold)),
        "final_return": final.tolist(),
        "mean": float(final.mean()),
        "se": float(final.std(ddof=1) / np.sqrt(seeds)) if seeds > 1 else 0.0,
        "steps_to_threshold": steps_to,
        "importance_ratio": float(np.mean(metrics["importance_ratio"])),
        "rho_clipped": float(np.mean(metrics["rho_clipped"])),
        "behaviour_kl": float(np.mean(metrics["behaviour_kl"])),
        "compile_s": compile_s,
        "wall_s": wall_s,
        "config": dataclasses.asdict(config),
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=SEEDS)
    parser.add_argument("--steps", type=int, default=STEPS)
    parser.add_argument(
        "--quick", action="store_true", help="CartPole, lag 4, 2 seeds, 800 steps: a smoke test"
    )
    parser.add_argument(
        "--out",
        default="benchmarks/results",
        help="folder for impala.json (default: %(default)s)",
    )
    args = parser.parse_args(argv)
    output.check_destinations(folders=[args.out], on_error=parser.error)
    seeds, steps, lags = (args.seeds, args.steps, LAGS)
    envs = list(ENVS)
    if args.quick:
        seeds, steps, lags, envs = 2, 800, (4,), envs[:1]
    info = machine()
    print(
        f"IMPALA: V-trace against no correction — {info['cpu']}, {info['cores']} cores, "
        f"{seeds} seeds, {steps:,} env steps per run\n"
    )
    header = (
        f"{'env':<13}{'lag':>4}  {'correction':<11}{'solved':>7}{'final return':>20}"
        f"{'w > ρ̄':>8}{'KL(μ‖π)':>10}{'wall s':>8}"
    )
    print(header + "\n" + "-" * len(header), flush=True)
    rows = []
    for env_name in envs:
        for staleness in lags:
            for correction in impala.CORRECTIONS:
                rows.append(run(env_name, staleness, correction, seeds, steps))
                r = rows[-1]
                print(
                    f"{env_name:<13}{staleness:>4}  {correction:<11}"
                    f"{r['solved']:>4}/{seeds:<2}{r['mean']:>12.1f} ± {r['se']:<5.1f}"
                    f"{r['rho_clipped']:>8.3f}{r['behaviour_kl']:>10.1e}{r['wall_s']:>8.0f}",
                    flush=True,
                )
                output.write_json(
                    os.path.join(args.out, "impala.json"),
                    {"machine": info, "steps": steps, "rows": rows},
                )
    print(f"\nwrote {args.out}/impala.json")


if __name__ == "__main__":
    main()
