"""pgjax's return, advantage and V-trace estimators against rlax, side by side in one process.

For each estimator and each time-major shape [T, B] both implementations get the same
rollout (rlax, which takes one trajectory per call, is vmapped over the batch axis).
rlax is timed twice: once from the same raw arrays as pgjax, computing its discount
γ(1 − terminated) inside the timed call as its users must, and once with that discount
array handed to it precomputed (the strictest comparison, "rlax*"). Each function is
jitted and warmed up, then all are timed in alternating rounds so that drift on a
shared machine hits them alike; the figures are the median time per call and the
ratios pgjax / rlax (≤ 1.0: pgjax is at least as fast). V-trace is
``pgjax.vtrace_advantages`` (targets, TD errors, policy-gradient advantages) against
``rlax.vtrace_td_error_and_advantage``, which forms its ratio ρ = exp(log π − log μ) in
the timed call (rlax* is handed ρ too).

    python benchmarks/estimators.py            # full run, ~1 minute
    python benchmarks/estimators.py --quick    # fewer repeats, a few seconds
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import pgjax
from pgjax import output

SHAPES = [(128, 1024), (1024, 64), (16, 4096)]
GAMMA, LAMBDA, N_STEP = 0.99, 0.95, 5


def _inputs(shape, seed=0):
    rng = np.random.default_rng(seed)
    T, B = shape
    terminated = rng.random(shape) < 0.02
    truncated = (rng.random(shape) < 0.01) & ~terminated
    states = rng.normal(size=(T + 1, B)).astype(np.float32)
    data = dict(
        rewards=rng.normal(size=shape).astype(np.float32),
        values=states[:-1],
        next_values=states[1:],
        all_values=states,
        terminated=terminated,
        truncated=truncated,
        no_truncation=np.zeros(shape, bool),
        discount=(GAMMA * ~terminated).astype(np.float32),  # only for rlax*
    )
    # V-trace's log π(aₜ|xₜ) and log μ(aₜ|xₜ), drawn after the rest (which stays as it was)
    data["log_probs"] = np.log(rng.uniform(0.05, 1.0, shape)).astype(np.float32)
    data["behavior_log_probs"] = np.log(rng.uniform(0.05, 1.0, shape)).astype(np.float32)
    data["rhos"] = np.exp(data["log_probs"] - data["behavior_log_probs"])  # only for rlax*
    return {k: jax.device_put(v) for k, v in data.items()}


def _flags(d, gamma=GAMMA):
    """pgjax's keyword arguments ``terminated``, ``truncated`` and ``gamma`` of batch `d`."""
    return dict(terminated=d["terminated"], truncated=d["truncated"], gamma=gamma)


def _pairs():
    """name -> (pgjax, rlax from raw inputs, rlax given its discount) or (pgjax,)."""
    import rlax

    def over_batch(fn, *in_axes):
        return jax.vmap(fn, in_axes=in_axes, out_axes=1)

    rlax_gae = over_batch(rlax.truncated_generalized_advantage_estimation, 1, 1, None, 1)
    rlax_lambda = over_batch(rlax.lambda_returns, 1, 1, 1, None)
    rlax_discounted = over_batch(rlax.discounted_returns, 1, 1, 1)
    rlax_n_step = over_batch(functools.partial(rlax.n_step_bootstrapped_returns, n=N_STEP), 1, 1, 1)
    rlax_td = jax.vmap(jax.vmap(rlax.td_learning))
    rlax_vtrace = over_batch(
        functools.partial(rlax.vtrace_td_error_and_advantage, lambda_=LAMBDA), 1, 1, 1, 1, 1
    )

    def with_discount(rlax_call):
        """(rlax from raw inputs, rlax given the precomputed discount)."""
        raw = lambda d: rlax_call(d, GAMMA * (1.0 - d["terminated"].astype(jnp.float32)))  # noqa: E731
        given = lambda d: rlax_call(d, d["discount"])  # noqa: E731
        return raw, given

    return {
        "gae": (
            lambda d: pgjax.gae(
                d["rewards"],
                d["values"],
                d["next_values"],
                **_flags(d),
                lambda_=LAMBDA,
            ),
            *with_discount(lambda d, disc: rlax_gae(d["rewards"], disc, LAMBDA, d["all_values"])),
        ),
        "lambda_returns": (
            lambda d: pgjax.lambda_returns(
                d["rewards"], d["next_values"], **_flags(d), lambda_=LAMBDA
            ),
            *with_discount(
                lambda d, disc: rlax_lambda(d["rewards"], disc, d["next_values"], LAMBDA)
            ),
        ),
        "discounted_returns": (
            lambda d: pgjax.discounted_returns(d["rewards"], d["next_values"], **_flags(d)),
            *with_discount(lambda d, disc: rlax_discounted(d["rewards"], disc, d["next_values"])),
        ),
        f"n_step_returns (n={N_STEP})": (
            lambda d: pgjax.n_step_returns(d["rewards"], d["next_values"], **_flags(d), n=N_STEP),
            *with_discount(lambda d, disc: rlax_n_step(d["rewards"], disc, d["next_values"])),
        ),
        "td_errors": (
            lambda d: pgjax.td_errors(d["rewards"], d["values"], d["next_values"], **_flags(d)),
            *with_discount(
                lambda d, disc: rlax_td(d["values"], d["rewards"], disc, d["next_values"])
            ),
        ),
        # targets, TD errors and policy-gradient advantages; rlax from raw inputs forms
        # ρ = exp(log π − log μ) and its discount in the call, rlax* is handed both
        "vtrace_advantages": (
            lambda d: pgjax.vtrace_advantages(
                d["log_probs"],
                d["behavior_log_probs"],
                d["rewards"],
                d["values"],
                d["next_values"],
                **_flags(d),
                lambda_=LAMBDA,
            ),
            lambda d: rlax_vtrace(
                d["values"],
                d["next_values"],
                d["rewards"],
                GAMMA * (1.0 - d["terminated"].astype(jnp.float32)),
                jnp.exp(d["log_probs"] - d["behavior_log_probs"]),
            ),
            lambda d: rlax_vtrace(
                d["values"], d["next_values"], d["rewards"], d["discount"], d["rhos"]
            ),
        ),
        "episode_returns": (lambda d: pgjax.episode_returns(d["rewards"], **_flags(d, gamma=1.0)),),
        "discount_weights": (lambda d: pgjax.discount_weights(**_flags(d)),),
    }


def _time_per_call(fn, data, calls):
    start = time.perf_counter()
    for _ in range(calls):
        out = fn(data)
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / calls


def _measure(fns, data, rounds, min_round_seconds):
    """Median seconds per call of each fn, timed in alternating rounds."""
    compiled = [jax.jit(f) for f in fns]
    for f in compiled:
        jax.block_until_ready(f(data))
    first = _time_per_call(compiled[0], data, 3)
    calls = max(1, int(min_round_seconds / max(first, 1e-7)))
    samples = [[] for _ in compiled]
    for _ in range(rounds):
        for i, f in enumerate(compiled):
            samples[i].append(_time_per_call(f, data, calls))
    return [statistics.median(s) for s in samples]


def machine():
    return {
        "cpu": _cpu_name(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
    }


def _cpu_name():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def run(rounds: int, min_round_seconds: float, shapes=SHAPES):
    rows = []
    for shape in shapes:
        data = _inputs(shape)
        for name, fns in _pairs().items():
            times = _measure(fns, data, rounds, min_round_seconds)
            row = {"estimator": name, "T": shape[0], "B": shape[1], "pgjax_us": times[0] * 1e6}
            if len(times) > 1:
                row["rlax_us"], row["rlax_given_discount_us"] = times[1] * 1e6, times[2] * 1e6
                row["ratio"] = times[0] / times[1]
                row["ratio_given_discount"] = times[0] / times[2]
            rows.append(row)
    return rows


def print_table(rows):
    columns = ("pgjax µs", "rlax µs", "pgjax/rlax", "rlax* µs", "pgjax/rlax*")
    header = f"{'estimator':<24}{'[T, B]':>13}" + "".join(f"{c:>13}" for c in columns)
    print(header)
    print("-" * len(header))
    for r in rows:
        cells = [f"{r['pgjax_us']:.1f}"]
        if "ratio" in r:
            cells += [
                f"{r['rlax_us']:.1f}",
                f"{r['ratio']:.2f}",
                f"{r['rlax_given_discount_us']:.1f}",
                f"{r['ratio_given_discount']:.2f}",
            ]
        else:
            cells += ["—"] * 4
        shape = f"[{r['T']}, {r['B']}]"
        print(f"{r['estimator']:<24}{shape:>13}" + "".join(f"{c:>13}" for c in cells))
    for key, label in (("ratio", "rlax"), ("ratio_given_discount", "rlax*")):
        ratios = [r[key] for r in rows if key in r]
        print(f"pgjax/{label}: worst {max(ratios):.2f}, best {min(ratios):.2f}")
    print("(≤ 1.00: pgjax at least as fast; rlax* is handed its discount array precomputed)")


def plot(rows, path):
    """pgjax/rlax time per estimator and shape, both rlax variants, on a log axis."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    compared = [r for r in rows if "ratio" in r]
    labels = [f"{r['estimator']} [{r['T']}, {r['B']}]" for r in compared]
    y = np.arange(len(compared))
    figure, axes = plt.subplots(figsize=(8, 0.28 * len(compared) + 1.5))
    axes.barh(y - 0.2, [r["ratio"] for r in compared], height=0.4, label="pgjax / rlax")
    axes.barh(
        y + 0.2,
        [r["ratio_given_discount"] for r in compared],
        height=0.4,
        label="pgjax / rlax given its discounts",
    )
    axes.axvline(1.0, color="black", lw=0.8)
    axes.set_yticks(y, labels, fontsize=7)
    axes.set_xscale("log")
    axes.set(xlabel="time ratio (< 1: pgjax faster)", title="pgjax against rlax, same inputs")
    axes.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer, shorter timing rounds")
    parser.add_argument(
        "--json",
        default="benchmarks/results/estimators.json",
        help="where to write the results (default: %(default)s)",
    )
    parser.add_argument(
        "--plot",
        default="benchmarks/results/estimators.png",
        help="where to draw the ratios (default: %(default)s)",
    )
    args = parser.parse_args(argv)
    output.check_destinations(files=[args.json, args.plot], on_error=parser.error)
    rounds, seconds = (3, 0.02) if args.quick else (15, 0.1)
    info = machine()
    print(
        f"pgjax estimators vs rlax — {info['cpu']}, {info['cores']} cores, jax {info['jax']}, "
        f"{info['device']}; median of {rounds} alternating rounds\n"
    )
    rows = run(rounds, seconds)
    print_table(rows)
    output.write_json(
        args.json, {"machine": info, "rounds": rounds, "quick": args.quick, "results": rows}
    )
    plot(rows, args.plot)
    print(f"\nwrote {args.json} and {args.plot}")


if __name__ == "__main__":
    main()
