"""A comparison's report as people read it: a table, two plots, and JSON.

The input is what :func:`pgjax.variance.compare` returns, ``{name: {statistic:
[value at each n]}}``. The table and the bar plot use the largest sample size; the
curve plots the cosine similarity to the reference (or, without one, between repeats)
against the sample size.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

COLUMNS = (
    ("bias_norm", "bias ‖·‖"),
    ("trace", "tr Cov"),
    ("snr", "SNR"),
    ("cosine", "cos(ĝ, g*)"),
    ("cosine_between", "cos(ĝ, ĝ′)"),
)


def _cell(row: dict, stat: str, index: int) -> str:
    if stat not in row:
        return "—"
    return f"{row[stat][index]:.4g} ± {row[f'{stat}_se'][index]:.2g}"


def table(report: dict, degenerate: str | None = None) -> str:
    """One row per estimator at the largest sample size: value ± standard error.

    With `degenerate` (a reason, :func:`pgjax.variance.sampled.degeneracy`) the header
    says that the point is degenerate and why."""
    names = list(report)
    index = -1
    n = int(np.asarray(report[names[0]]["num_samples"])[index])
    widths = [max(len("estimator"), *map(len, names))] + [22] * len(COLUMNS)
    header = ["estimator", *(label for _, label in COLUMNS)]
    lines = [f"DEGENERATE POINT: {degenerate}"] if degenerate else []
    lines += [
        f"n = {n:,} per estimate",
        "  ".join(
            h.ljust(w) if i == 0 else h.rjust(w)
            for i, (h, w) in enumerate(zip(header, widths, strict=True))
        ),
    ]
    lines.append("-" * len(lines[-1]))
    for name in names:
        cells = [name.ljust(widths[0])]
        cells += [
            _cell(report[name], stat, index).rjust(w)
            for (stat, _), w in zip(COLUMNS, widths[1:], strict=True)
        ]
        lines.append("  ".join(cells))
    return "\n".join(lines)


def to_json(report: dict, **context: Any) -> str:
    """Every figure, per estimator under its name, as lists over the sample sizes."""

    def plain(value):
        array = np.asarray(value, np.float64)
        return (
            [None if not math.isfinite(x) else x for x in array.reshape(-1)]
            if array.ndim == 1
            else [plain(row) for row in array]
        )

    estimators = {
        name: {stat: plain(values) for stat, values in stats.items()}
        for name, stats in report.items()
    }
    return json.dumps({**context, "estimators": estimators}, indent=1, allow_nan=False)


def plot(report: dict, path: str | os.PathLike[str], title: str = "") -> None:
    """Covariance trace per estimator (log scale, ± SE) and cosine vs sample size.

    Drawn on a bare ``matplotlib.figure.Figure``, without pyplot, so it never changes the
    caller's backend (a notebook's inline figures keep showing)."""
    import matplotlib
    from matplotlib.figure import Figure

    names = list(report)
    has_reference = "cosine" in report[names[0]]
    cosine = "cosine" if has_reference else "cosine_between"
    figure = Figure(figsize=(13, max(4.0, 0.3 * len(names) + 1.5)))
    bars, curves = figure.subplots(1, 2)
    traces = np.array([report[name]["trace"][-1] for name in names])
    errors = np.array([report[name]["trace_se"][-1] for name in names])
    order = np.argsort(traces)
    bars.barh(np.arange(len(names)), traces[order], xerr=errors[order], color="tab:blue")
    bars.set_yticks(np.arange(len(names)), [names[i] for i in order], fontsize=8)
    bars.set_xscale("log")
    n = int(np.asarray(report[names[0]]["num_samples"])[-1])
    bars.set(
        xlabel=f"trace of the covariance at n = {n:,} (log scale)",
        title="variance per estimator (lower is better)",
    )
    colors = matplotlib.colormaps["tab20"](np.linspace(0, 1, max(len(names), 2)))
    curves.set_prop_cycle(color=colors)
    for name in names:
        sizes = np.asarray(report[name]["num_samples"])
        mean, se = np.asarray(report[name][cosine]), np.asarray(report[name][f"{cosine}_se"])
        curves.errorbar(sizes, mean, yerr=se, marker="o", ms=3, lw=1, capsize=2, label=name)
    curves.set_xscale("log")
    curves.set(
        xlabel="samples per estimate",
        ylim=(min(0.0, curves.get_ylim()[0]), 1.02),
        ylabel="cosine to the reference"
        if has_reference
        else "cosine between independent estimates",
        title="alignment vs sample size (higher is better)",
    )
    curves.legend(fontsize=7, ncol=2)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)


ALONG_TRAINING_PANELS = (
    ("cosine", "cos(ĝ, g*), g* the reference"),
    ("cosine_own", "cos(ĝ, E ĝ), to its own large-sample mean"),
    ("snr_debiased", "SNR ‖E ĝ‖ / √tr Cov (debiased)"),
    ("trace", "tr Cov (log scale)"),
)


def along_training_table(study: dict) -> str:
    """:func:`pgjax.variance.along_training` as text: per sample size, one
    row per checkpoint, cos(ĝ, g*) ± SE of each estimator; then each checkpoint's
    reference, and whether its point is degenerate."""
    names, records = study["estimators"], study["checkpoints"]
    width = max(13, *map(len, names))
    lines = [
        f"{study['algo']} on {study['env']}, {len(records)} checkpoints; reference g*: "
        f"mean of {study['reference_samples']:,} samples of "
        f"{study['reference_estimator']} at each; {study['repeats']} repeats, "
        f"rollouts of {study['rollout_steps']} steps"
    ]
    for i, n in enumerate(study["sizes"]):
        lines += [
            "",
            f"cos(ĝ, g*) at n = {n:,}",
            "  ".join(["update".rjust(8), *(name.rjust(width) for name in names)]),
        ]
        lines.append("-" * len(lines[-1]))
        for record in records:
            cells = []
            for name in names:
                row = record["stats"][name]
                value, se = row["cosine"][i], row["cosine_se"][i]
                cells.append(
                    "—".rjust(width) if value is None else f"{value:.3f} ± {se:.3f}".rjust(width)
                )
            lines.append("  ".join([str(record["step"]).rjust(8), *cells]))
    lines += ["", "update  env steps   return   ‖g*‖      ref. SNR  point"]
    for record in records:
        ret = record.get("episode_return")
        lines.append(
            f"{record['step']:>6}  {record['env_steps']:>9,}  "
            f"{'—' if ret is None else f'{ret:7.1f}':>7}  "
            f"{record['reference_norm']:<9.3g} {record['reference_snr']:<9.3g} "
            f"{'DEGENERATE: ' + record['degenerate'] if record['degenerate'] else 'ok'}"
        )
    return "\n".join(lines)


def along_training_json(study: dict, **context: Any) -> str:
    return json.dumps({**context, **study}, indent=1, allow_nan=False)


def plot_along_training(study: dict, path: str | os.PathLike[str], title: str = "") -> None:
    """A grid: rows cos(ĝ, g*), cos(ĝ, E ĝ), SNR and tr Cov; columns the sample sizes;
    x the updates done; one line per estimator, ± SE. Degenerate checkpoints are marked
    with a grey band. Drawn without pyplot (see :func:`plot`)."""
    import matplotlib
    from matplotlib.figure import Figure

    names, records, sizes = study["estimators"], study["checkpoints"], study["sizes"]
    steps = np.array([record["step"] for record in records])
    figure = Figure(figsize=(4.2 * len(sizes), 2.9 * len(ALONG_TRAINING_PANELS)))
    axes = np.asarray(
        figure.subplots(len(ALONG_TRAINING_PANELS), len(sizes), squeeze=False, sharex=True)
    )
    colors = matplotlib.colormaps["tab10"](np.arange(len(names)) % 10)
    for column, n in enumerate(sizes):
        for row, (stat, label) in enumerate(ALONG_TRAINING_PANELS):
            ax = axes[row, column]
            for name, color in zip(names, colors, strict=True):
                values = np.array(
                    [
                        np.nan
                        if r["stats"][name][stat][column] is None
                        else r["stats"][name][stat][column]
                        for r in records
                    ]
                )
                errors = np.array(
                    [
                        np.nan
                        if r["stats"][name][f"{stat}_se"][column] is None
                        else r["stats"][name][f"{stat}_se"][column]
                        for r in records
                    ]
                )
                ax.errorbar(
                    steps,
                    values,
                    yerr=errors,
                    marker="o",
                    ms=3,
                    lw=1,
                    capsize=2,
                    color=color,
                    label=name,
                )
            for record in records:
                if record["degenerate"]:
                    ax.axvspan(record["step"] - 0.5, record["step"] + 0.5, color="0.85")
            if stat == "trace":
                ax.set_yscale("log")
            if stat.startswith("cosine"):
                ax.axhline(0.0, color="0.6", lw=0.5)
            if row == 0:
                ax.set_title(f"n = {n:,} samples per estimate")
            if column == 0:
                ax.set_ylabel(label, fontsize=8)
            if row == len(ALONG_TRAINING_PANELS) - 1:
                ax.set_xlabel("updates done (training step)")
    axes[0, -1].legend(fontsize=7)
    figure.suptitle(
        title
        or f"{study['algo']} on {study['env']}: gradient estimates along "
        f"training (reference: {study['reference_samples']:,} samples of "
        f"{study['reference_estimator']})"
    )
    figure.tight_layout()
    figure.savefig(path, dpi=100)


# ------------------------------------------------- horizons: the pathwise estimators

HORIZON_PANELS = (("trace", "tr Cov (log scale)"), ("cosine", "cos(ĝ, g*)"))


def _plain_values(value: Any) -> Any:
    """A statistic as (nested) lists of floats, NaN and ±inf as None."""
    array = np.asarray(value, np.float64)
    if array.ndim == 0:
        return float(array) if math.isfinite(float(array)) else None
    return [_plain_values(row) for row in array]


def horizons_table(study: dict) -> str:
    """:func:`pgjax.variance.pathwise.study` as text: one :func:`table` per horizon H (at
    the largest number of trajectories n), each under its reference."""
    blocks = []
    for horizon in study["horizons"]:
        ref = study["references"][horizon]
        blocks.append(
            f"H = {horizon} steps; reference: {ref.kind}"
            + ("" if ref.se is None else f", ‖SE‖ {float(np.linalg.norm(np.asarray(ref.se))):.3g}")
        )
        blocks.append(
            table(study["results"][horizon], degenerate=ref.degenerate).replace(
                " per estimate", " trajectories per estimate", 1
            )
        )
        blocks.append("")
    return "\n".join(blocks[:-1])


def horizons_json(study: dict, **context: Any) -> str:
    """Every figure of a :func:`pgjax.variance.pathwise.study`, per horizon: its reference
    (gradient, standard error or null where exact, kind, degenerate) and per estimator
    every statistic as lists over the numbers of trajectories."""
    by_horizon = []
    for horizon in study["horizons"]:
        ref = study["references"][horizon]
        by_horizon.append(
            {
                "horizon": horizon,
                "reference": {
                    "kind": ref.kind,
                    "gradient": _plain_values(ref.gradient),
                    "se": None if ref.se is None else _plain_values(ref.se),
                    "degenerate": ref.degenerate,
                },
                "estimators": {
                    name: {stat: _plain_values(values) for stat, values in row.items()}
                    for name, row in study["results"][horizon].items()
                },
            }
        )
    return json.dumps(
        {
            **context,
            "horizons": list(study["horizons"]),
            "num_samples": list(study["num_samples"]),
            "by_horizon": by_horizon,
        },
        indent=1,
        allow_nan=False,
    )


def horizons_figure(study: dict, title: str = "") -> Figure:
    """Variance (tr Cov, log scale) and cos(ĝ, g*) of every estimator, ± SE, against the
    number of trajectories n at the largest H (left) and against the horizon H at the
    largest n (right). A bare ``matplotlib.figure.Figure`` (no pyplot)."""
    import matplotlib
    from matplotlib.figure import Figure

    horizons, sizes = list(study["horizons"]), list(study["num_samples"])
    results = study["results"]
    names = list(results[horizons[0]])
    figure = Figure(figsize=(12, 8))
    axes = np.asarray(figure.subplots(len(HORIZON_PANELS), 2, squeeze=False))
    colors = matplotlib.colormaps["tab10"](np.arange(len(names)) % 10)
    fixed_h, fixed_n = horizons[-1], len(sizes) - 1
    for row, (stat, label) in enumerate(HORIZON_PANELS):
        by_n, by_h = axes[row]
        for name, color in zip(names, colors, strict=True):
            line = results[fixed_h][name]
            by_n.errorbar(
                sizes,
                line[stat],
                yerr=line[f"{stat}_se"],
                marker="o",
                ms=3,
                lw=1,
                capsize=2,
                color=color,
                label=name,
            )
            values = [results[h][name][stat][fixed_n] for h in horizons]
            errors = [results[h][name][f"{stat}_se"][fixed_n] for h in horizons]
            by_h.errorbar(
                horizons,
                values,
                yerr=errors,
                marker="o",
                ms=3,
                lw=1,
                capsize=2,
                color=color,
                label=name,
            )
        for ax in (by_n, by_h):
            ax.set_ylabel(label)
            if stat == "trace":
                ax.set_yscale("log")
            else:
                ax.axhline(0.0, color="0.6", lw=0.5)
                ax.set_ylim(min(-0.05, ax.get_ylim()[0]), 1.02)
        by_n.set_xscale("log")
        by_n.set_xticks(sizes, [f"{n:,}" for n in sizes])
        by_n.minorticks_off()
        by_h.set_xticks(horizons, [str(h) for h in horizons])
        by_n.set(xlabel=f"trajectories per estimate n (H = {fixed_h})")
        by_h.set(xlabel=f"horizon H (n = {sizes[fixed_n]:,} trajectories)")
    axes[0, 0].set_title("against the number of trajectories")
    axes[0, 1].set_title("against the horizon")
    axes[0, 1].legend(fontsize=7)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    return figure


def plot_horizons(study: dict, path: str | os.PathLike[str], title: str = "") -> pathlib.Path:
    """:func:`horizons_figure` as a PNG at `path`, through pgjax.output's atomic writer."""
    import io

    from pgjax import output

    buffer = io.BytesIO()
    horizons_figure(study, title).savefig(buffer, format="png", dpi=100)
    return output.write_bytes(path, buffer.getvalue())


# --------------------------------------------- sequences: group estimators, exactly

SEQUENCE_COLUMNS = (
    ("cosine", "cos(E ĝ, ∇J)"),
    ("norm_ratio", "‖E ĝ‖/‖∇J‖"),
    ("relative_bias", "‖E ĝ − ∇J‖/‖∇J‖"),
    ("covariance_trace", "tr Cov (1 group)"),
    ("snr", "SNR"),
    ("mse", "MSE"),
)
SEQUENCE_PANELS = (
    ("cosine", "cos(E ĝ, ∇J)", "linear"),
    ("norm_ratio", "‖E ĝ‖ / ‖∇J‖", "linear"),
    ("mse", "MSE at the budget (log scale)", "log"),
)


def sequences_table(study: dict) -> str:
    """:func:`pgjax.variance.sequences.compare` as text: one row per estimator and G,
    every figure exact (SNR and MSE for the study's budget of completions)."""
    header = ["estimator", "G", *(label for _, label in SEQUENCE_COLUMNS)]
    names = list(study["estimators"])
    widths = [max(len("estimator"), *map(len, names)), 3] + [
        max(len(label), 10) for _, label in SEQUENCE_COLUMNS
    ]
    lines = [
        f"J = {study['objective']:.6g}, ‖∇J‖ = {np.linalg.norm(study['gradient']):.6g}; "
        f"exact moments; SNR and MSE for {study['budget']} completions per estimate "
        "(budget/G groups)",
        "  ".join(
            h.ljust(w) if i == 0 else h.rjust(w)
            for i, (h, w) in enumerate(zip(header, widths, strict=True))
        ),
    ]
    lines.append("-" * len(lines[-1]))
    for name in names:
        for g, figures in study["estimators"][name]["by_group_size"].items():
            cells = [name.ljust(widths[0]), str(g).rjust(widths[1])]
            cells += [
                f"{figures[stat]:.4g}".rjust(w)
                for (stat, _), w in zip(SEQUENCE_COLUMNS, widths[2:], strict=True)
            ]
            lines.append("  ".join(cells))
    return "\n".join(lines)


def sequences_json(study: dict, **context: Any) -> str:
    """Every figure of :func:`pgjax.variance.sequences.compare` (and `context`) as JSON,
    the group sizes as strings (JSON's keys)."""
    estimators = {
        name: {
            "description": row["description"],
            "by_group_size": {
                str(g): {stat: _plain_values(value) for stat, value in figures.items()}
                for g, figures in row["by_group_size"].items()
            },
        }
        for name, row in study["estimators"].items()
    }
    return json.dumps(
        {
            **context,
            "objective": study["objective"],
            "gradient": _plain_values(study["gradient"]),
            "group_sizes": list(study["group_sizes"]),
            "budget": study["budget"],
            "estimators": estimators,
        },
        indent=1,
        allow_nan=False,
    )


def sequences_figure(study: dict, title: str = "") -> Figure:
    """Cosine and norm ratio of E ĝ to ∇J and the MSE at the budget, against G, one line
    per estimator. A bare ``matplotlib.figure.Figure`` (no pyplot)."""
    import matplotlib
    from matplotlib.figure import Figure

    sizes = list(study["group_sizes"])
    names = list(study["estimators"])
    figure = Figure(figsize=(15, 4.5))
    axes = figure.subplots(1, len(SEQUENCE_PANELS))
    colors = matplotlib.colormaps["tab10"](np.arange(len(names)) % 10)
    styles = ["-", "--", ":", "-."]
    for ax, (stat, label, scale) in zip(axes, SEQUENCE_PANELS, strict=True):
        for index, (name, color) in enumerate(zip(names, colors, strict=True)):
            values = [study["estimators"][name]["by_group_size"][g][stat] for g in sizes]
            ax.plot(
                sizes,
                values,
                marker="o",
                ms=3,
                lw=1,
                ls=styles[index // 10 % 4],
                color=color,
                label=name,
            )
        ax.set_xscale("log", base=2)
        ax.set_xticks(sizes, [str(g) for g in sizes])
        ax.minorticks_off()
        ax.set(xlabel="group size G", ylabel=label, yscale=scale)
        if stat == "norm_ratio":
            ax.axhline(1.0, color="0.6", lw=0.5)
    axes[-1].set_title(f"{study['budget']} completions per estimate", fontsize=9)
    axes[0].legend(fontsize=7)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    return figure


def plot_sequences(study: dict, path: str | os.PathLike[str], title: str = "") -> pathlib.Path:
    """:func:`sequences_figure` as a PNG at `path`, through pgjax.output's atomic writer."""
    import io

    from pgjax import output

    buffer = io.BytesIO()
    sequences_figure(study, title).savefig(buffer, format="png", dpi=100)
    return output.write_bytes(path, buffer.getvalue())
