"""Many runs at the machine's limit: seeds over every core, sweeps, the compile cache, rejax.

Every measurement is a whole ``pgjax train`` command in a fresh process, timed from the
outside (process start to exit: imports, compilation, training, files), as a user sees
it, progress reports included (the default: the run in ten compiled chunks). PPO on
CartPole-v1 with PureJaxRL's settings (``PPOConfig()``, 500k steps per seed unless
``--steps``). Each command gets a compile cache of its own, empty at its start (cold),
except where the cache is what is measured. Measured side by side, in one run:

1. ``--seeds 8``, the default (one XLA:CPU device per core), against ``--devices 1``;
   the default runs ``--pairs`` times, alternating with rejax (item 5): medians;
2. the default ``--seeds 8`` against 8 sequential ``--seeds 1`` commands (one cache
   shared by the 8, as a user rerunning the command gets: the first compiles, the rest
   load it);
3. a sweep of 3 learning rates × 4 seeds against 12 seeds of one config;
4. compilation cold and warm: a one-update run twice on one cache;
5. rejax 0.1.3's 8 seeds in one ``jit(vmap(train))``, alternating with the default (its
   own virtual environment, see ``throughput.py``; skipped without it), with the XLA
   scheduler flag so it cannot hang;
6. scaling with cores: ``--seeds 8`` pinned to 1, 2, 4, … real cores with ``taskset``
   (one device per core), then emulated devices beyond the cores, up to 8.

Solve rate: seeds whose final return (the summary's, last 10% of updates) is ≥ 475.

    python benchmarks/many_runs.py                    # ~17 minutes on 2 CPU cores
    python benchmarks/many_runs.py --quick            # 50k steps: a smoke test
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
SOLVED = 475.0
REJAX_PYTHON = "/tmp/rejax_venv/bin/python"


def _env(cache: str, **extra) -> dict:
    env = {
        name: value
        for name, value in os.environ.items()
        if name
        not in (
            "XLA_FLAGS",
            "JAX_NUM_CPU_DEVICES",
            "NPROC",
            "JAX_COMPILATION_CACHE_DIR",
            "PGJAX_NO_COMPILE_CACHE",
        )
    }
    return {**env, "XDG_CACHE_HOME": cache, **extra}


def pgjax_train(args: list[str], cache: str, prefix: tuple[str, ...] = ()) -> dict:
    """One ``pgjax train`` command (after `prefix`, e.g. ``taskset -c 0``): wall seconds
    and the summary of its metrics.json."""
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        done = subprocess.run(
            [
                *prefix,
                sys.executable,
                "-m",
                "pgjax",
                "train",
                "ppo",
                "CartPole-v1",
                *args,
                "--out",
                out,
            ],
            env=_env(cache),
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - start
        if done.returncode:
            raise RuntimeError(f"pgjax train {' '.join(args)} failed:\n{done.stderr[-3000:]}")
        name = "sweep.json" if "--sweep" in args else "metrics.json"
        with open(os.path.join(out, name)) as file:
            contents = json.load(file)
    if "--sweep" in args:
        finals = [value for row in contents["summary"] for value in row["final_returns"]]
        mesh = None
    else:
        finals = [row["final_return"] for row in contents["summary"]]
        mesh = contents["mesh"]
    return {
        "args": args,
        "wall_s": wall,
        "final_returns": finals,
        "mesh": mesh,
        "solved": int(np.sum(np.nan_to_num(finals) >= SOLVED)),
    }


def cold(args: list[str], prefix: tuple[str, ...] = ()) -> dict:
    with tempfile.TemporaryDirectory() as cache:
        return pgjax_train(args, cache, prefix)


def core_scaling(budget: list[str]) -> dict:
    """``--seeds 8`` pinned to 1, 2, 4, … real cores (``taskset``; pgjax then makes one
    device per core), then on every core with emulated devices beyond, up to 8."""
    cores = sorted(os.sched_getaffinity(0))
    rows = {}
    count = 1
    while count <= min(len(cores), 8):
        pinned = ",".join(str(core) for core in cores[:count])
        rows[f"{count} core(s), taskset -c {pinned}"] = cold(
            [*budget, "--seeds", "8"], prefix=("taskset", "-c", pinned)
        )
        count *= 2
    while count <= 8:
        rows[f"{count} emulated devices on {len(cores)} cores"] = cold(
            [*budget, "--seeds", "8", "--devices", str(count)]
        )
        count *= 2
    return rows


def rejax_seeds(steps: int, seeds: int) -> dict | None:
    if not os.path.exists(REJAX_PYTHON):
        return None
    sys.path.insert(0, HERE)
    import throughput  # the settings mapping, pgjax's PPOConfig -> rejax's names

    from pgjax.algos import ppo

    settings = throughput.rejax_settings(ppo.PPOConfig(total_timesteps=steps))
    with tempfile.TemporaryDirectory() as cache:
        env = _env(cache, XLA_FLAGS="--xla_cpu_enable_concurrency_optimized_scheduler=false")
        start = time.perf_counter()
        done = subprocess.run(
            [
                REJAX_PYTHON,
                os.path.join(HERE, "_rejax_ppo.py"),
                "--settings",
                json.dumps(settings),
                "--seeds",
                str(seeds),
            ],
            env=env,
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - start
    if done.returncode:
        raise RuntimeError(f"rejax worker failed:\n{done.stderr[-3000:]}")
    record = json.loads(done.stdout.strip().splitlines()[-1])
    finals = record["final_returns"]
    return {
        "wall_s": wall,
        "compile_s": record["compile_s"],
        "run_s": record["run_s"],
        "final_returns": finals,
        "solved": int(np.sum(np.asarray(finals) >= SOLVED)),
    }


def median_run(runs: list[dict]) -> dict:
    """The run of median wall time (of an odd count; the lower middle of an even one)."""
    return sorted(runs, key=lambda run: run["wall_s"])[(len(runs) - 1) // 2]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="50k steps per seed")
    parser.add_argument("--steps", type=int, default=None, help="steps per seed")
    parser.add_argument(
        "--pairs",
        type=int,
        default=3,
        help="alternating pgjax-default / rejax pairs of 8 seeds (medians)",
    )
    parser.add_argument("--json", default="benchmarks/results/many_runs.json")
    args = parser.parse_args(argv)
    steps = args.steps or (50_000 if args.quick else 500_000)
    budget = ["--steps", str(steps)]
    sys.path.insert(0, HERE)
    from estimators import machine

    result = {"steps_per_seed": steps, "date": time.strftime("%Y-%m-%d"), "machine": machine()}
    # pgjax's default and rejax alternate, `--pairs` times, so drift hits both; medians
    pairs = [(cold([*budget, "--seeds", "8"]), rejax_seeds(steps, 8)) for _ in range(args.pairs)]
    result["seeds8_default"] = median_run([pgjax_run for pgjax_run, _ in pairs])
    result["rejax_seeds8"] = (
        median_run([rejax_run for _, rejax_run in pairs]) if pairs[0][1] else None
    )
    result["pairs_wall_s"] = [[a["wall_s"], b and b["wall_s"]] for a, b in pairs]
    result["seeds8_one_device"] = cold([*budget, "--seeds", "8", "--devices", "1"])
    with tempfile.TemporaryDirectory() as cache:
        runs = [
            pgjax_train([*budget, "--seeds", "1", "--seed", str(seed)], cache) for seed in range(8)
        ]
    result["sequential8"] = {
        "wall_s": sum(run["wall_s"] for run in runs),
        "walls_s": [run["wall_s"] for run in runs],
        "solved": sum(run["solved"] for run in runs),
    }
    result["sweep_3x4"] = cold(
        [*budget, "--seeds", "4", "--sweep", "learning_rate=2.5e-4,1e-3,1e-4"]
    )
    result["seeds12"] = cold([*budget, "--seeds", "12"])
    with tempfile.TemporaryDirectory() as cache:
        one_update = ["--steps", "512", "--seeds", "1"]
        result["compile_cold"] = pgjax_train(one_update, cache)
        result["compile_warm"] = pgjax_train(one_update, cache)
    result["cores"] = core_scaling(budget) if shutil.which("taskset") else None

    default = result["seeds8_default"]["wall_s"]
    result["ratios"] = {
        "one_device / default (8 seeds)": result["seeds8_one_device"]["wall_s"] / default,
        "8 sequential / default 8 seeds": result["sequential8"]["wall_s"] / default,
        "sweep 3x4 / 12 seeds": result["sweep_3x4"]["wall_s"] / result["seeds12"]["wall_s"],
        "cold / warm one-update run": (
            result["compile_cold"]["wall_s"] / result["compile_warm"]["wall_s"]
        ),
    }
    if result["rejax_seeds8"]:
        result["ratios"]["rejax / pgjax default (8 seeds)"] = (
            result["rejax_seeds8"]["wall_s"] / default
        )

    print(f"{'command':<44} {'wall s':>8} {'solved':>7}")
    for name in (
        "seeds8_default",
        "seeds8_one_device",
        "sequential8",
        "sweep_3x4",
        "seeds12",
        "compile_cold",
        "compile_warm",
        "rejax_seeds8",
    ):
        row = result[name]
        if row is None:
            print(f"{name:<44} {'(no rejax venv)':>16}")
            continue
        total = 12 if name in ("sweep_3x4", "seeds12") else 8 if "8" in name else 1
        print(f"{name:<44} {row['wall_s']:>8.1f} {row['solved']:>4}/{total}")
    for name, row in (result["cores"] or {}).items():
        print(f"{name:<44} {row['wall_s']:>8.1f} {row['solved']:>4}/8  mesh {row['mesh']}")
    for name, ratio in result["ratios"].items():
        print(f"{name:<44} {ratio:>8.2f}×")
    from pgjax import output

    output.ensure_file(args.json)
    output.write_json(args.json, result)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
