"""Training throughput against device count: PPO and ES sharded by pgjax.runs.sharding.

The work is held fixed — 8 seeds of PPO (CartPole-v1, 16 envs × 128 steps, 4 epochs ×
4 minibatches, per-env minibatches) and 8 seeds of ES (population 64, 200-step
episodes) — and laid out over 1, 2, 4 and 8 devices in two ways:

- **seeds**: the devices split the seeds (``make_mesh(8, env_shards=1)``); the seeds are
  independent, so nothing is communicated;
- **envs**: the devices split each seed's environments (PPO) or population (ES)
  (``env_shards=d``); every PPO minibatch step all-reduces the gradient, every ES
  generation gathers the fitness and all-reduces the gradient.

Without accelerators the devices are emulated CPU devices
(``--xla_force_host_platform_device_count``, set by this script before JAX starts),
all sharing this machine's cores: no speed-up is possible, and the table shows what the
layouts cost — the collectives, the smaller per-device work, one thread per device.
On a machine with several GPUs the same script measures real scaling.

Each layout is compiled apart (timed), then its update loop (``_speed.update_loop``: the
trainer's update in a ``fori_loop``) is calibrated to about ``--target-s`` seconds a
call and timed in ``--repeats`` calls alternating with the other layouts of the same
algorithm; medians. The compiled program's collectives are counted from its HLO.

    python benchmarks/devices.py             # ~5 minutes on 2 CPU cores
    python benchmarks/devices.py --quick     # one call each, 1 and 2 devices
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time

MAX_DEVICES = 8
if "jax" not in sys.modules and "--xla_force_host_platform_device_count" not in os.environ.get(
    "XLA_FLAGS", ""
):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={MAX_DEVICES}"
    )

import _speed  # noqa: E402  benchmarks/ is on sys.path when run as a script
import jax  # noqa: E402
from estimators import machine  # noqa: E402

import pgjax  # noqa: E402
from pgjax import output  # noqa: E402
from pgjax.algos import es, ppo  # noqa: E402
from pgjax.runs import sharding  # noqa: E402

NUM_SEEDS = 8
COLLECTIVES = ("all-reduce", "all-gather", "all-to-all", "collective-permute")


def trainers(env, env_params):
    return {
        "ppo": ppo.make_train(
            ppo.PPOConfig(num_envs=16, num_steps=128, shuffle="per_env"), env, env_params
        ),
        "es": es.make_train(
            es.ESConfig(population_size=64, max_episode_steps=200), env, env_params
        ),
    }


def compile_layout(trainer, mesh):
    """``(loop, state, compile_s, collectives)`` of `trainer`'s update loop over `mesh`."""
    run = _speed.update_loop(trainer)
    keys = jax.random.split(jax.random.key(0), NUM_SEEDS)
    with sharding.on_mesh(keys, mesh) as placed_keys:
        state = jax.jit(sharding.vmap_seeds(trainer.init))(placed_keys)
        loop = jax.vmap(run, in_axes=(0, None), spmd_axis_name=sharding.SEED_AXIS)
        start = time.perf_counter()
        compiled = jax.jit(loop).lower(state, 1).compile()
        compile_s = time.perf_counter() - start
    text = compiled.as_text()
    collectives = {op: len(re.findall(rf" {op}\(", text)) for op in COLLECTIVES}
    return compiled, state, compile_s, collectives


def measure(name, trainer, counts, target_s, repeats):
    layouts = {}
    for devices in counts:
        for layout in ("seeds", "envs"):
            if devices == 1 and layout == "envs":
                continue  # one device: the two layouts are the same program
            env_shards = devices if layout == "envs" else 1
            mesh = sharding.make_mesh(
                NUM_SEEDS, env_shards=env_shards, devices=jax.devices()[:devices]
            )
            layouts[(devices, layout)] = (mesh, *compile_layout(trainer, mesh))
            print(
                f"  {name}: compiled {devices} device(s), {layout} layout "
                f"({layouts[(devices, layout)][3]:.1f} s)",
                file=sys.stderr,
                flush=True,
            )
    _, base_loop, base_state, *_ = layouts[(counts[0], "seeds")]
    updates = _speed.calibrate(base_loop, lambda n: (base_state, n), target_s)
    calls = {key: (loop, (state, updates)) for key, (_, loop, state, *_) in layouts.items()}
    times = _speed.alternate(calls, repeats)
    steps = NUM_SEEDS * trainer.steps_per_update * updates
    rows = []
    for (devices, layout), (mesh, _, _, compile_s, collectives) in layouts.items():
        seconds = _speed.median(times[(devices, layout)])
        rows.append(
            {
                "algo": name,
                "devices": devices,
                "layout": layout,
                "mesh": dict(mesh.shape),
                "updates": updates,
                "seconds": seconds,
                "steps_per_s": steps / seconds,
                "compile_s": compile_s,
                "collectives": collectives,
                "all_times": times[(devices, layout)],
            }
        )
    base = next(r["steps_per_s"] for r in rows if r["devices"] == counts[0])
    for row in rows:
        row["relative"] = row["steps_per_s"] / base
    return rows


def print_table(rows):
    header = (
        f"{'algo':<5} {'devices':>7} {'layout':<6} {'mesh':<11} {'steps/s':>11} "
        f"{'vs 1':>6} {'compile s':>9}  collectives in the program"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        ops = ", ".join(f"{n} {op}" for op, n in r["collectives"].items() if n) or "none"
        mesh = f"{r['mesh']['seeds']}×{r['mesh']['envs']}"
        print(
            f"{r['algo']:<5} {r['devices']:>7} {r['layout']:<6} {mesh:<11} "
            f"{r['steps_per_s']:>11,.0f} {r['relative']:>5.2f}× {r['compile_s']:>9.1f}  {ops}"
        )


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    algos = list(dict.fromkeys(r["algo"] for r in rows))
    fig, axes = plt.subplots(1, len(algos), figsize=(4.5 * len(algos), 3.4), squeeze=False)
    for ax, algo in zip(axes[0], algos, strict=True):
        for layout, marker in (("seeds", "o"), ("envs", "s")):
            points = sorted(
                (r["devices"], r["steps_per_s"])
                for r in rows
                if r["algo"] == algo and (r["layout"] == layout or r["devices"] == 1)
            )
            ax.plot(*zip(*points, strict=True), marker=marker, label=f"split {layout}")
        ax.set(xscale="log", xlabel="devices", ylabel="env steps / s", title=algo.upper())
        counts = sorted({r["devices"] for r in rows if r["algo"] == algo})
        ax.minorticks_off()
        ax.set_xticks(counts, labels=[str(count) for count in counts])
        ax.legend()
    fig.suptitle(f"fixed work over {jax.devices()[0].platform} devices")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="1 and 2 devices, short calls, one repeat: a smoke test",
    )
    parser.add_argument("--algos", nargs="+", default=["ppo", "es"], choices=["ppo", "es"])
    parser.add_argument(
        "--target-s", type=float, default=1.5, help="seconds per timed call (default 1.5)"
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", default="benchmarks/results/devices.json")
    parser.add_argument("--plot", default="benchmarks/results/devices.png")
    args = parser.parse_args(argv)
    output.check_destinations(files=[args.json, args.plot], on_error=parser.error)
    available = len(jax.devices())
    counts = [d for d in (1, 2, 4, 8) if d <= available and (not args.quick or d <= 2)]
    target_s, repeats = (0.05, 1) if args.quick else (args.target_s, args.repeats)

    env, env_params = pgjax.envs.make("CartPole-v1")
    load_start = _speed.load_average()
    rows = []
    for name in args.algos:
        rows += measure(name, trainers(env, env_params)[name], counts, target_s, repeats)
    print_table(rows)
    result = {
        "machine": machine(),
        "devices": [str(d) for d in jax.devices()],
        "load_average": {"start": load_start, "end": _speed.load_average()},
        "rows": rows,
    }
    _speed.save(result, args.json, args.plot, lambda path: plot(rows, path))


if __name__ == "__main__":
    main()
