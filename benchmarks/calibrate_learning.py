"""Calibrate `learning.py`'s bars: each task's solve count on seeds it is never judged on.

`learning.py` judges each task on the 8 seeds split from ``jax.random.key(0)`` against a
``need`` that follows, by the rule in its docstring, from ``Task.calibrated``: the number
of 16 seeds split from key 1 that ended at or above the threshold. This script measures
those counts (``--key``, default 1, never 0), prints each task's count and the bar it
gives beside the one it had, each bar's false-alarm probability if the solve rate is p̂,
and its chance of failing a task whose solve rate halves. The counts are then copied
into ``Task.calibrated`` in ``learning.TASKS``, with the date. A task whose config
changes must be recalibrated.

    python benchmarks/calibrate_learning.py                 # every task, 16 seeds (~1 hour)
    python benchmarks/calibrate_learning.py --tasks ppo-cartpole --seeds 4
"""

from __future__ import annotations

import argparse
import dataclasses
import os

import jax

import pgjax

if __name__ == "__main__":
    pgjax.use_cpu_cores()

import learning  # benchmarks/ is on sys.path when run as a script
from estimators import machine

from pgjax import output


def bars(solved_by_task: dict) -> dict:
    """The bar each measured count gives (the other tasks keeping theirs), its false-alarm
    probability, and its chance of failing a task whose solve rate halves."""
    tasks = dict(learning.TASKS)
    for name, solved in solved_by_task.items():
        if tasks[name].calibrated is not None:  # a task the bar does not measure stays so
            tasks[name] = dataclasses.replace(tasks[name], calibrated=solved)
    count = learning.calibrated_tasks(tasks)
    out = {}
    for name in solved_by_task:
        k = learning.need(tasks[name], tasks=count)
        p = learning.solve_rate(tasks[name].calibrated or 0)
        out[name] = {
            "calibrated": solved_by_task[name],
            "need": k,
            "false_alarm": 1 - learning.binomial_tail(k, 8, p) if k else 0.0,
            "fails_halved_rate": 1 - learning.binomial_tail(k, 8, p / 2) if k else 0.0,
        }
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--tasks", nargs="+", default=list(learning.TASKS), choices=list(learning.TASKS)
    )
    parser.add_argument("--seeds", type=int, default=learning.CALIBRATION_SEEDS)
    parser.add_argument(
        "--key",
        type=int,
        default=learning.CALIBRATION_KEY,
        help="calibration key; learning.py judges key 0 (default: %(default)s)",
    )
    parser.add_argument(
        "--out",
        default="benchmarks/results",
        help="folder for learning_calibration.json (default: %(default)s)",
    )
    args = parser.parse_args(argv)
    if args.key == 0:
        parser.error("--key 0 is the key learning.py judges: calibrate on another")
    output.check_destinations(folders=[args.out], on_error=parser.error)
    info = machine()
    json_path = os.path.join(args.out, "learning_calibration.json")
    print(
        f"calibrating learning.py's bars — {info['cpu']}, {info['cores']} cores, "
        f"{args.seeds} seeds of key {args.key} per task\n"
    )
    print(learning.table_header(), flush=True)
    rows = []
    for name in args.tasks:
        rows.append(
            learning.run_task(
                name, learning.TASKS[name], args.seeds, jax.random.key(args.key), judge=False
            )
        )
        print(learning.table_row(rows[-1]), flush=True)
        output.write_json(
            json_path,
            {
                "machine": info,
                "key": args.key,
                "complete": len(rows) == len(args.tasks),
                "results": rows,
            },
        )
    if args.seeds != learning.CALIBRATION_SEEDS:
        print(f"\n(bars follow from {learning.CALIBRATION_SEEDS} seeds: none from {args.seeds})")
        return
    table = bars({r["task"]: r["solved"] for r in rows})
    print(
        f"\n{'task':<29}{'solved':>8}{'need (of 8)':>13}{'was':>5}{'false alarm':>13}"
        f"{'fails at p̂/2':>14}"
    )
    for name, b in table.items():
        print(
            f"{name:<29}{b['calibrated']:>5}/{args.seeds:<2}{b['need']:>13}"
            f"{learning.need(learning.TASKS[name]):>5}{b['false_alarm']:>13.4f}"
            f"{b['fails_halved_rate']:>14.2f}"
        )
    expected = sum(b["false_alarm"] for b in table.values())
    print(
        f"\nexpected false alarms in a run of these tasks: {expected:.3f} "
        f"(family-wise α = {learning.FAMILY_ALPHA})"
    )
    output.write_json(
        json_path,
        {
            "machine": info,
            "key": args.key,
            "complete": True,
            "results": rows,
            "bars": table,
            "expected_false_alarms": expected,
        },
    )
    print(f"wrote {json_path}")


if __name__ == "__main__":
    main()
