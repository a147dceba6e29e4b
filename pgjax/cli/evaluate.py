"""``pgjax eval DIR``: the saved policy of a run, every seed, over whole episodes."""

from __future__ import annotations

import argparse
import pathlib

from pgjax.cli import _options


def add_parser(commands: argparse._SubParsersAction) -> argparse.ArgumentParser:
    evaluate = commands.add_parser(
        "eval",
        help="evaluate the policy a pgjax train run saved",
        description="Run the final policy of every seed of a `pgjax train --out DIR` run (or "
        "of one of its checkpoint files) for whole episodes and report the "
        "return per seed, mean ± sample standard deviation over the episodes.",
    )
    evaluate.add_argument(
        "run",
        metavar="DIR",
        type=pathlib.Path,
        help="a run folder, its policy.msgpack, or a checkpoint file in it",
    )
    evaluate.add_argument(
        "--episodes",
        type=_options.positive_int,
        default=10,
        metavar="N",
        help="episodes per seed (default 10)",
    )
    evaluate.add_argument(
        "--deterministic",
        action="store_true",
        help="act greedily (argmax, or the Gaussian mean) instead of sampling",
    )
    evaluate.add_argument(
        "--max-steps",
        type=_options.positive_int,
        metavar="T",
        help="cap the episodes at T steps (default: the env's time limit)",
    )
    evaluate.add_argument(
        "--seed",
        type=_options.int_at_least(0),
        default=0,
        metavar="S",
        help="the evaluation's PRNG seed (default 0)",
    )
    evaluate.add_argument(
        "--json",
        type=pathlib.Path,
        metavar="PATH",
        help="where to write the figures as JSON (default: DIR/evaluation.json for a run folder)",
    )
    return evaluate


def run(parser: _options.Parser, args: argparse.Namespace) -> int:
    import jax

    from pgjax import output
    from pgjax.runs import store

    try:
        saved = store.load(args.run)
    except store.RunError as error:
        parser.error(f"DIR {error}")
    target = args.json or (args.run / "evaluation.json" if args.run.is_dir() else None)
    if target is not None:
        _options.output_file(parser, "--json", target)
    evaluation = store.evaluate(
        saved,
        jax.random.key(args.seed),
        episodes=args.episodes,
        deterministic=args.deterministic,
        max_steps=args.max_steps,
    )
    rows = [
        {"seed": seed, **row}
        for seed, row in zip(saved.spec.seeds, evaluation.summary(), strict=True)
    ]
    mode = "greedy actions" if args.deterministic else "sampled actions"
    print(
        f"{saved.spec.algo} on {saved.spec.env}, after {saved.step} updates "
        f"({saved.source}); {args.episodes} episodes per seed, {mode}"
    )
    print(f"{'seed':>6}  {'mean return':>11}  {'± sd':>8}")
    for row in rows:
        print(f"{row['seed']:>6}  {row['mean_return']:>11.2f}  {row['std_return']:>8.2f}")
    if target is not None:
        try:
            output.write_json(
                target,
                {
                    "source": str(saved.source),
                    "algo": saved.spec.algo,
                    "env": saved.spec.env,
                    "updates": saved.step,
                    "episodes": args.episodes,
                    "deterministic": args.deterministic,
                    "returns": evaluation.returns,
                    "per_seed": rows,
                },
            )
        except OSError as error:
            parser.fault(f"cannot write {target}: {error.strerror}")
        print(f"wrote {target}")
    return 0
