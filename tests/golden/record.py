"""Golden metrics: every loop, two seeds, a few updates, a fixed key, on CPU.

``python -m tests.golden.record [ALGO …]`` writes ``tests/golden/metrics-<fingerprint>.npz``: the
metrics of every update and the final parameters of each algorithm's tiny run, recorded
on this machine's kind of CPU at the suite's code generation (tests/codegen.py, set here
before jax starts, as tests/conftest.py sets it for the suite). XLA:CPU compiles for the
host's instruction set, and the vector widths and fused multiply-adds it picks change the
order of float roundings, so the same program gives the same bits only on the same kind
of CPU compiled with the same code-generation flags (:func:`fingerprint` names both).
tests/golden/test_golden.py checks the code against the file of this fingerprint bit for
bit, so a refactor that claims to keep the arithmetic is held to it. Naming loops records
only those, into this fingerprint's file, keeping its other entries. Where a change
alters the arithmetic on purpose, rerun this script on each kind of CPU at hand (a file
for a kind that cannot be rerun is removed) and say why in the commit.

Until 2026-12-24 the files were recorded, and checked in one fresh process, at XLA:CPU's
default code generation: compiling the thirteen loops there took about 125 CPU-s, a fifth
of the suite's budget, where the suite's flags take about a fifth of that. The files of
that code generation (an AVX2 AMD one for every loop and an AVX-512 Intel one for nine)
were replaced by this one, recorded from the same code (612ef2b) on the AVX2 AMD CPU; the
checks that hold the default code generation's arithmetic bit for bit are the saved 0.2.0
runs (tests/runs/test_saved_runs.py, acting and resuming at the user's flags).
"""

from __future__ import annotations

import pathlib
import platform

from tests import codegen

codegen.set_suite_flags()  # before jax starts, for `python -m tests.golden.record`

import jax  # noqa: E402
import jaxlib  # noqa: E402
import numpy as np  # noqa: E402

import pgjax  # noqa: E402
from pgjax.runs import registry  # noqa: E402

FOLDER = pathlib.Path(__file__).parent
FINGERPRINT = "__fingerprint__"  # each file's entry naming the CPU kind and code generation
KEY = 20261215
NUM_SEEDS = 2

# Small shapes, few updates: each run compiles in seconds and exercises the whole update.
RUNS = {
    "ppo": (
        "CartPole-v1",
        dict(
            total_timesteps=3 * 64,
            num_envs=4,
            num_steps=16,
            num_minibatches=2,
            update_epochs=2,
            hidden=(8, 8),
        ),
    ),
    "a2c": ("CartPole-v1", dict(total_timesteps=3 * 20, num_envs=4, num_steps=5, hidden=(8, 8))),
    "a3c": (
        "CartPole-v1",
        dict(
            total_timesteps=4 * 20,
            num_envs=4,
            num_steps=5,
            num_workers=2,
            staleness=1,
            hidden=(8, 8),
        ),
    ),
    "impala": (
        "CartPole-v1",
        dict(
            total_timesteps=4 * 20,
            num_envs=4,
            num_steps=5,
            num_workers=2,
            staleness=1,
            hidden=(8, 8),
        ),
    ),
    "trpo": ("CartPole-v1", dict(total_timesteps=2 * 64, num_envs=4, num_steps=16, hidden=(8, 8))),
    "reinforce": (
        "ShortCorridor",
        dict(
            total_timesteps=3 * 4 * 20,
            num_envs=4,
            max_episode_steps=20,
            baseline="learned",
            network="linear",
        ),
    ),
    "actor_critic": (
        "CartPole-v1",
        dict(total_timesteps=3 * 32, num_envs=4, num_steps=8, network="linear"),
    ),
    "offpolicy_ac": (
        "CartPole-v1",
        dict(
            total_timesteps=3 * 32,
            num_envs=4,
            num_steps=8,
            hidden=(8, 8),
            buffer_size=256,
            minibatch_size=16,
            learning_starts=32,
        ),
    ),
    "apg": (
        "Pendulum-v1",
        dict(total_timesteps=3 * 2 * 8, num_envs=2, max_episode_steps=8, hidden=(8, 8)),
    ),
    "dpg": (
        "Pendulum-v1",
        dict(
            total_timesteps=4 * 16,
            num_envs=2,
            num_steps=8,
            hidden=(8, 8),
            buffer_size=64,
            minibatch_size=8,
            learning_starts=16,
            gradient_steps=2,
        ),
    ),
    "es": (
        "CartPole-v1",
        dict(population_size=8, max_episode_steps=20, total_timesteps=3 * 9 * 20),
    ),
    "cem": (
        "CartPole-v1",
        dict(population_size=8, max_episode_steps=20, total_timesteps=3 * 9 * 20),
    ),
    "grpo": (
        "TokenReversal",
        dict(
            total_timesteps=3 * 16 * 8,
            num_envs=16,
            group_size=4,
            max_episode_steps=8,
            num_minibatches=2,
            kl_estimator="k3",
            hidden=(8, 8),
        ),
    ),
}


def fingerprint() -> str:
    """What decides XLA:CPU's float arithmetic here: the backend, jaxlib's version, the
    CPU vendor and its widest vector instruction set (``GenuineIntel-avx512``,
    ``AuthenticAMD-avx2``, …), and the code generation (``codegen.code_generation``)."""
    flags, vendor = set(), platform.machine()
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "vendor_id":
                vendor = value.strip()
            elif key.strip() in ("flags", "Features"):
                flags = set(value.split())
                break
    except OSError:
        pass
    isa = next((name for name in ("avx512f", "avx2", "avx", "asimd") if name in flags), "base")
    kind = f"{jax.default_backend()}-jaxlib{jaxlib.__version__}-{vendor}-{isa}"
    return f"{kind}-{codegen.code_generation()}"


def path_for(print_: str) -> pathlib.Path:
    return FOLDER / f"metrics-{print_}.npz"


def recorded() -> dict[str, dict[str, np.ndarray]]:
    """Every golden file's arrays, by the fingerprint of the CPU kind it was recorded on."""
    files = {}
    for path in sorted(FOLDER.glob("metrics-*.npz")):
        with np.load(path) as data:
            arrays = {name: data[name] for name in data.files}
        files[str(arrays.pop(FINGERPRINT))] = arrays
    return files


def run(algo: str):
    """``(state, metrics)`` of `algo`'s tiny run under ``jit(vmap(trainer))``."""
    env_name, fields = RUNS[algo]
    env, env_params = pgjax.envs.make(env_name)
    config = registry.config_class(algo)(**fields)
    trainer = registry.make_train(algo, config, env, env_params)
    keys = jax.random.split(jax.random.key(KEY), NUM_SEEDS)
    return jax.jit(jax.vmap(trainer))(keys), trainer


def flat(algo: str) -> dict[str, np.ndarray]:
    """The run's metrics and final policy parameters as named numpy arrays."""
    (state, metrics), trainer = run(algo)
    arrays = {f"{algo}/metrics/{name}": np.asarray(value) for name, value in metrics.items()}
    params = jax.vmap(trainer.policy.params_of)(state)
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        arrays[f"{algo}/params{jax.tree_util.keystr(path)}"] = np.asarray(leaf)
    return arrays


def main(algos: list[str]) -> None:
    """Records `algos` (default: every loop) into this CPU kind's file, keeping the
    other loops' entries it already holds."""
    path = path_for(fingerprint())
    arrays = {FINGERPRINT: np.array(fingerprint())}
    if algos and path.exists():
        with np.load(path) as data:
            kept = {name: data[name] for name in data.files if name.split("/")[0] not in algos}
        arrays.update(kept)
    for algo in algos or RUNS:
        arrays.update(flat(algo))
        print(f"{algo}: {sum(name.startswith(algo + '/') for name in arrays)} arrays")
    np.savez(path, **arrays)
    print(f"wrote {path}")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
