"""The ``pgjax`` command: train, evaluate, compare estimators, list, benchmark.

For example::

    pgjax train ppo CartPole-v1 --seeds 8 --out runs/ppo
    pgjax eval runs/ppo --episodes 20
    pgjax variance ShortCorridor --episodes 10,100,1000 --json v.json --plot v.png
    pgjax envs | pgjax algos | pgjax bench NAME

One module per command; each parses and checks its options and outputs before any
work, and ends a bad command line in one line with exit status 2. Training, saving and
loading live in :mod:`pgjax.algos`, the writers in :mod:`pgjax.output`.

Every command needs the training stack, which ``pip install pgjax`` leaves out: without
it, any command line ends in one line naming the missing modules and the install
command (``pip install "pgjax[train]"``), exit status 2.
"""

from __future__ import annotations

import importlib.util
import sys

from pgjax import output
from pgjax.cli import _options, _signals, bench, evaluate, listing, train, variance


def _parsers():
    from pgjax.runs import registry

    parser = _options.Parser(prog="pgjax", description="Policy-gradient training with pgjax.")
    commands = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=_options.Parser
    )
    runners = {
        "train": (
            train.add_parser(commands, {**registry.ALGORITHMS, **registry.PRESETS}),
            train.run,
        ),
        "eval": (evaluate.add_parser(commands), evaluate.run),
        "variance": (variance.add_parser(commands), variance.run),
        "bench": (bench.add_parser(commands), bench.run),
    }
    listing.add_parsers(commands)
    runners["envs"] = (commands.choices["envs"], listing.run_envs)
    runners["algos"] = (commands.choices["algos"], listing.run_algos)
    return parser, runners


# what the train extra installs (pyproject.toml), imported by every command
TRAINING_STACK = ("flax", "optax", "gymnax", "matplotlib")
COMMANDS = ("train", "eval", "variance", "bench", "envs", "algos")


def missing_training_stack() -> list[str]:
    """The modules of :data:`TRAINING_STACK` that cannot be imported; none is imported
    (gymnax would start JAX's backend before :func:`train.prepare`)."""
    missing = []
    for name in TRAINING_STACK:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            missing.append(name)
    return missing


def main(argv: list[str] | None = None) -> int:
    """Runs the ``pgjax`` command line on `argv` (default ``sys.argv[1:]``).

    Ctrl-C or SIGTERM wherever a command does not handle them itself (its start-up,
    say) ends it in one line, exit status 130 or 143 (:mod:`pgjax.cli._signals`).
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    command = f"pgjax {argv[0]}" if argv and argv[0] in COMMANDS else "pgjax"
    missing = missing_training_stack()
    if missing:
        print(
            f"{command} needs the training extras, which are not installed (no module "
            f'{", ".join(missing)}): pip install "pgjax[train]"',
            file=sys.stderr,
        )
        return _options.USAGE
    with _signals.handled_by(_signals.raise_stop):
        try:
            return _run(argv)
        except KeyboardInterrupt as stop:
            with _signals.ignored():
                print(f"{command}: {_signals.name(stop)}", file=sys.stderr, flush=True)
            return _signals.exit_status(stop)


def _run(argv: list[str]) -> int:
    train.prepare(argv)  # before _parsers(): importing the loops starts JAX's backend
    parser, runners = _parsers()
    args = parser.parse_args(argv)
    command_parser, run = runners[args.command]
    try:
        return run(command_parser, args) or 0
    finally:
        output.release_folders()  # the output folders the command held (--out DIR)
