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

The group and sequence estimators (``pgjax.estimators.groups``: GRPO / RLOO group
advantages, the sequence policy-gradient and clipped losses in each aggregation, per-token
and GSPO's sequence ratio, value and gradient) are timed the same way against a hand-fused
version written here, the same arithmetic in one jitted jnp expression, on 1,024 groups ×
16 completions × 1,024 tokens (``--quick``: 64 × 16 × 128, GRPO's aggregation only); the
ratio pgjax / fused is the library's overhead (the target: ≤ 1.2).

    python benchmarks/estimators.py                  # full run, a few minutes
    python benchmarks/estimators.py --quick          # fewer repeats, small shapes
    python benchmarks/estimators.py --parts groups   # only the group and sequence rows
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


# ------------------------------------------------ group advantages and sequence losses

GROUP_SHAPE = (1024, 16, 1024)  # groups, completions per group, tokens per completion
QUICK_GROUP_SHAPE = (64, 16, 128)
EPS, EPS_LOW, EPS_HIGH, DUAL_CLIP = 1e-6, 0.2, 0.28, 3.0


def _group_inputs(shape, seed=0):
    rng = np.random.default_rng(seed)
    groups, size, length = shape
    old = -rng.exponential(size=shape).astype(np.float32)
    lengths = rng.integers(1, length + 1, size=(groups, size))
    data = dict(
        rewards=(rng.random((groups, size)) < 0.4).astype(np.float32),  # verifiable 0/1
        old_log_probs=old,
        log_probs=old + 0.1 * rng.normal(size=shape).astype(np.float32),
        mask=np.arange(length)[None, None, :] < lengths[..., None],
        advantages=rng.normal(size=(groups, size)).astype(np.float32),
        group_ids=np.repeat(np.arange(groups), size).astype(np.int32),
    )
    return {k: jax.device_put(v) for k, v in data.items()}


def _fused_aggregate(token_sums, counts, aggregation, max_length):
    if aggregation == "sequence_mean":
        return jnp.mean(token_sums / jnp.maximum(counts, 1.0))
    if aggregation == "sequence_sum":
        return jnp.mean(token_sums)
    if aggregation == "token_mean":
        return jnp.sum(token_sums) / jnp.maximum(jnp.sum(counts), 1.0)
    return jnp.sum(token_sums) / (token_sums.size * max_length)


def _fused_pg(d, aggregation):
    lp, mask = d["log_probs"], d["mask"]
    terms = jnp.where(mask, -lp * d["advantages"][..., None], 0.0)
    counts = jnp.sum(mask, axis=-1).astype(lp.dtype)
    return _fused_aggregate(jnp.sum(terms, axis=-1), counts, aggregation, lp.shape[-1])


def _fused_clip(ratio, advantages):
    objective = jnp.minimum(
        ratio * advantages, jnp.clip(ratio, 1.0 - EPS_LOW, 1.0 + EPS_HIGH) * advantages
    )
    return jnp.where(advantages < 0, jnp.maximum(objective, DUAL_CLIP * advantages), objective)


def _fused_token_clip(d, aggregation):
    lp, mask = d["log_probs"], d["mask"]
    ratio = jnp.exp(lp - d["old_log_probs"])
    terms = jnp.where(mask, -_fused_clip(ratio, d["advantages"][..., None]), 0.0)
    counts = jnp.sum(mask, axis=-1).astype(lp.dtype)
    return _fused_aggregate(jnp.sum(terms, axis=-1), counts, aggregation, lp.shape[-1])


def _fused_sequence_clip(d, aggregation):
    lp, mask = d["log_probs"], d["mask"]
    counts = jnp.sum(mask, axis=-1).astype(lp.dtype)
    log_ratio = jnp.sum(jnp.where(mask, lp - d["old_log_probs"], 0.0), axis=-1)
    ratio = jnp.exp(log_ratio / jnp.maximum(counts, 1.0))
    sums = -_fused_clip(ratio, d["advantages"]) * counts
    return _fused_aggregate(sums, counts, aggregation, lp.shape[-1])


def _fused_grpo(d):
    r = d["rewards"]
    std = jnp.std(r, axis=-1, keepdims=True, ddof=1)
    return (r - jnp.mean(r, axis=-1, keepdims=True)) / (std + EPS)


def _fused_grpo_exact(d):
    """GRPO's advantages with pgjax's guarantees written by hand: shifted by a member of
    the group (an all-equal group is exactly 0), the squares scaled by the group's
    largest deviation (no overflow), 0 where σ + ε = 0."""
    r = d["rewards"]
    shifted = r - r[..., :1]
    deviations = shifted - jnp.mean(shifted, axis=-1, keepdims=True)
    largest = jnp.max(jnp.abs(deviations), axis=-1, keepdims=True)
    scaled = deviations / jnp.where(largest > 0, largest, 1.0)
    sigma = largest * jnp.sqrt(
        jnp.sum(jnp.square(scaled), axis=-1, keepdims=True) / (r.shape[-1] - 1)
    )
    return jnp.where(sigma + EPS > 0, deviations / (sigma + EPS), 0.0)


def _fused_rloo(d):
    r = d["rewards"]
    size = r.shape[-1]
    return (r - jnp.mean(r, axis=-1, keepdims=True)) * (size / (size - 1))


def _fused_grpo_flat(d):
    r, ids = d["rewards"].reshape(-1), d["group_ids"]
    num_groups = d["rewards"].shape[0]
    counts = jax.ops.segment_sum(jnp.ones_like(r), ids, num_segments=num_groups)
    mean = jax.ops.segment_sum(r, ids, num_segments=num_groups) / counts
    deviations = r - mean[ids]
    variance = jax.ops.segment_sum(jnp.square(deviations), ids, num_segments=num_groups)
    return deviations / (jnp.sqrt(variance / (counts - 1))[ids] + EPS)


def _fused_grpo_flat_exact(d):
    """The flat GRPO advantages with pgjax's guarantees written by hand: shifted by the
    group's largest reward (an all-equal group is exactly 0) and the squares scaled by
    the group's range (no overflow) — one scatter more than the version above."""
    r, ids = d["rewards"].reshape(-1), d["group_ids"]
    num_groups = d["rewards"].shape[0]
    largest = jax.ops.segment_max(r, ids, num_segments=num_groups)[ids]
    spread = largest + jax.ops.segment_max(-r, ids, num_segments=num_groups)[ids]
    shifted = r - largest
    counts = jax.ops.segment_sum(jnp.ones_like(r), ids, num_segments=num_groups)
    mean = jax.ops.segment_sum(shifted, ids, num_segments=num_groups) / counts
    deviations = shifted - mean[ids]
    scaled = jnp.where(spread > 0, deviations / jnp.where(spread > 0, spread, 1.0), 0.0)
    variance = jax.ops.segment_sum(jnp.square(scaled), ids, num_segments=num_groups)
    sigma = spread * jnp.sqrt(variance / (counts - 1))[ids]
    return jnp.where(sigma + EPS > 0, deviations / (sigma + EPS), 0.0)


def _with_gradient(loss):
    """d ↦ (loss, ∂loss/∂log_probs), both computed, of a loss of the batch d."""

    def value_and_grad(d):
        return jax.value_and_grad(lambda lp: loss({**d, "log_probs": lp}))(d["log_probs"])

    return value_and_grad


def _group_pairs(aggregations=pgjax.SEQUENCE_AGGREGATIONS):
    """name -> (pgjax, hand-fused jnp) for the group and sequence estimators. The group
    advantages also against a naive version without pgjax's exact zeros and overflow-safe
    σ ("naive ref"): what those guarantees cost."""
    grouped_grpo = lambda d: pgjax.group_advantages(  # noqa: E731
        d["rewards"], baseline="mean", scale="group_std", std="sample", epsilon=EPS
    )
    pairs = {
        "group_advantages grpo": (grouped_grpo, _fused_grpo_exact),
        "group_advantages grpo (naive ref)": (grouped_grpo, _fused_grpo),
        "group_advantages rloo": (
            lambda d: pgjax.group_advantages(d["rewards"], baseline="leave_one_out", scale="none"),
            _fused_rloo,
        ),
    }
    flat_grpo = lambda d: pgjax.group_advantages(  # noqa: E731
        d["rewards"].reshape(-1),
        baseline="mean",
        scale="group_std",
        std="sample",
        epsilon=EPS,
        group_ids=d["group_ids"],
        num_groups=d["rewards"].shape[0],
    )
    pairs["group_advantages grpo ids"] = (flat_grpo, _fused_grpo_flat_exact)
    pairs["group_advantages grpo ids (naive ref)"] = (flat_grpo, _fused_grpo_flat)
    for aggregation in aggregations:
        losses = {
            "pg": (
                lambda d, a=aggregation: pgjax.sequence_policy_gradient_loss(
                    d["log_probs"], d["advantages"], mask=d["mask"], aggregation=a
                ),
                functools.partial(_fused_pg, aggregation=aggregation),
            ),
            "clip token": (
                lambda d, a=aggregation: pgjax.clipped_sequence_loss(
                    d["log_probs"],
                    d["old_log_probs"],
                    d["advantages"],
                    mask=d["mask"],
                    aggregation=a,
                    epsilon_low=EPS_LOW,
                    epsilon_high=EPS_HIGH,
                    dual_clip=DUAL_CLIP,
                ),
                functools.partial(_fused_token_clip, aggregation=aggregation),
            ),
            "clip sequence": (
                lambda d, a=aggregation: pgjax.clipped_sequence_loss(
                    d["log_probs"],
                    d["old_log_probs"],
                    d["advantages"],
                    mask=d["mask"],
                    aggregation=a,
                    epsilon_low=EPS_LOW,
                    epsilon_high=EPS_HIGH,
                    dual_clip=DUAL_CLIP,
                    ratio="sequence",
                ),
                functools.partial(_fused_sequence_clip, aggregation=aggregation),
            ),
        }
        for kind, (ours, fused) in losses.items():
            pairs[f"{kind} {aggregation}"] = (ours, fused)
            pairs[f"{kind} {aggregation} +grad"] = (_with_gradient(ours), _with_gradient(fused))
    return pairs


def run_groups(rounds: int, min_round_seconds: float, shape=GROUP_SHAPE, aggregations=None):
    data = _group_inputs(shape)
    rows = []
    pairs = _group_pairs() if aggregations is None else _group_pairs(aggregations)
    for name, fns in pairs.items():
        start = time.perf_counter()
        times = _measure(fns, data, rounds, min_round_seconds)
        rows.append(
            {
                "estimator": name,
                "groups": shape[0],
                "completions": shape[1],
                "tokens": shape[2],
                "pgjax_us": times[0] * 1e6,
                "fused_us": times[1] * 1e6,
                "ratio": times[0] / times[1],
                "seconds": time.perf_counter() - start,
            }
        )
        print(f"  {name}: {times[0] * 1e6:.0f} µs, fused {times[1] * 1e6:.0f} µs", flush=True)
    return rows


def print_group_table(rows):
    shape = f"[{rows[0]['groups']}, {rows[0]['completions']}, {rows[0]['tokens']}]"
    header = f"{'estimator ' + shape:<42}" + "".join(
        f"{c:>13}" for c in ("pgjax µs", "fused µs", "pgjax/fused")
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        cells = (f"{r['pgjax_us']:.0f}", f"{r['fused_us']:.0f}", f"{r['ratio']:.2f}")
        print(f"{r['estimator']:<42}" + "".join(f"{c:>13}" for c in cells))
    ratios = [r["ratio"] for r in rows if "naive" not in r["estimator"]]
    print(f"pgjax/fused: worst {max(ratios):.2f}, best {min(ratios):.2f} (target ≤ 1.20)")
    naive = [f"{r['ratio']:.2f}" for r in rows if "naive" in r["estimator"]]
    print(f"against the naive references (no exact zeros, σ may overflow): {', '.join(naive)}")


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
    parser.add_argument(
        "--parts",
        default="rlax,groups",
        help="comma-separated: rlax (against rlax), groups (group and sequence estimators "
        "against hand-fused jnp); default: %(default)s",
    )
    args = parser.parse_args(argv)
    parts = args.parts.split(",")
    if not parts or not set(parts) <= {"rlax", "groups"}:
        parser.error(f"--parts: expected rlax and/or groups, got {args.parts!r}")
    files = [args.json] + ([args.plot] if "rlax" in parts else [])
    output.check_destinations(files=files, on_error=parser.error)
    rounds, seconds = (3, 0.02) if args.quick else (15, 0.1)
    info = machine()
    print(
        f"pgjax estimators — {info['cpu']}, {info['cores']} cores, jax {info['jax']}, "
        f"{info['device']}; median of {rounds} alternating rounds\n"
    )
    results = {"machine": info, "rounds": rounds, "quick": args.quick}
    if "rlax" in parts:
        rows = run(rounds, seconds)
        print_table(rows)
        results["results"] = rows
        plot(rows, args.plot)
    if "groups" in parts:
        if args.quick:  # small shapes, and the losses in GRPO's aggregation only
            group_rows = run_groups(rounds, seconds, QUICK_GROUP_SHAPE, ("sequence_mean",))
        else:
            group_rows = run_groups(rounds, seconds)
        print()
        print_group_table(group_rows)
        results["groups"] = group_rows
    output.write_json(args.json, results)
    print(f"\nwrote {args.json}" + (f" and {args.plot}" if "rlax" in parts else ""))


if __name__ == "__main__":
    main()
