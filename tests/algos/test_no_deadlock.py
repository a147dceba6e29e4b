"""jit(vmap(train)) over seeds must never hang on CPU, with nothing set by the user.

Each check runs in a fresh interpreter: the XLA flag that prevents the deadlock is read
once, when JAX's backend starts, so only a new process shows what users get.
"""

import os
import subprocess
import sys
import textwrap

FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"

TRAIN_SEEDS = textwrap.dedent(
    """
    import jax
    import pgjax
    from pgjax.algos import ppo

    env, params = pgjax.envs.make("CartPole-v1")
    config = ppo.PPOConfig(total_timesteps=8 * 512, num_envs=4, num_steps=128)
    trainer = ppo.make_train(config, env, params)
    _, metrics = jax.jit(jax.vmap(trainer))(jax.random.split(jax.random.key(0), 8))
    jax.block_until_ready(metrics)
    print("finished")
    """
)


def _clean_env():
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    return env


def _python(code, timeout):
    return subprocess.run([sys.executable, "-c", code], env=_clean_env(), capture_output=True,
                          text=True, timeout=timeout)


def test_import_pgjax_switches_off_the_deadlocking_scheduler():
    out = _python("import os, pgjax; print(os.environ['XLA_FLAGS'])", timeout=120)
    assert out.returncode == 0, out.stderr
    assert f"{FLAG}=false" in out.stdout


def test_a_users_own_setting_is_respected():
    env = {**_clean_env(), "XLA_FLAGS": f"{FLAG}=true"}
    out = subprocess.run([sys.executable, "-c", "import os, pgjax; print(os.environ['XLA_FLAGS'])"],
                         env=env, capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == f"{FLAG}=true"


def test_vmapped_ppo_over_seeds_finishes_in_fresh_processes():
    # Two at once, as the hang was seen in most of several concurrent processes.
    procs = [subprocess.Popen([sys.executable, "-c", TRAIN_SEEDS], env=_clean_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    try:
        outputs = [p.communicate(timeout=400) for p in procs]
    finally:
        for p in procs:
            p.kill()
    for p, (stdout, stderr) in zip(procs, outputs, strict=True):
        assert p.returncode == 0, stderr[-2000:]
        assert "finished" in stdout


def test_training_warns_when_the_backend_started_before_pgjax():
    code = textwrap.dedent(
        """
        import warnings
        import jax.numpy as jnp
        jnp.ones(1).block_until_ready()  # starts the backend before pgjax is imported
        import jax, pgjax
        from pgjax.algos import a2c
        env, params = pgjax.envs.make("CartPole-v1")
        trainer = a2c.make_train(a2c.A2CConfig(total_timesteps=40), env, params)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            trainer(jax.random.key(0))
        print(any("deadlock" in str(w.message) for w in caught))
        """
    )
    out = _python(code, timeout=200)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "True"
