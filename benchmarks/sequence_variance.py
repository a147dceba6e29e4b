"""The group estimators of sequence training against the group size G, exactly: bias
(cosine and norm ratio of E[ĝ] to ∇J), variance and MSE per completion budget.

On :func:`pgjax.exact.easy_hard_sequence_world` (an easy prompt rewarded for 2/3 of the
uniform policy's completions and a hard one rewarding only the short "a<end>", V = 3,
L = 3) at the uniform policy θ = 0 and at θ ~ N(0, 0.5²) (seed 0), every estimator of
:mod:`pgjax.variance.sequences` (GRPO, GRPO with the sample std, Dr. GRPO, DAPO, GSPO,
RLOO, the group-mean and no baseline) at G = 2, 4, 8, 16, by its exact moments
(:func:`pgjax.exact.group_gradient_moments`): nothing is sampled, so no figure has a
standard error. SNR and MSE are for 64 completions per estimate (64/G groups, each of a
prompt drawn from ρ).

    python benchmarks/sequence_variance.py            # ~2 minutes on 2 cores
    python benchmarks/sequence_variance.py --quick    # G = 2, 4 and three estimators

Writes sequence_variance.json to --out (benchmarks/results) and the figure (cosine, norm
ratio and MSE against G, one line per estimator, at θ = 0) sequence_variance.png to
--figures (default --out).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
from estimators import machine  # benchmarks/ is on sys.path

from pgjax import exact, output
from pgjax.variance import report, sequences

POINTS = ("0", "random")


def theta_at(world: exact.SequenceWorld, point: str) -> jax.Array:
    shape = (world.num_prompts, world.num_prefixes, world.vocab_size)
    if point == "0":
        return jnp.zeros(shape)
    return 0.5 * jax.random.normal(jax.random.key(0), shape)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--figures", default=None, help="folder for the figure (default: --out)")
    args = parser.parse_args(argv)
    figures = args.figures or args.out
    output.check_destinations(folders=[args.out, figures], on_error=parser.error)
    info = machine()
    print(f"Group estimators against G, exactly — {info['cpu']}, {info['cores']} cores\n")
    group_sizes = [2, 4] if args.quick else list(sequences.GROUP_SIZES)
    chosen = ["grpo", "drgrpo", "rloo"] if args.quick else list(sequences.DEFAULT)
    world = exact.easy_hard_sequence_world()
    studies = {}
    for point in POINTS:
        began = time.perf_counter()
        study = sequences.compare(
            world, theta_at(world, point), estimators=chosen, group_sizes=group_sizes
        )
        wall = time.perf_counter() - began
        studies[point] = study
        print(
            f"easy-hard world (2 prompts, V = 3, L = 3), θ = {point}: "
            f"{wall:.1f} s (compilation included)"
        )
        print(report.sequences_table(study) + "\n")
    os.makedirs(args.out, exist_ok=True)
    json_path = os.path.join(args.out, "sequence_variance.json")
    output.write_json(
        json_path,
        {
            "machine": info,
            "world": "easy_hard",
            "theta": {point: json.loads(report.sequences_json(s)) for point, s in studies.items()},
        },
    )
    figure_path = os.path.join(figures, "sequence_variance.png")
    report.plot_sequences(
        studies["0"], figure_path, title="easy-hard sequence world, θ = 0: group estimators"
    )
    print(f"wrote {json_path} and {figure_path}")


if __name__ == "__main__":
    main()
