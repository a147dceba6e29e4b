"""The estimator comparison: ShortCorridor against its exact gradient, CartPole-v1 against
a large-sample reference, and how long each study takes.

1. ShortCorridor (time limit 128, truncation probability ≈ 2·10⁻⁶ at θ = 0): ten
   estimators of the registry on 10⁶ episodes — 1000 repeats of 1000 episodes, every
   on-policy estimator from the same episodes — timed including compilation.
2. CartPole-v1 at flax's initialisation of a 64-64 actor-critic: a reference from 2²⁰
   state-action samples, then the cosine of n-sample estimates to it for n up to 2¹⁶.

    python benchmarks/variance.py            # ~1.5 minutes
    python benchmarks/variance.py --quick    # small sizes, a smoke test
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
from estimators import machine  # benchmarks/ is on sys.path

from pgjax import output, variance
from pgjax.variance import report, sampled, tabular

TEN = [
    "episode_return",
    "reward_to_go",
    "mean_baseline",
    "optimal_baseline",
    "true_v_baseline",
    "learned_v_baseline",
    "n_step(4)",
    "gae(0)",
    "gae(0.9)",
    "qac_true_q",
]


def short_corridor(episodes: int, repeats: int) -> tuple[dict, float]:
    problem = tabular.tabular_problem("ShortCorridor", max_steps=128)
    theta = jnp.zeros(problem.num_parameters)
    start = time.perf_counter()
    results = variance.compare(
        tabular.estimators(problem, TEN),
        theta,
        num_samples=episodes,
        repeats=repeats,
        key=jax.random.key(0),
        reference=tabular.exact_gradient(problem, theta),
    )
    return results, time.perf_counter() - start


def cartpole(sizes: list[int], repeats: int, reference_samples: int) -> tuple[dict, float]:
    problem = sampled.sampled_problem("CartPole-v1")
    theta = sampled.init_params(problem, jax.random.key(0))
    family = sampled.estimators(problem)
    start = time.perf_counter()
    per_repeat = min(reference_samples, 65536)
    reference, _ = variance.large_sample_reference(
        lambda k, p, n: family["sampled"].estimate(k, p, n)["reward_to_go"],
        theta,
        num_samples=per_repeat,
        repeats=reference_samples // per_repeat,
        key=jax.random.key(1),
    )
    results = variance.compare(
        family,
        theta,
        num_samples=sizes,
        repeats=repeats,
        key=jax.random.key(2),
        reference=reference,
    )
    return results, time.perf_counter() - start


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args(argv)
    output.check_destinations(folders=[args.out], on_error=parser.error)
    info = machine()
    print(f"Estimator comparison — {info['cpu']}, {info['cores']} cores, jax {info['jax']}\n")
    episodes, repeats = (100, 100) if args.quick else (1000, 1000)
    corridor, corridor_s = short_corridor(episodes, repeats)
    print(
        f"1. ShortCorridor, θ = 0, exact reference: {len(corridor)} estimators × "
        f"{episodes * repeats:,} episodes in {corridor_s:.1f} s (compilation included)"
    )
    print(report.table(corridor))
    sizes, cart_repeats, reference_samples = (
        ([256, 1024], 4, 4096) if args.quick else ([1024, 8192, 65536], 32, 1 << 20)
    )
    cart, cart_s = cartpole(sizes, cart_repeats, reference_samples)
    print(
        f"\n2. CartPole-v1, initial 64-64 actor-critic, reference: {reference_samples:,} "
        f"samples of reward_to_go; curve to n = {sizes[-1]:,} × {cart_repeats} repeats in "
        f"{cart_s:.1f} s (compilation included)"
    )
    print(report.table(cart))
    os.makedirs(args.out, exist_ok=True)
    for name, results, seconds in (
        ("variance_short_corridor", corridor, corridor_s),
        ("variance_cartpole", cart, cart_s),
    ):
        with open(os.path.join(args.out, f"{name}.json"), "w") as f:
            f.write(report.to_json(results, machine=info, wall_time_s=seconds))
        report.plot(results, os.path.join(args.out, f"{name}.png"), title=name)
    print(f"\nwrote {args.out}/variance_short_corridor.* and variance_cartpole.* (json, png)")


if __name__ == "__main__":
    main()
