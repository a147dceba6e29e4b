"""Gradient estimators along a training run: the study of Ilyas et al. (2020).

Ilyas, Engstrom, Santurkar, Tsipras, Janoos, Rudolph & Madry (2020), "A Closer Look at
Deep Policy Gradients" (ICLR), ask how good the gradient a policy-gradient agent steps
along is: at each of several points of a run they compare estimates from the batch size
used in practice with the "true gradient", a mean over about 10⁶ state-action pairs.
:func:`along_training` does this at every saved checkpoint of a ``pgjax train … --out
DIR --checkpoint-every K --keep-checkpoints all`` run, for several estimators of
:mod:`pgjax.variance.sampled` (default :data:`~pgjax.variance.sampled.STUDY`: PPO's
clipped-surrogate gradient, GAE(0) and GAE(0.95) with the learned critic, reward-to-go
with and without the learned V as baseline, the whole-episode return).

At each checkpoint θ_k, with one rollout length T for every estimate:

- a **reference** from ``reference_repeats`` independent estimates of
  ``reference_samples / reference_repeats`` samples each gives every estimator's own
  large-sample mean ḡ_e and its standard error; the *common* reference g* is the first
  estimator's ḡ (by default PPO's: the expectation of the agent's own estimate, the
  paper's "true gradient");
- ``repeats`` independent estimates ĝ at each sample size n give, against g*, the
  statistics of :func:`pgjax.variance.statistics` (bias, tr Cov, SNR = ‖E ĝ‖/√tr Cov,
  cos(ĝ, g*), cos(ĝ, ĝ′), each ± standard error), ``cosine_own`` = mean cos(ĝ, ḡ_e),
  the agreement of an n-sample estimate with its own expectation, and ``snr_debiased``,
  the SNR with the noise's share of ‖ḡ‖² removed (the plain one has a floor of about
  1/√R, :func:`_debiased_snr`);
- :func:`~pgjax.variance.sampled.degeneracy` of g* says whether θ_k is a point where the
  comparison means anything.

Only the policy's parameters enter the statistics (the critic's components of every
policy-gradient estimate are exactly 0; :func:`~pgjax.variance.sampled.policy_parameters`).

The parameters are an argument of one compiled program per sample size (they change
between checkpoints, the shapes do not), compiled ahead of time before the first
checkpoint; the result's ``timing`` says how the wall time divides into compilation, the
references, the estimates and the statistics.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from pgjax.variance import sampled
from pgjax.variance._statistics import statistics

STATISTICS = ("cosine", "cosine_own", "cosine_between", "snr", "trace", "bias_norm")


@jax.jit
def _cosines(estimates, reference):
    """mean cos(ĝᵣ, g) over repeats and its standard error."""
    dot = estimates @ reference
    norms = jnp.linalg.norm(estimates, axis=1) * jnp.linalg.norm(reference)
    cos = dot / jnp.maximum(norms, 1e-30)
    return jnp.mean(cos), jnp.std(cos, ddof=1) / math.sqrt(estimates.shape[0])


@jax.jit
def _debiased_snr(estimates):
    """√max(0, ‖ḡ‖² − tr Ĉ/R) / √tr Ĉ and its jackknife standard error.

    The plain SNR ‖ḡ‖/√tr Ĉ of R repeats cannot fall below about 1/√R, since E‖ḡ‖² =
    ‖E ĝ‖² + tr C/R: at an SNR near that floor it measures the noise. Subtracting tr Ĉ/R
    removes the bias of ‖ḡ‖² (the leave-one-out terms in closed form, centred, so that no
    large sum cancels in float32)."""
    r = estimates.shape[0]
    mean = jnp.mean(estimates, axis=0)
    centred = estimates - mean
    q = jnp.sum(centred * centred, axis=1)
    total = jnp.sum(q)

    def snr(mean_square, trace, count):
        return jnp.sqrt(jnp.maximum(mean_square - trace / count, 0.0) / jnp.maximum(trace, 1e-30))

    value = snr(mean @ mean, total / (r - 1), r)
    loo_square = mean @ mean - 2.0 * (centred @ mean) / (r - 1) + q / (r - 1) ** 2
    loo_trace = (total - q * r / (r - 1)) / (r - 2)
    loo = snr(loo_square, loo_trace, r - 1)
    return value, jnp.sqrt((r - 1) / r * jnp.sum((loo - jnp.mean(loo)) ** 2))


def _plain(x: jax.Array | float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _returns_at(run_dir: pathlib.Path, steps: Sequence[int], seed_index: int) -> dict:
    """The training's own mean episode return over the updates up to each of `steps`
    (since the previous one), from DIR/metrics.json of a finished run; {} without it."""
    path = run_dir / "metrics.json"
    try:
        returns = np.asarray(json.loads(path.read_text())["metrics"]["episode_return"], np.float64)
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    if returns.ndim == 2:  # [seeds, updates]
        returns = returns[seed_index]
    out, previous = {}, 0
    for step in steps:
        window = returns[previous:step]
        window = window[np.isfinite(window)]
        out[step] = float(window.mean()) if window.size else None
        previous = step
    return out


def _reference_summary(ref: sampled.Reference, name: str, common: str, mask: np.ndarray) -> dict:
    """Of estimator `name`'s large-sample mean ḡ at one checkpoint: its SNR ‖ḡ‖/√(tr Ĉ/R),
    its ceiling √(max(0, ‖ḡ‖² − tr Ĉ/R))/‖ḡ‖ — the cosine between ḡ and its expectation
    (E‖ḡ‖² = ‖g‖² + tr C/R), so the most that an estimate equal to the expectation would
    score against ḡ — and cos(ḡ, g*) with the common reference (the angle between the two
    estimators' expectations, up to both references' noise)."""
    mean = ref.mean[name][mask]
    square, noise = float(mean @ mean), float(np.sum(ref.se[name][mask] ** 2))
    common_mean = ref.mean[common][mask]
    denominator = math.sqrt(square) * float(np.linalg.norm(common_mean))
    return {
        "snr": sampled.reference_snr(ref, name, mask),
        "ceiling": math.sqrt(max(square - noise, 0.0) / square) if square > 0 else 0.0,
        "cosine_to_reference": float(mean @ common_mean) / denominator if denominator > 0 else None,
    }


def along_training(
    run_dir: str | os.PathLike[str],
    *,
    estimators: Sequence[str] = sampled.STUDY,
    sizes: Sequence[int] = (512, 4096, 32768),
    repeats: int = 32,
    reference_samples: int = 1 << 20,
    reference_repeats: int = 32,
    rollout_steps: int = 128,
    seed: int = 0,
    seed_index: int = 0,
    bootstrap: int = 100,
    on_progress: Callable[[str], None] | None = None,
) -> dict:
    """The estimators of `estimators` at every checkpoint of the run in `run_dir`.

    Args:
      run_dir: the ``--out`` folder of a ``pgjax train`` run with checkpoints.
      estimators: names of :func:`pgjax.variance.sampled.names`; the first one's large-
        sample mean is the common reference.
      sizes: state-action samples per estimate, multiples of `rollout_steps`.
      repeats: independent estimates per estimator, size and checkpoint (≥ 2).
      reference_samples: samples of each checkpoint's reference, in `reference_repeats`
        repeats (≥ 2, for its standard error).
      rollout_steps: T, the steps of every rollout (n/T environments per estimate).
      seed: the PRNG seed (the same repeat keys at every checkpoint: common random numbers
        along the run).
      seed_index: which of the run's seeds' policy.
      bootstrap: resamples for the bootstrap standard errors.
      on_progress: called with a line after each checkpoint.

    Returns:
      A JSON-ready dict: the run, the settings, ``checkpoints`` (per checkpoint: ``step``
      (updates done), ``env_steps``, ``file``, ``episode_return`` (the training's own,
      from metrics.json, or None), ``degenerate`` (a reason, or None), ``reference_snr``,
      ``references[name]`` (each estimator's own reference: ``snr``, ``ceiling``,
      ``cosine_to_reference``; see :func:`_reference_summary`) and
      ``stats[name][statistic]`` / ``stats[name][statistic + "_se"]``: lists over
      `sizes`), and ``timing`` in seconds.

    Raises:
      pgjax.runs.store.RunError: a run folder without checkpoints, or an unreadable one.
      ValueError: bad estimators, sizes or counts (the message names the argument).
    """
    from pgjax.runs import registry, store

    start = time.perf_counter()
    run_dir = pathlib.Path(run_dir)
    saved_list = store.checkpoints(run_dir)
    if not saved_list:
        raise store.RunError(
            f"{run_dir}: no checkpoints; train with --checkpoint-every K "
            "--keep-checkpoints all to study a run along its training"
        )
    if repeats < 2 or reference_repeats < 2:
        raise ValueError(
            f"repeats and reference_repeats must be at least 2, got {repeats} "
            f"and {reference_repeats}"
        )
    first = store.load_checkpoint(run_dir, saved_list[0][1])
    problem = sampled.from_saved(first, rollout_steps=rollout_steps)
    chosen = sampled.check_estimators(problem, list(estimators))
    sizes = list(sizes)
    per_reference = reference_samples // reference_repeats
    bad = sampled.bad_sizes(problem, [*sizes, per_reference])
    if bad:
        raise ValueError(
            f"sizes and reference_samples / reference_repeats must be "
            f"multiples of rollout_steps = {rollout_steps}, got {bad}"
        )
    family = sampled.estimators(problem, chosen)["sampled"]
    params = first.params_of_seed(seed_index)
    mask = sampled.policy_parameters(problem, params)
    index = jnp.asarray(np.flatnonzero(mask))
    key = jax.random.key(seed)
    estimate_key, reference_key = jax.random.split(key)
    trainer = registry.make_train(first.spec.algo, first.spec.config, first.env, first.env_params)

    timing = {
        "compile_s": 0.0,
        "reference_s": 0.0,
        "estimates_s": 0.0,
        "statistics_s": 0.0,
        "load_s": 0.0,
    }
    compiled = {}
    tick = time.perf_counter()
    for n, r in {*((n, repeats) for n in sizes), (per_reference, reference_repeats)}:
        compiled[n, r] = sampled.runner(family, n, r).lower(params, key).compile()
    timing["compile_s"] = time.perf_counter() - tick
    returns = _returns_at(run_dir, [step for step, _ in saved_list], seed_index)

    records = []
    for number, (step, path) in enumerate(saved_list):
        tick = time.perf_counter()
        saved = first if number == 0 else store.load_checkpoint(run_dir, path)
        params = saved.params_of_seed(seed_index)
        timing["load_s"] += time.perf_counter() - tick

        tick = time.perf_counter()
        ref_estimates = jax.block_until_ready(
            compiled[per_reference, reference_repeats](params, reference_key)
        )
        timing["reference_s"] += time.perf_counter() - tick
        ref = sampled.reference_from_estimates(ref_estimates, per_reference)
        common = jnp.asarray(ref.mean[chosen[0]][mask], jnp.float32)
        own = {name: jnp.asarray(ref.mean[name][mask], jnp.float32) for name in chosen}

        stats: dict[str, dict[str, list[float | None]]] = {name: {} for name in chosen}
        for n in sizes:
            tick = time.perf_counter()
            estimates = jax.block_until_ready(compiled[n, repeats](params, estimate_key))
            timing["estimates_s"] += time.perf_counter() - tick
            tick = time.perf_counter()
            for name in chosen:
                flat = estimates[name][:, index]
                out = statistics(flat, common, bootstrap=bootstrap)
                cos_own, cos_own_se = _cosines(flat, own[name])
                snr, snr_se = _debiased_snr(flat)
                row = {stat: out[stat] for stat in STATISTICS if stat in out}
                row.update({f"{stat}_se": out[f"{stat}_se"] for stat in row})
                row.update(
                    cosine_own=cos_own,
                    cosine_own_se=cos_own_se,
                    snr_debiased=snr,
                    snr_debiased_se=snr_se,
                )
                for stat, value in row.items():
                    stats[name].setdefault(stat, []).append(_plain(value))
            timing["statistics_s"] += time.perf_counter() - tick
        records.append(
            {
                "step": int(step),
                "env_steps": int(step) * int(trainer.steps_per_update),
                "file": str(path),
                "episode_return": returns.get(step),
                "degenerate": sampled.degeneracy(ref, chosen[0], mask),
                "reference_snr": sampled.reference_snr(ref, chosen[0], mask),
                "reference_norm": float(np.linalg.norm(ref.mean[chosen[0]][mask])),
                "references": {
                    name: _reference_summary(ref, name, chosen[0], mask) for name in chosen
                },
                "stats": stats,
            }
        )
        if on_progress is not None:
            on_progress(
                f"checkpoint {number + 1}/{len(saved_list)} (update {step}) done, "
                f"{time.perf_counter() - start:.1f} s"
            )
    timing["total_s"] = time.perf_counter() - start
    return {
        "run": str(run_dir),
        "algo": first.spec.algo,
        "env": first.spec.env,
        "seed_of_run": first.spec.seeds[seed_index],
        "estimators": chosen,
        "reference_estimator": chosen[0],
        "sizes": sizes,
        "repeats": repeats,
        "reference_samples": per_reference * reference_repeats,
        "reference_repeats": reference_repeats,
        "rollout_steps": rollout_steps,
        "policy_parameters": int(mask.sum()),
        "gamma": problem.gamma,
        "steps_per_update": int(trainer.steps_per_update),
        "checkpoints": records,
        "timing": timing,
    }
