"""Sharded training equals unsharded training: PPO, A2C and ES over 1, 2 and 4 devices.
Every other loop, through ``pgjax train --devices``, over 2: in tests/cli/test_train.py
(test_every_other_loop_trains_env_sharded_over_two_devices_as_on_one), whose fresh
process trains those loops' unsharded runs once for both of its tests.

The devices are emulated CPU devices, so every check runs in a fresh process started with
``--xla_force_host_platform_device_count=4`` (the count is fixed when JAX's backend
starts). Metrics must agree with ``jax.jit(jax.vmap(trainer))`` on the same keys to float
rounding: the sharded program is the same computation, its partial gradients summed in
another order, so differences are a few float32 ulps of the summed values (≈1e-6 here),
where any real difference of the computation (other data, another update) moves the
metrics by orders of magnitude more.

Both processes compile at the suite's cheap code generation (tests/codegen.py), the sharded
and the unsharded programs alike: the layout, the partitioning and the collectives these
tests read are decided before it (SPMD partitioning is an HLO pass), and compiling
dominates the processes' time.
"""

import json
import math
import os
import re
import subprocess
import sys
import textwrap

import jax
import pytest

from pgjax.algos import layout
from pgjax.runs import sharding
from tests import codegen


def _environment(devices: int) -> dict[str, str]:
    """This environment for a fresh process with `devices` emulated CPU devices."""
    flags = f"--xla_force_host_platform_device_count={devices} {codegen.FAST}"
    return {**os.environ, "XLA_FLAGS": flags}


SHARDED = textwrap.dedent(
    """
    import json, os, time
    import jax, numpy as np
    import pgjax
    from pgjax.algos import a2c, es, layout, ppo
    from pgjax.runs import checkpoint, sharding

    assert len(jax.devices()) == 4
    # collectives over 4 emulated devices on any core count, with XLA:CPU's own pool
    assert "NPROC" not in os.environ
    env, params = pgjax.envs.make("CartPole-v1")
    trainers = {
        "ppo": ppo.make_train(ppo.PPOConfig(total_timesteps=3 * 4 * 16, num_envs=4,
                                            num_steps=16, update_epochs=2, num_minibatches=2,
                                            shuffle="per_env", network="linear"), env,
                                            params),
        "a2c": a2c.make_train(a2c.A2CConfig(total_timesteps=3 * 4 * 8, num_envs=4,
                                            num_steps=8, network="linear"), env, params),
        "es": es.make_train(es.ESConfig(total_timesteps=3 * 8 * 30, population_size=8,
                                        max_episode_steps=30), env, params),
    }
    keys = jax.random.split(jax.random.key(0), 2)
    report, plains = {}, {}
    for name, trainer in trainers.items():
        start = time.perf_counter()
        plain = plains[name] = jax.tree.map(np.asarray, jax.jit(jax.vmap(trainer))(keys)[1])
        for devices, env_shards in ((1, 1), (2, 2), (4, 2)):
            mesh = sharding.make_mesh(2, env_shards=env_shards,
                                      devices=jax.devices()[:devices])
            with jax.set_mesh(mesh):
                global_keys = sharding.global_keys(keys, mesh)
                compiled = jax.jit(sharding.vmap_seeds(trainer)).lower(global_keys).compile()
                _, metrics = compiled(global_keys)
            text = compiled.as_text()
            spec = metrics["episodes"].sharding.spec
            worst = max(float(np.nanmax(np.abs(np.asarray(metrics[k]) - plain[k])
                                        / (1.0 + np.abs(plain[k])))) for k in plain)
            report[f"{name} {devices}"] = {
                "mesh": dict(mesh.shape),
                "worst": worst,
                "partitions": f"num_partitions={devices}" in text,
                "all_reduce": "all-reduce(" in text,
                "gathered": [line.split("= ")[1].split(" ")[0] for line in text.splitlines()
                             if " all-gather(" in line],
                "seed_axis_of_output": spec[0] if len(spec) else None,
                "seconds": time.perf_counter() - start,
                "same_episodes": bool(np.array_equal(np.asarray(metrics["episodes"]),
                                                     plain["episodes"])),
            }
    chunked = {}
    plain = plains["ppo"]  # the unsharded metrics above, not traced and run again
    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, *_, **__: compiles.append(event)
        if event == "/jax/core/compile/backend_compile_duration" else None)
    for env_shards in (1, 2):
        mesh = sharding.make_mesh(2, env_shards=env_shards, devices=jax.devices()[:2])
        compiles.clear()
        result = checkpoint.train_resumable(trainers["ppo"], keys, None, 1,
                                            seed_axis=sharding.SEED_AXIS, mesh=mesh)
        chunked[f"envs {env_shards}"] = {
            "compiles": len(compiles),  # init's and the chunk's
            "worst": max(float(np.nanmax(np.abs(result.metrics[k] - plain[k])
                                         / (1.0 + np.abs(plain[k])))) for k in plain),
        }
    errors = {}
    bad = ppo.make_train(ppo.PPOConfig(total_timesteps=3 * 16, num_envs=3, num_steps=16,
                                       num_minibatches=1), env, params)
    for label, trainer, seeds, env_shards in (("num_envs", bad, 2, 2),
                                              ("seeds", trainers["a2c"], 3, 1)):
        try:
            sharding.train(trainer, jax.random.split(jax.random.key(0), seeds),
                           mesh=sharding.make_mesh(2, env_shards=env_shards,
                                                   devices=jax.devices()[:2]))
        except layout.ShardingError as error:
            errors[label] = str(error)
    try:
        sharding.make_mesh(2, env_shards=3)
    except ValueError as error:
        errors["env_shards"] = str(error)
    print(json.dumps({"report": report, "chunked": chunked, "errors": errors}))
    """
)


@pytest.fixture(scope="module")
def sharded_run():
    env = _environment(4)
    env.pop("NPROC", None)  # and pgjax sets none (benchmarks/README.md, deadlock.py)
    out = subprocess.run(
        [sys.executable, "-c", SHARDED], env=env, capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


CASES = [f"{name} {devices}" for name in ("ppo", "a2c", "es") for devices in (1, 2, 4)]


@pytest.mark.parametrize("case", CASES)
def test_sharded_metrics_equal_unsharded_to_float_rounding(sharded_run, case):
    result = sharded_run["report"][case]
    assert result["worst"] < 1e-5, result
    assert result["same_episodes"], result


@pytest.mark.parametrize("case", [c for c in CASES if not c.endswith(" 1")])
def test_env_axis_is_split_and_gradients_are_all_reduced(sharded_run, case):
    result = sharded_run["report"][case]
    assert result["mesh"]["envs"] == 2 and result["partitions"], result
    # the update is data-parallel: partial gradients summed by an all-reduce, and
    # nothing of the rollout gathered onto every device. ES gathers the population's
    # fitness (the centred ranks need all of it): 2 seeds × 8 members, nothing more.
    assert result["all_reduce"], result
    allowed = 2 * 8 if case.startswith("es") else 0
    assert all(_elements(shape) <= allowed for shape in result["gathered"]), result["gathered"]


def _elements(hlo_shape: str) -> int:
    """Elements of an HLO array shape such as ``f32[2,8]{0,1}``."""
    return math.prod(int(d) for d in re.search(r"\[([\d,]*)\]", hlo_shape)[1].split(",") if d)


def test_seed_axis_of_the_results_stays_split_over_devices(sharded_run):
    assert sharded_run["report"]["ppo 4"]["mesh"] == {"seeds": 2, "envs": 2}
    assert sharded_run["report"]["ppo 4"]["seed_axis_of_output"] == "seeds"


@pytest.mark.parametrize("mesh", ["envs 1", "envs 2"])
def test_a_run_in_chunks_over_devices_compiles_its_chunk_once(sharded_run, mesh):
    # init leaves its constants replicated where the chunks return them split over
    # seeds: unless the state is placed before each chunk, the second compiles again
    result = sharded_run["chunked"][mesh]
    assert result["compiles"] == 2, result  # init and one chunk program
    assert result["worst"] < 1e-5, result


def test_batches_that_do_not_divide_over_the_mesh_are_refused_by_name(sharded_run):
    errors = sharded_run["errors"]
    assert "num_envs" in errors["num_envs"] and "'envs'" in errors["num_envs"]
    assert "3 seeds" in errors["seeds"]
    assert "env_shards" in errors["env_shards"]


def test_default_mesh_gives_seeds_every_device_they_divide():
    count = len(jax.devices())
    seeds = math.gcd(8, count)
    assert dict(sharding.make_mesh(8).shape) == {"seeds": seeds, "envs": count // seeds}
    with pytest.raises(ValueError, match="env_shards"):
        sharding.make_mesh(8, env_shards=len(jax.devices()) + 1)


def test_without_a_mesh_shard_envs_changes_nothing():
    tree = {"a": jax.numpy.ones((3, 2))}
    assert layout.shard_envs(tree) is tree
