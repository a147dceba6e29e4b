"""Every core by default: pgjax train lays seeds over one CPU device per core, with the
metrics of one device; pgjax.use_cpu_cores gives a script the same; compiled programs
are kept in JAX's persistent cache unless asked not to.

Each check runs in a fresh process: the device count and the cache are fixed when JAX's
backend starts. Two pairs of checks share one (an import of the training stack each, the
most of a fresh process's time): the default layout and the --devices 1 run it is
compared with, and a device count the user set and the cache its run fills.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from pgjax import _xla
from tests import codegen
from tests.cli.tiny import TINY

CORES = _xla.cores()


def _clean_env(**extra):
    """This environment without a device count or a compilation cache of its own."""
    env = {
        name: value
        for name, value in os.environ.items()
        if name not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES", "NPROC", "JAX_COMPILATION_CACHE_DIR")
    }
    return {**env, "XLA_FLAGS": codegen.FAST, **extra}


def _train(out, *extra, env=None):
    completed = subprocess.run(
        [
            sys.executable,
            "-m",
            "pgjax",
            "train",
            "ppo",
            "ShortCorridor",
            *TINY,
            "--seeds",
            "2",
            "--quiet",
            "--out",
            str(out),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env or _clean_env(),
        cwd=out.parent,
    )
    assert completed.returncode == 0, completed.stderr[-3000:]
    return json.loads((out / "metrics.json").read_text())


@pytest.mark.skipif(CORES < 2, reason="needs 2 cores")
def test_seeds_are_laid_over_every_core_by_default_with_one_devices_metrics(tmp_path):
    """One fresh process trains twice: by default (its first command, which sets the
    device count as its backend starts) and then with --devices 1, one of those devices,
    as a process of its own would (which the second command changes nothing for: the
    device count was set, and the programs and output folder are its own)."""
    default, one = tmp_path / "default", tmp_path / "one"
    command = ["train", "ppo", "ShortCorridor", *TINY, "--seeds", "2", "--quiet"]
    code = f"""
import sys
from pgjax.cli import main
sys.exit(main({[*command, "--out", str(default)]!r})
         or main({[*command, "--devices", "1", "--out", str(one)]!r}))
"""
    completed = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=300,
        env=_clean_env(XDG_CACHE_HOME=str(tmp_path / "cache")),
        cwd=tmp_path,
    )
    assert completed.returncode == 0, completed.stderr[-3000:]
    default, one = (json.loads((out / "metrics.json").read_text()) for out in (default, one))
    assert default["mesh"] == {"seeds": 2, "envs": 1}
    assert one["mesh"] == {"seeds": 1, "envs": 1}
    for name, values in one["metrics"].items():
        # the same per-seed program; only the vmap width per device differs
        np.testing.assert_allclose(
            np.array(default["metrics"][name], float),
            np.array(values, float),
            rtol=1e-5,
            atol=1e-6,
            err_msg=name,
        )


@pytest.fixture(scope="module")
def user_set_one_device(tmp_path_factory):
    """A run in a fresh process whose user set one device (XLA's flag), its compiled
    programs kept in a user cache folder of its own: its metrics and that folder. Two
    tests read it, the device count and the cache being set in the same process start."""
    folder = tmp_path_factory.mktemp("user_set_one_device")
    cache = folder / "xdg"
    run = _train(
        folder / "run",
        env=_clean_env(
            XLA_FLAGS=f"{codegen.FAST} --xla_force_host_platform_device_count=1",
            XDG_CACHE_HOME=str(cache),
        ),
    )
    return run, cache


def test_a_device_count_the_user_set_is_kept(user_set_one_device):
    run, _ = user_set_one_device
    assert run["mesh"] == {"seeds": 1, "envs": 1}


SCRIPT = """
import os, pgjax
count = pgjax.use_cpu_cores()
import jax
from pgjax.algos import ppo
print(count, jax.local_device_count(), "device_count" in os.environ["XLA_FLAGS"])
try:
    pgjax.use_cpu_cores(3)
except RuntimeError as error:
    print("refused:", error)
"""


def test_use_cpu_cores_gives_a_script_one_device_per_core_and_refuses_once_started():
    completed = subprocess.run(
        [sys.executable, "-c", SCRIPT],
        capture_output=True,
        text=True,
        timeout=120,
        env=_clean_env(),
    )
    assert completed.returncode == 0, completed.stderr[-3000:]
    first, refused = completed.stdout.splitlines()
    assert first == f"{CORES} {CORES} False"  # through jax.config, not XLA_FLAGS
    assert refused.startswith("refused: use_cpu_cores: JAX's backend has already started")


def test_compiled_programs_are_cached_in_the_users_cache_folder_unless_turned_off(
    user_set_one_device, tmp_path
):
    _, cache = user_set_one_device  # a run on one device, caching by default
    entries = list((cache / "pgjax" / "jax").iterdir())
    assert entries, "no compiled program was cached"
    off = tmp_path / "xdg-off"
    _train(
        tmp_path / "uncached",
        "--devices",
        "1",
        "--no-compile-cache",
        env=_clean_env(XDG_CACHE_HOME=str(off)),
    )
    assert not (off / "pgjax").exists()
    _train(
        tmp_path / "uncached-env",
        "--devices",
        "1",
        env=_clean_env(XDG_CACHE_HOME=str(off), PGJAX_NO_COMPILE_CACHE="1"),
    )
    assert not (off / "pgjax").exists()
