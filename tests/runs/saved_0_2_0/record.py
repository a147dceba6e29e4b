"""Records, with pgjax 0.2.0 (2026-12-23), what the saved runs in this folder give, so that
later code is held to loading them (tests/runs/test_saved_runs.py).

The two run folders were written by ``pgjax train`` (``policy.msgpack``, ``run.json``,
``metrics.json`` and the newest checkpoint kept)::

    pgjax train ppo Pendulum-v1 --steps 2048 --seeds 2 --checkpoint-every 2 --out ppo_pendulum \
        --set hidden=8,8 --set num_envs=4 --set num_steps=64 --set anneal_lr=false
    pgjax train a2c CartPole-v1 --steps 1024 --seeds 1 --checkpoint-every 4 --out a2c_cartpole \
        --set hidden=8 --set num_envs=4 --set num_steps=16 --set anneal_lr=false

For each: the action distribution's parameters (logits, or mean and standard deviation)
of every seed's policy on fixed observations, from the final policy and from the
checkpoint, and from the policy a resume of a copy with more steps leaves
(``RESUMED_STEPS``). From the repository root::

    python -m tests.runs.saved_0_2_0.record > tests/runs/saved_0_2_0/expected.json
"""

import json
import pathlib
import shutil
import subprocess
import sys
import tempfile

import jax
import numpy as np

from pgjax.runs import store

HERE = pathlib.Path(__file__).parent
RESUMED_STEPS = {"ppo_pendulum": 3072, "a2c_cartpole": 1536}
CHECKPOINT_EVERY = {"ppo_pendulum": 2, "a2c_cartpole": 4}


def head_parameters(saved):
    obs = jax.random.normal(
        jax.random.key(7), (5, *saved.env.observation_space(saved.env_params).shape)
    )
    return [
        [
            np.asarray(leaf).tolist()
            for leaf in jax.tree.leaves(saved.policy.head(saved.params_of_seed(s), obs))
        ]
        for s in range(len(saved.spec.seeds))
    ]


def resume_command(name: str, out: pathlib.Path) -> list[str]:
    saved = json.loads((HERE / name / "run.json").read_text())
    config = saved["config"]
    sets = [
        f"{field}={','.join(map(str, value)) if isinstance(value, list) else value}"
        for field, value in ((name, config[name]) for name in ("hidden", "num_envs", "num_steps"))
    ]
    command = [
        saved["algo"],
        saved["env"],
        "--steps",
        str(RESUMED_STEPS[name]),
        "--seeds",
        str(len(saved["seeds"])),
        "--set",
        "anneal_lr=false",
        "--checkpoint-every",
        str(CHECKPOINT_EVERY[name]),
        "--out",
        str(out),
        "--quiet",
    ]
    for setting in sets:
        command += ["--set", setting]
    return command


if __name__ == "__main__":
    expected = {}
    for name in RESUMED_STEPS:
        run = HERE / name
        entry = {
            "policy": head_parameters(store.load(run)),
            "checkpoint": head_parameters(
                store.load_checkpoint(run, store.checkpoints(run)[-1][1])
            ),
        }
        with tempfile.TemporaryDirectory() as folder:
            copy = pathlib.Path(folder) / name
            shutil.copytree(run, copy)
            subprocess.run(
                [sys.executable, "-m", "pgjax", "train", *resume_command(name, copy)],
                check=True,
                stdout=subprocess.DEVNULL,
            )
            resumed = store.load(copy)
            entry["resumed_policy"] = head_parameters(resumed)
            entry["resumed_step"] = resumed.step
        expected[name] = entry
    print(json.dumps(expected, indent=1))
