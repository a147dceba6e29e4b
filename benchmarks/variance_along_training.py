"""Gradient estimators along training (Ilyas et al. 2020, "A Closer Look at Deep Policy
Gradients"): PPO and A2C on CartPole-v1 and Acrobot-v1, six estimators at every
checkpoint, against a 2²⁰-sample reference at each.

For each run: ``pgjax train ALGO ENV --steps S --checkpoint-every K --keep-checkpoints
all`` (10 checkpoints; skipped when the run folder already holds that finished run),
then :func:`pgjax.variance.along_training` at every checkpoint — PPO's clipped-surrogate
gradient at the rollout policy, GAE(0) and GAE(0.95) with the learned critic, reward-to-
go with and without the learned V as baseline, the whole-episode return — at n = 512,
4096 and 32768 state-action samples (32 repeats each; rollouts of 128 steps from reset,
n = 512 being PPO's own 4 × 128 batch), against the mean of 32 × 32768 samples of PPO's
estimator (the "true gradient" of the paper: the expectation of the agent's own
estimate), with each estimator's own large-sample mean beside it.

Prints a table per run and the time each study took (compilation, references, estimates,
statistics); writes ``variance_along_training.json`` and one figure per run plus a summary
figure (cosine at n = 512 along training, every run).

    python benchmarks/variance_along_training.py                    # ~15 minutes
    python benchmarks/variance_along_training.py --figures benchmarks/figures
    python benchmarks/variance_along_training.py --quick            # smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time
from typing import NamedTuple

import numpy as np
from estimators import machine  # benchmarks/ is on sys.path

from pgjax import cli, output
from pgjax.variance import report, sampled, training


class Run(NamedTuple):
    env: str
    algo: str
    steps: int
    every: int  # --checkpoint-every K (updates)
    flags: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        return f"{self.algo}_{self.env.split('-')[0].lower()}"


# PPO: PureJaxRL's CartPole config, 4 × 128 = 512 steps an update, 400 updates; A2C:
# 8 × 5 = 40 steps an update, 5000 updates. Ten checkpoints each.
RUNS = (
    Run("CartPole-v1", "ppo", 204_800, 40),
    Run("CartPole-v1", "a2c", 200_000, 500),
    Run("Acrobot-v1", "ppo", 204_800, 40),
    Run("Acrobot-v1", "a2c", 200_000, 500),
)
QUICK_RUNS = (
    Run(
        "CartPole-v1",
        "ppo",
        80,
        2,
        (
            "--set",
            "num_envs=2",
            "--set",
            "num_steps=8",
            "--set",
            "network=linear",
            "--set",
            "num_minibatches=1",
            "--set",
            "update_epochs=1",
        ),
    ),
)
FULL = {
    "sizes": (512, 4096, 32768),
    "repeats": 32,
    "reference_samples": 1 << 20,
    "reference_repeats": 32,
    "rollout_steps": 128,
}
QUICK = {
    "sizes": (32, 64),
    "repeats": 3,
    "reference_samples": 128,
    "reference_repeats": 4,
    "rollout_steps": 16,
}


def _finished(folder: pathlib.Path, run: Run) -> bool:
    """The folder holds this run, finished, with its ten checkpoints."""
    try:
        info = json.loads((folder / "run.json").read_text())
    except (OSError, ValueError):
        return False
    return (
        info.get("status") == "finished"
        and info.get("algo") == run.algo
        and info.get("env") == run.env
        and info.get("config", {}).get("total_timesteps") == run.steps
        and len(list((folder / "checkpoints").glob("checkpoint_*.msgpack"))) >= 2
    )


def train(run: Run, folder: pathlib.Path) -> float:
    """Trains `run` into `folder` unless it is there already; the seconds it took."""
    if _finished(folder, run):
        print(f"{run.name}: reusing the finished run in {folder}")
        return 0.0
    start = time.perf_counter()
    assert (
        cli.main(
            [
                "train",
                run.algo,
                run.env,
                "--out",
                str(folder),
                "--steps",
                str(run.steps),
                "--checkpoint-every",
                str(run.every),
                "--keep-checkpoints",
                "all",
                "--quiet",
                *run.flags,
            ]
        )
        == 0
    )
    return time.perf_counter() - start


def summary_rows(study: dict, n_index: int = 0) -> list[str]:
    """Per checkpoint: cosine to g* and to the estimator's own mean at the first n."""
    names = study["estimators"]
    rows = [
        "| update | env steps | return | " + " | ".join(names) + " |",
        "| " + " | ".join(["---"] * (3 + len(names))) + " |",
    ]
    for record in study["checkpoints"]:
        cells = []
        for name in names:
            stats = record["stats"][name]
            cells.append(f"{stats['cosine'][n_index]:.2f} ± {stats['cosine_se'][n_index]:.2f}")
        ret = record["episode_return"]
        rows.append(
            f"| {record['step']} | {record['env_steps']:,} | "
            f"{'—' if ret is None else f'{ret:.0f}'} | " + " | ".join(cells) + " |"
        )
    return rows


def plot_summary(studies: dict, path) -> None:
    """Rows: cos(ĝ, g*) and cos(ĝ, E ĝ) at the smallest n, and the training return;
    one column per run."""
    import matplotlib
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter

    thousands = FuncFormatter(lambda x, _: f"{x / 1000:g}k")
    figure = Figure(figsize=(4.2 * len(studies), 8.4))
    axes = np.asarray(figure.subplots(3, len(studies), squeeze=False))
    for column, study in enumerate(studies.values()):
        records = study["checkpoints"]
        steps = np.array([r["env_steps"] for r in records])
        colors = matplotlib.colormaps["tab10"](np.arange(len(study["estimators"])) % 10)
        for row, stat in enumerate(("cosine", "cosine_own")):
            ax = axes[row, column]
            for estimator, color in zip(study["estimators"], colors, strict=True):
                mean = np.array([r["stats"][estimator][stat][0] for r in records], float)
                se = np.array([r["stats"][estimator][f"{stat}_se"][0] for r in records], float)
                ax.errorbar(
                    steps,
                    mean,
                    yerr=se,
                    marker="o",
                    ms=3,
                    lw=1,
                    capsize=2,
                    color=color,
                    label=estimator,
                )
            ax.axhline(0.0, color="0.6", lw=0.5)
            ax.set_ylim(-1.0, 1.0)
            ax.xaxis.set_major_formatter(thousands)
        axes[0, column].set_title(
            f"{study['algo'].upper()} on {study['env']}\n"
            f"n = {study['sizes'][0]:,} samples per estimate",
            fontsize=9,
        )
        returns = np.array(
            [np.nan if r["episode_return"] is None else r["episode_return"] for r in records]
        )
        axes[2, column].plot(steps, returns, marker="o", color="k")
        axes[2, column].set_xlabel("environment steps trained")
        axes[2, column].xaxis.set_major_formatter(thousands)
    axes[0, 0].set_ylabel(
        f"cos(ĝ, g*), g* = E[{next(iter(studies.values()))['estimators'][0]}]", fontsize=8
    )
    axes[1, 0].set_ylabel("cos(ĝ, E ĝ): to its own large-sample mean", fontsize=8)
    axes[2, 0].set_ylabel("training episode return (since the last checkpoint)", fontsize=8)
    axes[0, -1].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=100)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="one tiny run, tiny sizes")
    parser.add_argument(
        "--out",
        default="benchmarks/results",
        help="folder for the runs and variance_along_training.json (default: %(default)s)",
    )
    parser.add_argument("--figures", default=None, help="folder for the figures (default: --out)")
    parser.add_argument(
        "--runs",
        default=None,
        help="comma-separated run names to do (default all: "
        + ", ".join(run.name for run in RUNS)
        + ")",
    )
    args = parser.parse_args(argv)
    figures = args.figures or args.out
    output.check_destinations(folders=[args.out, figures], on_error=parser.error)
    todo = QUICK_RUNS if args.quick else RUNS
    if args.runs:
        wanted = set(args.runs.split(","))
        todo = tuple(run for run in todo if run.name in wanted)
        if not todo:
            parser.error(
                f"--runs: none of {sorted(wanted)}; choose from "
                + ", ".join(run.name for run in RUNS)
            )
    settings = QUICK if args.quick else FULL
    info = machine()
    load_start = os.getloadavg()
    print(
        f"Gradient estimators along training — {info['cpu']}, {info['cores']} cores, "
        f"jax {info['jax']}; load average {load_start[0]:.2f}\n"
    )
    studies, trained = {}, {}
    for run in todo:
        folder = pathlib.Path(args.out) / "runs" / run.name
        trained[run.name] = train(run, folder)
        study = training.along_training(
            folder,
            estimators=sampled.STUDY,
            **settings,
            on_progress=lambda line: print("  " + line, flush=True),
        )
        studies[run.name] = study
        timing = study["timing"]
        print(
            f"\n{run.name}: trained in {trained[run.name]:.1f} s; study of "
            f"{len(study['checkpoints'])} checkpoints in {timing['total_s']:.1f} s "
            f"(compile {timing['compile_s']:.1f}, references {timing['reference_s']:.1f}, "
            f"estimates {timing['estimates_s']:.1f}, statistics {timing['statistics_s']:.1f}, "
            f"loading {timing['load_s']:.1f})"
        )
        print(report.along_training_table(study))
        print("\n".join(["", f"cos(ĝ, g*) at n = {study['sizes'][0]}:", *summary_rows(study)]))
        report.plot_along_training(
            study, os.path.join(figures, f"variance_along_training_{run.name}.png")
        )
    load_end = os.getloadavg()
    output.write_json(
        os.path.join(args.out, "variance_along_training.json"),
        {
            "machine": info,
            "load_average": {"start": load_start, "end": load_end},
            "settings": settings,
            "train_s": trained,
            "studies": studies,
        },
    )
    plot_summary(studies, os.path.join(figures, "variance_along_training.png"))
    print(
        f"\nload average {load_end[0]:.2f} at the end; wrote {args.out}/"
        f"variance_along_training.json and the figures in {figures}/"
    )


if __name__ == "__main__":
    main()
