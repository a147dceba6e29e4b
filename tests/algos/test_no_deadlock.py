"""jit(vmap(train)) over seeds must never hang on CPU, with nothing set by the user.

Each check runs in a fresh interpreter: the XLA flag that prevents the deadlock is read
once, when JAX's backend starts, so only a new process shows what users get. The three
import orders: pgjax.algos first (the flag is set), gymnax or JAX computation first (too
late: a warning naming the fix comes before anything compiles), and plain ``import
pgjax`` (nothing is set; see tests/test_imports.py).

The warning tests build a linear-policy A2C: they check when the warning comes, not the
hang (the MLP's initialisation, see pgjax/_xla.py), and it compiles in a fraction of the
time.
"""

import os
import subprocess
import sys
import textwrap

from pgjax import _xla

FLAG = _xla.SCHEDULER_FLAG

TRAIN_SEEDS = textwrap.dedent(
    """
    import warnings
    warnings.filterwarnings("error", message="pgjax: JAX's backend started")  # fails on it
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

# Prints WARNED when the unsafe-scheduler warning is issued and, once listen_to_compiles()
# was called (just before the training loop is built), COMPILED whenever XLA compiles:
# the order of the two lines says whether the warning came first.
ORDER_PROBE = textwrap.dedent(
    """
    import warnings, jax

    def show(message, category, *args, **kwargs):
        if "deadlock" in str(message):
            print("WARNED", str(message), flush=True)

    def listen(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            print("COMPILED", flush=True)

    def listen_to_compiles():
        jax.monitoring.register_event_duration_secs_listener(listen)

    warnings.showwarning = show
    warnings.simplefilter("always")
    """
)


def _clean_env(**extra):
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("XLA_FLAGS", "NPROC", _xla.OPT_OUT, "JAX_NUM_CPU_DEVICES")
    }
    return {**env, **extra}


def _python(code, timeout, **env):
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=_clean_env(**env),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def _lines(stdout):
    return [line for line in stdout.splitlines() if line.split()[:1] in (["WARNED"], ["COMPILED"])]


def test_importing_pgjax_algos_first_switches_off_the_deadlocking_scheduler():
    out = _python(
        textwrap.dedent(
            """
        import os
        import pgjax.algos
        from pgjax import _xla
        print(os.environ["XLA_FLAGS"])
        print(_xla.configure(), _xla.backend_started())
        """
        ),
        timeout=120,
    )
    flags, outcome = out.strip().splitlines()
    assert flags == f"{FLAG}=false"
    assert outcome == "set True"  # set before gymnax (imported by pgjax.algos) started it


def test_reaching_pgjax_envs_first_also_switches_it_off():
    # `pgjax.envs.make(...)` before pgjax.algos (the README's order): envs pulls in gymnax,
    # which starts the backend, so the flag must be set when pgjax.envs is reached
    out = _python(
        textwrap.dedent(
            """
        import os, pgjax
        env, params = pgjax.envs.make("CartPole-v1")
        from pgjax import _xla
        print(os.environ["XLA_FLAGS"], _xla.configure())
        """
        ),
        timeout=120,
    )
    assert out.strip() == f"{FLAG}=false set"


def test_a_users_own_setting_is_respected():
    out = _python(
        "import os, pgjax.algos; print(os.environ['XLA_FLAGS'])",
        timeout=120,
        XLA_FLAGS=f"{FLAG}=true",
    )
    assert out.strip() == f"{FLAG}=true"


def test_the_opt_out_leaves_the_environment_alone_and_silences_the_warning():
    code = textwrap.dedent(
        """
        import os
        import pgjax.algos  # first, before the backend starts: it would set XLA_FLAGS here
        from pgjax.algos import a2c
        print("XLA_FLAGS" in os.environ)  # (tests/test_imports.py: nothing else is set)
        env, params = pgjax.envs.make("CartPole-v1")
        trainer = a2c.make_train(a2c.A2CConfig(total_timesteps=40, network="linear"), env,
                                 params)
        # tracing calls the warning's check; nothing need compile under the unsafe scheduler
        jax.jit(trainer).lower(jax.random.key(0))
        print("traced")
        """
    )
    out = _python(ORDER_PROBE + code, timeout=200, **{_xla.OPT_OUT: "1"})
    assert out.split() == ["False", "traced"]  # no WARNED line
    # and where the backend started first (which would warn without the opt-out)
    started_first = "import jax.numpy as jnp\njnp.ones(1).block_until_ready()\n" + code
    out = _python(ORDER_PROBE + started_first, timeout=200, **{_xla.OPT_OUT: "1"})
    assert out.split() == ["False", "traced"]


def test_vmapped_ppo_over_seeds_finishes_in_fresh_processes():
    # Two at once, as the hang was seen in most of several concurrent processes.
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", TRAIN_SEEDS],
            env=_clean_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    try:
        outputs = [p.communicate(timeout=400) for p in procs]
    finally:
        for p in procs:
            p.kill()
    for p, (stdout, stderr) in zip(procs, outputs, strict=True):
        assert p.returncode == 0, stderr[-2000:]
        assert "finished" in stdout


def _assert_warned_before_compiling(stdout):
    lines = _lines(stdout)
    assert lines and lines[0].startswith("WARNED"), stdout[-2000:]
    assert any(line == "COMPILED" for line in lines), stdout[-2000:]  # the probe works
    message = lines[0].removeprefix("WARNED ")
    assert message == _xla.WARNING
    # the fix, spelled out: the import order, and the exact variable to set instead
    assert "import pgjax.algos before gymnax and before any JAX computation" in message
    assert f"XLA_FLAGS={FLAG}=false" in message


def test_gymnax_first_then_pgjax_algos_warns_before_the_loop_compiles():
    # PureJaxRL's order: gymnax is imported (which starts JAX's backend) and its
    # environment made before pgjax.algos is imported
    code = textwrap.dedent(
        """
        import os
        import gymnax
        env, params = gymnax.make("CartPole-v1")
        import jax, pgjax.algos
        from pgjax.algos import a2c
        print("FLAGS", os.environ.get("XLA_FLAGS"))  # unchanged: it would do nothing now
        trainer = a2c.make_train(a2c.A2CConfig(total_timesteps=40, network="linear"), env,
                                 params)
        keys = jax.random.split(jax.random.key(0), 2)
        listen_to_compiles()  # from here on, what compiles is the training loop
        jax.jit(jax.vmap(trainer))(keys)
        """
    )
    out = _python(ORDER_PROBE + code, timeout=200)
    assert "FLAGS None" in out
    _assert_warned_before_compiling(out)


def test_jax_computation_first_warns_in_train_resumable_before_compiling(tmp_path):
    code = textwrap.dedent(
        f"""
        import jax.numpy as jnp
        jnp.ones(1).block_until_ready()  # starts the backend before pgjax.algos is imported
        import jax, pgjax
        from pgjax.algos import a2c
        from pgjax.runs import checkpoint
        env, params = pgjax.envs.make("CartPole-v1")
        trainer = a2c.make_train(a2c.A2CConfig(total_timesteps=4 * 5 * 4, num_envs=4,
                                               num_steps=5, network="linear"), env, params)
        key = jax.random.key(0)
        listen_to_compiles()  # from here on, what compiles is the training loop
        checkpoint.train_resumable(trainer, key, {str(tmp_path)!r}, every=2)
        """
    )
    _assert_warned_before_compiling(_python(ORDER_PROBE + code, timeout=200))


def test_following_the_warnings_advice_removes_it():
    # the second fix the message names: the flag set by the user, JAX computation first
    code = textwrap.dedent(
        """
        import jax.numpy as jnp
        jnp.ones(1).block_until_ready()
        import jax, pgjax
        from pgjax.algos import a2c
        env, params = pgjax.envs.make("CartPole-v1")
        trainer = a2c.make_train(a2c.A2CConfig(total_timesteps=40, network="linear"), env,
                                 params)
        key = jax.random.key(0)
        listen_to_compiles()
        jax.jit(trainer)(key)
        """
    )
    out = _python(ORDER_PROBE + code, timeout=200, XLA_FLAGS=f"{FLAG}=false")
    assert "COMPILED" in out and "WARNED" not in out
