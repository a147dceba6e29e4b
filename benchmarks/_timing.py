"""Timing shared by ``throughput.py`` and its rejax worker ``_rejax_ppo.py``.

The worker runs under another virtual environment, so this module needs jax only.
Compilation is timed apart from the run: ``jit(fn).lower(*args).compile()``, then one
call of the compiled executable until its outputs are ready. :func:`run_record` is the
row both report for one training run.
"""

from __future__ import annotations

import time

import jax


def compile_and_run(fn, *args):
    """``(output, compile_s, run_s)`` of `fn` jitted, compiled for `args`, then run once."""
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    output, run_s = timed_call(compiled, *args)
    return output, compile_s, run_s


def timed_call(compiled, *args):
    """``(output, seconds)`` of one call of an already compiled function."""
    start = time.perf_counter()
    output = jax.block_until_ready(compiled(*args))
    return output, time.perf_counter() - start


def run_record(
    library: str, seed: int, steps: int, compile_s: float, run_s: float, final_return: float
) -> dict:
    """One training run as throughput.py tabulates it."""
    return {
        "library": library,
        "seed": seed,
        "steps": steps,
        "compile_s": compile_s,
        "run_s": run_s,
        "steps_per_s": steps / run_s,
        "final_return": final_return,
    }
