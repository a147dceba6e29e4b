"""A comparison's report as people read it: a table, two plots, and JSON.

The input is what :func:`pgjax.variance.compare` returns, ``{name: {statistic:
[value at each n]}}``. The table and the bar plot use the largest sample size; the
curve plots the cosine similarity to the reference (or, without one, between repeats)
against the sample size.
"""

from __future__ import annotations

import json
import math

import numpy as np

COLUMNS = (("bias_norm", "bias ‖·‖"), ("trace", "tr Cov"), ("snr", "SNR"),
           ("cosine", "cos(ĝ, g*)"), ("cosine_between", "cos(ĝ, ĝ′)"))


def _cell(row: dict, stat: str, index: int) -> str:
    if stat not in row:
        return "—"
    return f"{row[stat][index]:.4g} ± {row[f'{stat}_se'][index]:.2g}"


def table(report: dict) -> str:
    """One row per estimator at the largest sample size: value ± standard error."""
    names = list(report)
    index = -1
    n = int(np.asarray(report[names[0]]["num_samples"])[index])
    widths = [max(len("estimator"), *map(len, names))] + [22] * len(COLUMNS)
    header = ["estimator", *(label for _, label in COLUMNS)]
    lines = [f"n = {n:,} per estimate",
             "  ".join(h.ljust(w) if i == 0 else h.rjust(w)
                       for i, (h, w) in enumerate(zip(header, widths, strict=True)))]
    lines.append("-" * len(lines[-1]))
    for name in names:
        cells = [name.ljust(widths[0])]
        cells += [_cell(report[name], stat, index).rjust(w)
                  for (stat, _), w in zip(COLUMNS, widths[1:], strict=True)]
        lines.append("  ".join(cells))
    return "\n".join(lines)


def to_json(report: dict, **context) -> str:
    """Every figure, per estimator under its name, as lists over the sample sizes."""
    def plain(value):
        array = np.asarray(value, np.float64)
        return [None if not math.isfinite(x) else x for x in array.reshape(-1)] \
            if array.ndim == 1 else [plain(row) for row in array]

    estimators = {name: {stat: plain(values) for stat, values in stats.items()}
                  for name, stats in report.items()}
    return json.dumps({**context, "estimators": estimators}, indent=1, allow_nan=False)


def plot(report: dict, path, title: str = "") -> None:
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
    bars.set(xlabel=f"trace of the covariance at n = {n:,} (log scale)",
             title="variance per estimator (lower is better)")
    colors = matplotlib.colormaps["tab20"](np.linspace(0, 1, max(len(names), 2)))
    curves.set_prop_cycle(color=colors)
    for name in names:
        sizes = np.asarray(report[name]["num_samples"])
        mean, se = np.asarray(report[name][cosine]), np.asarray(report[name][f"{cosine}_se"])
        curves.errorbar(sizes, mean, yerr=se, marker="o", ms=3, lw=1, capsize=2, label=name)
    curves.set_xscale("log")
    curves.set(xlabel="samples per estimate", ylim=(min(0.0, curves.get_ylim()[0]), 1.02),
               ylabel="cosine to the reference" if has_reference
               else "cosine between independent estimates",
               title="alignment vs sample size (higher is better)")
    curves.legend(fontsize=7, ncol=2)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
