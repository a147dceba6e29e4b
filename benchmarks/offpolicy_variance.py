"""Off-policy gradient estimators against the policy gap: bias², variance and MSE as the
data lag further behind the learner.

AliasedGridworld (γ = 0.9, time limit 64), the linear softmax policy from θ_μ = 0: the
behaviour μ = π_{θ_μ}, and the target π is θ_μ after K exact-gradient updates
(:func:`pgjax.variance.tabular.lagged_target`, first step of length 0.25), for lags K =
0, 1, 2, 4, 8, 16 — the data an actor K updates behind the learner collects. At each lag
every off-policy estimator of the registry (importance sampling per trajectory and per
decision, weighted, truncated at c̄ = 1, V-trace at ρ̄ = c̄ = 1 and untruncated, Retrace(1)
Off-PAC) estimates ∇J₁ of the target from n = 100 behaviour episodes, 500 repeats, all
from the same episodes, against the exact gradient. The policy gap (mean total variation
and the largest ratio π/μ) is printed with each lag.

    python benchmarks/offpolicy_variance.py            # ~3 minutes on 2 cores
    python benchmarks/offpolicy_variance.py --quick    # small sizes, a smoke test

Writes offpolicy_variance.json to --out (benchmarks/results) and the figure, MSE against
lag with one line per estimator, offpolicy_variance.png to --figures (default --out).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from estimators import machine  # benchmarks/ is on sys.path

from pgjax import output, variance
from pgjax.cli.variance import TABULAR_OFF_POLICY_DEFAULT
from pgjax.variance import tabular

NAMES = list(TABULAR_OFF_POLICY_DEFAULT)  # what `pgjax variance --behaviour` compares
LAGS = [0, 1, 2, 4, 8, 16]
STEP_LENGTH = 0.25


def study(lags: list[int], episodes: int, repeats: int) -> list[dict]:
    """One record per lag: the gap, the exact gradient's norm and every estimator's row."""
    problem = tabular.tabular_problem("AliasedGridworld", max_steps=64)
    start = jnp.zeros(problem.num_parameters)
    records = []
    for lag in lags:
        began = time.perf_counter()
        setup = tabular.behaviour_policy(
            problem, start, tabular.Behaviour("lag", lag), step_length=STEP_LENGTH
        )
        reference = tabular.exact_gradient(problem, setup.theta)
        rows = variance.compare(
            tabular.estimators(problem, NAMES, behavior=setup.behavior),
            setup.theta,
            num_samples=episodes,
            repeats=repeats,
            key=jax.random.key(lag),
            reference=reference,
        )
        estimators = {}
        for name in NAMES:
            row = rows[name]
            bias = np.asarray(row["bias"][0], np.float64)
            estimators[name] = {
                "bias_squared": float(bias @ bias),
                "trace": float(row["trace"][0]),
                "trace_se": float(row["trace_se"][0]),
                "mse": float(row["mse"][0]),
                "mse_se": float(row["mse_se"][0]),
                "bias_norm_se": float(row["bias_norm_se"][0]),
            }
        records.append(
            {
                "lag": lag,
                "policy_gap": setup.gap,
                "gradient_norm": float(jnp.linalg.norm(reference)),
                "wall_time_s": time.perf_counter() - began,
                "estimators": estimators,
            }
        )
    return records


def table(records: list[dict]) -> str:
    lines = [
        f"{'lag':>3}  {'TV':>6}  {'max π/μ':>7}  {'estimator':<16}  {'bias²':>10}  "
        f"{'tr Cov':>10}  {'MSE ± SE':>20}",
    ]
    lines.append("-" * len(lines[0]))
    for record in records:
        gap = record["policy_gap"]
        for name, row in record["estimators"].items():
            lines.append(
                f"{record['lag']:>3}  {gap['mean_tv']:>6.3f}  {gap['max_ratio']:>7.2f}  "
                f"{name:<16}  {row['bias_squared']:>10.3g}  {row['trace']:>10.3g}  "
                f"{row['mse']:>10.3g} ± {row['mse_se']:<8.2g}"
            )
    return "\n".join(lines)


def plot(records: list[dict], path: str) -> None:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(7.5, 4.8))
    axis = figure.add_subplot()
    lags = [record["lag"] for record in records]
    positions = np.arange(len(lags))
    for name in NAMES:
        mse = np.array([record["estimators"][name]["mse"] for record in records])
        se = np.array([record["estimators"][name]["mse_se"] for record in records])
        axis.errorbar(positions, mse, yerr=se, marker="o", capsize=2, label=name)
    axis.set_yscale("log")
    axis.set_xticks(
        positions,
        [f"{r['lag']}\nTV {r['policy_gap']['mean_tv']:.2f}" for r in records],
    )
    axis.set_xlabel("lag K (exact-gradient updates) and the policy gap (mean TV)")
    axis.set_ylabel("MSE ‖ĝ − ∇J‖² (n = 100 episodes)")
    axis.set_title("AliasedGridworld: off-policy estimators of the target's gradient")
    axis.legend(fontsize=8)
    axis.grid(True, alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=100)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--figures", default=None, help="folder for the figure (default: --out)")
    args = parser.parse_args(argv)
    figures = args.figures or args.out
    output.check_destinations(folders=[args.out, figures], on_error=parser.error)
    info = machine()
    print(f"Off-policy estimators against lag — {info['cpu']}, {info['cores']} cores\n")
    lags, episodes, repeats = ([0, 2], 10, 20) if args.quick else (LAGS, 100, 500)
    began = time.perf_counter()
    records = study(lags, episodes, repeats)
    wall = time.perf_counter() - began
    print(
        f"AliasedGridworld, θ_μ = 0, the target K updates later; n = {episodes} episodes, "
        f"{repeats} repeats per lag; {wall:.1f} s (compilation included)"
    )
    print(table(records))
    os.makedirs(args.out, exist_ok=True)
    json_path = os.path.join(args.out, "offpolicy_variance.json")
    output.write_json(
        json_path,
        {
            "machine": info,
            "episodes": episodes,
            "repeats": repeats,
            "wall_time_s": wall,
            "lags": records,
        },
    )
    figure_path = os.path.join(figures, "offpolicy_variance.png")
    plot(records, figure_path)
    print(f"\nwrote {json_path} and {figure_path}")


if __name__ == "__main__":
    main()
