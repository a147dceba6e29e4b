"""``pgjax eval DIR``: the saved policy of a run, every seed, over whole episodes."""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
from typing import TYPE_CHECKING, Any

from pgjax.cli import _options, _signals

if TYPE_CHECKING:
    from pgjax.runs.store import SavedPolicy


def add_parser(commands: argparse._SubParsersAction) -> argparse.ArgumentParser:
    evaluate = commands.add_parser(
        "eval",
        help="evaluate the policy a pgjax train run saved",
        description="Run the final policy of every seed of a `pgjax train --out DIR` run (or "
        "of one of its checkpoint files) for whole episodes and report the "
        "return per seed, mean ± sample standard deviation over the episodes. The "
        "episodes are as long as the run trained them (--max-steps to change). Ctrl-C "
        "stops it (exit status 130).",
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
        help="cap the episodes at T steps (default: the episode length the run trained "
        "with, its config's max_episode_steps where it has one, else the env's time limit)",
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


@dataclasses.dataclass(frozen=True)
class EvalRequest:
    """One evaluation, every option checked and the output made writable."""

    saved: SavedPolicy
    episodes: int
    max_steps: int  # the episodes' length cap
    length_source: str  # why that cap, as the header says it
    deterministic: bool
    seed: int
    json: pathlib.Path | None


def request(parser: _options.Parser, args: argparse.Namespace) -> EvalRequest:
    """The saved policy of DIR, the episodes' length, and where the JSON goes."""
    from pgjax.runs import store

    try:
        saved = store.load(args.run)
    except store.RunError as error:
        parser.error(f"DIR {error}")
    target = args.json or (args.run / "evaluation.json" if args.run.is_dir() else None)
    if target is not None:
        _options.output_file(parser, "--json", target)
    max_steps, source = episode_length(saved, args.max_steps)
    return EvalRequest(
        saved, args.episodes, max_steps, source, args.deterministic, args.seed, target
    )


def episode_length(saved: SavedPolicy, asked: int | None) -> tuple[int, str]:
    """The cap on the evaluation's episodes, and why: `asked` (--max-steps), else the
    length the run trained its episodes to (its config's ``max_episode_steps``, e.g.
    APG's 50), else the env's time limit; never beyond the time limit."""
    limit = int(saved.env_params.max_steps_in_episode)
    trained = getattr(saved.spec.config, "max_episode_steps", None)
    if asked is not None:
        return min(asked, limit), "--max-steps"
    if trained is not None and trained < limit:
        return trained, (
            f"as the run trained: its max_episode_steps, where the env's limit is {limit}; "
            "--max-steps T for another"
        )
    return limit, "the env's time limit"


def run(parser: _options.Parser, args: argparse.Namespace) -> int:
    """The request, then its steps: evaluate, print, write."""

    def work() -> int:
        evaluation = request(parser, args)
        rows = _evaluate(evaluation)
        _print(evaluation, rows)
        if evaluation.json is not None:
            _write(parser, evaluation, rows)
        return 0

    return _signals.stops_cleanly("pgjax eval", work, "nothing was written")


def _evaluate(request: EvalRequest) -> tuple[Any, list[dict]]:
    """Every seed's episodes: ``(store.Evaluation, one summary row per seed)``."""
    import jax

    from pgjax.runs import store

    evaluation = store.evaluate(
        request.saved,
        jax.random.key(request.seed),
        episodes=request.episodes,
        deterministic=request.deterministic,
        max_steps=request.max_steps,
    )
    rows = [
        {"seed": seed, **row}
        for seed, row in zip(request.saved.spec.seeds, evaluation.summary(), strict=True)
    ]
    return evaluation, rows


def _print(request: EvalRequest, evaluated: tuple[Any, list[dict]]) -> None:
    saved, (_, rows) = request.saved, evaluated
    mode = "greedy actions" if request.deterministic else "sampled actions"
    print(
        f"{saved.spec.algo} on {saved.spec.env}, after {saved.step} updates "
        f"({saved.source}); {request.episodes} episodes per seed of at most "
        f"{request.max_steps} steps ({request.length_source}), {mode}"
    )
    print(f"{'seed':>6}  {'mean return':>11}  {'± sd':>8}")
    for row in rows:
        print(f"{row['seed']:>6}  {row['mean_return']:>11.2f}  {row['std_return']:>8.2f}")


def _write(parser, request: EvalRequest, evaluated: tuple[Any, list[dict]]) -> None:
    from pgjax import output

    saved, (evaluation, rows) = request.saved, evaluated
    assert request.json is not None
    try:
        output.write_json(
            request.json,
            {
                "source": str(saved.source),
                "algo": saved.spec.algo,
                "env": saved.spec.env,
                "updates": saved.step,
                "episodes": request.episodes,
                "max_steps": request.max_steps,
                "deterministic": request.deterministic,
                "returns": evaluation.returns,
                "per_seed": rows,
            },
        )
    except OSError as error:
        parser.fault(f"cannot write {request.json}: {error.strerror}")
    print(f"wrote {request.json}")
