"""jit(vmap(train)) over seeds never hangs on CPU, with nothing set by anyone.

Until issue 29 it could: flax's orthogonal initialiser under ``vmap`` is a batched LAPACK
QR, and every batched LAPACK kernel of jaxlib 0.10 waits on XLA:CPU's intra-op thread
pool for the pieces of its batch, which the concurrency-optimised scheduler can fill
with such kernels (``pgjax/_batching.py``; the study is ``benchmarks/deadlock.py``).
So the property held here is the cause's absence: no registered loop's
``jax.jit(jax.vmap(trainer))`` contains a batched LAPACK kernel. One fresh process then
trains as PureJaxRL's users do, after gymnax and a JAX computation, with no flag and no
warning.
"""

import dataclasses
import os
import subprocess
import sys
import textwrap

import jax
import pytest

import pgjax
from pgjax.runs import registry
from tests.golden.record import RUNS

# The loops' options that bring linear algebra or orthogonal initialisation into the
# program, beyond the golden runs' tiny configs: the MLP wherever a loop may be linear,
# REINFORCE's least-squares baseline (a Cholesky solve of its normal equations).
VARIANTS = {
    "reinforce": dict(baseline="least_squares"),
}


def _config(name: str):
    algorithm = registry.ALGORITHMS[name]
    env_name, fields = RUNS[name]
    names = {field.name for field in dataclasses.fields(algorithm.config_class)}
    mlp = {"network": "mlp", "hidden": (8, 8)} if "network" in names else {}
    return env_name, algorithm.config_class(**{**fields, **mlp, **VARIANTS.get(name, {})})


def lapack_calls(text: str) -> list[str]:
    """The lines of a lowered program that call a LAPACK kernel."""
    return [line.strip() for line in text.splitlines() if "lapack" in line]


@pytest.mark.parametrize("name", list(registry.ALGORITHMS))
def test_no_loop_under_vmap_contains_a_batched_lapack_kernel(name):
    env_name, config = _config(name)
    env, env_params = pgjax.envs.make(env_name)
    trainer = registry.ALGORITHMS[name].make_train(config, env, env_params)
    keys = jax.random.split(jax.random.key(0), 2)
    text = jax.jit(jax.vmap(trainer)).lower(keys).as_text()
    batched = [line for line in lapack_calls(text) if 'num_batch_dims = "0"' not in line]
    assert batched == [], batched[:2]
    if "network" in {field.name for field in dataclasses.fields(config)}:
        # the check sees the kernels it looks for: the MLP's QRs are there, unbatched
        assert any("lapack_sgeqrf_ffi" in line for line in lapack_calls(text))


def test_the_check_sees_a_batched_lapack_kernel():
    # the control: the least-squares fit's solve, vmapped as it was before issue 29
    fit = jax.scipy.linalg.solve
    text = (
        jax.jit(jax.vmap(lambda a, b: fit(a, b, assume_a="pos")))
        .lower(jax.numpy.ones((2, 3, 3)), jax.numpy.ones((2, 3)))
        .as_text()
    )
    assert any('num_batch_dims = "1"' in line for line in lapack_calls(text))


PUREJAXRL_ORDER = textwrap.dedent(
    """
    import os, warnings
    warnings.simplefilter("error")  # any warning fails the run
    before = dict(os.environ)
    import gymnax
    import jax, jax.numpy as jnp
    env, params = gymnax.make("CartPole-v1")
    jnp.ones(3).sum().block_until_ready()  # the backend starts before pgjax.algos
    from pgjax.algos import ppo
    config = ppo.PPOConfig(total_timesteps=2 * 4 * 32, num_envs=4, num_steps=32)
    trainer = ppo.make_train(config, env, params)
    keys = jax.random.split(jax.random.key(0), 4)
    _, metrics = jax.jit(jax.vmap(trainer))(keys)
    jax.block_until_ready(metrics)
    print(dict(os.environ) == before, metrics["loss"].shape)
    """
)


def test_purejaxrl_order_trains_four_ppo_seeds_with_no_flag_and_no_warning():
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("XLA_FLAGS", "NPROC", "JAX_NUM_CPU_DEVICES", "PGJAX_NO_XLA_FLAGS")
    }
    out = subprocess.run(
        [sys.executable, "-W", "error", "-c", PUREJAXRL_ORDER],
        env=env,
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stderr == ""
    assert out.stdout.split("\n")[-2] == "True (4, 2)"
