"""``pgjax bench NAME``: one of the benchmark scripts of a source checkout."""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pgjax.cli import _options


BENCHMARKS = (
    "estimators",
    "throughput",
    "many_runs",
    "deadlock",
    "scaling",
    "devices",
    "floor",
    "learning",
    "calibrate_learning",
    "reinforce",
    "population",
    "impala",
    "group_training",
    "variance",
    "variance_along_training",
    "offpolicy_variance",
    "sequence_variance",
    "truncation",
    "pathwise",
)


def add_parser(commands: argparse._SubParsersAction) -> argparse.ArgumentParser:
    bench = commands.add_parser(
        "bench",
        help="run one of the benchmark scripts of benchmarks/",
        description="Run benchmarks/NAME.py with the given options (each prints a table and "
        "writes JSON and a plot; `pgjax bench NAME --help` for its options). "
        "Needs the source checkout: pip install -e . from a clone of pgjax.",
        epilog="benchmarks: " + ", ".join(BENCHMARKS),
    )
    bench.add_argument("name", metavar="NAME", help=f"the benchmark: {', '.join(BENCHMARKS)}")
    bench.add_argument(
        "options", nargs=argparse.REMAINDER, help="passed to the benchmark (e.g. --quick)"
    )
    return bench


def directory() -> pathlib.Path:
    import pgjax

    return pathlib.Path(pgjax.__file__).resolve().parents[1] / "benchmarks"


def run(parser: _options.Parser, args: argparse.Namespace) -> int:
    from pgjax.envs import did_you_mean

    if args.name not in BENCHMARKS:
        parser.error(
            f"NAME: no benchmark {args.name!r}{did_you_mean(args.name, BENCHMARKS)}; "
            f"the benchmarks are {', '.join(BENCHMARKS)}"
        )
    script = directory() / f"{args.name}.py"
    if not script.is_file():
        parser.error(
            f"no {script}: pgjax bench runs the scripts of a source checkout "
            "(git clone, then pip install -e .)"
        )
    # its own process, as `python benchmarks/NAME.py`: the script's folder comes first on
    # its path, where its shared helpers are, and its exit status is ours
    return subprocess.call([sys.executable, str(script), *args.options])
