"""Pathwise against score-function gradients: exactness on LQG, variance and bias on
Pendulum-v1, and APG / DPG / PPO learning Pendulum-v1 on one env-step budget.

1. LQG (``pgjax.envs.make("LQG")``, the double integrator, γ = 0.99), the linear
   Gaussian policy u = Kx + σε at a fixed stabilising K and σ: for each horizon H, n
   single-trajectory estimates of ∇_(K, σ) E[Σ_{t<H} γᵗ rₜ] from every unbiased
   estimator — pathwise, score function without and with a baseline, and α-mixtures
   α ĝ_pw + (1 − α) ĝ_sf,b (α = ½ and the inverse-variance α*) — against
   ``pgjax.exact.lqg_gradient``: per component z = (mean − exact) / SE (pass: every
   |z| < 3) and Hotelling's T² = n dᵀ Ŝ⁻¹ d against χ²₃ (reported, p-value). At H = 1
   the sample covariance against ``pgjax.exact.lqg_one_step_moments`` (relative error of
   the trace and of the largest entry, each with its SE). The baseline bₜ (the mean
   discounted reward-to-go) and α* come from an independent pilot batch, so every
   estimator stays unbiased.
2. Pendulum-v1 (gymnax, ``with_transition_gradients()`` as ``pgjax.algos.apg`` does),
   the Gaussian MLP policy of APG at flax's initialisation and after APG training (the
   first seed of part 3, when part 3 ran): for H = 1 … 200 the trace of the covariance
   of single-trajectory pathwise and score-function estimates (log-log figure, where
   they cross), and the empirical bias of the pathwise gradient: d = ĝ_pw − ĝ_sf,b on
   the same trajectories (the score function with a pilot baseline is unbiased): the
   mean of d along the pilot batch's pathwise direction in SE units, and Hotelling's T²
   of d̄ projected on 16 directions fixed before the main batch (that one and 15 random
   ones; F-test). Also recorded, but not calibrated as tests because the components
   are strongly correlated: ‖d̄‖² / (tr Σ̂_d / n) (mean 1 without bias) and the
   fraction of components with |z| > 3. Suh, Simchowitz, Zhang & Tedrake (2022), "Do
   Differentiable Simulators Give Better Policy Gradients?", §3, report such bias for
   stiff or discontinuous dynamics.
3. APG, DPG (DDPG) and PPO on Pendulum-v1, each through its ``make_train`` with the
   settings of its docstring (PPO: benchmarks/learning.py's ppo-pendulum), only
   ``total_timesteps`` set to the shared budget (APG's env steps are num_envs × H per
   update; DPG's num_envs is raised at budgets ≥ 200k, see ``DPG_ENVS_ABOVE``), several
   seeds in one ``jit(vmap)``; wall time including compilation, one after another in
   the same process, and the greedy return of the final policy over whole 200-step
   episodes (mean ± sd over seeds).

    python benchmarks/pathwise.py                   # ~19 minutes on 2 shared cores
    python benchmarks/pathwise.py --quick           # small sizes, 2–5 minutes
    python benchmarks/pathwise.py --parts pendulum  # part 2 alone (trains APG for it)

Writes pathwise.json (pathwise_<parts>.json for a subset, ``_quick`` with --quick) and
pathwise_lqg.png, pathwise_pendulum.png, pathwise_learning.png to --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import io
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from estimators import machine  # benchmarks/ is on sys.path when run as a script
from jax.flatten_util import ravel_pytree
from scipy import stats

import pgjax
from pgjax import output
from pgjax.algos import apg, dpg, networks, population, ppo
from pgjax.envs import lqg as lqg_env
from pgjax.estimators import pathwise

# ---------------------------------------------------------------------------- 1. LQG

LQG_GAIN = ((-1.0, -1.5),)  # K [1, 2]: ρ(√γ (A + BK)) < 1 for the double integrator
LQG_STD = (0.5,)
LQG_ESTIMATORS = (
    "pathwise",
    "score_function",
    "score_function_baseline",
    "mixture_0.5",
    "mixture_alpha_star",
)


def _lqg_policy(theta, x):
    return x @ theta["K"].T, theta["std"]


def _flat_lqg(grad) -> jax.Array:
    """θ = [K row-major, σ], the order of ``LQGGradient.flat``."""
    return jnp.concatenate([jnp.ravel(grad["K"]), jnp.ravel(grad["std"])])


def _discounted_to_go(rewards, gamma):
    """Σ_{t'≥t} γ^{t'} r_{t'}, ``[H, ...]``."""
    weights = gamma ** jnp.arange(rewards.shape[0], dtype=rewards.dtype)
    weights = weights.reshape((-1,) + (1,) * (rewards.ndim - 1))
    return jax.lax.cumsum(weights * rewards, axis=0, reverse=True)


def make_lqg_sampler(env, env_params, theta, horizon: int, chunk: int):
    """``sample(key, baseline [H]) -> (pw, sf, sf_b [chunk, 3], to_go [H])``."""
    gamma = float(env_params.discount)
    step = functools.partial(lqg_env.dynamics, env_params)

    def one(x0, eps, w, baseline):
        g_pw, roll = pathwise.pathwise_gradient(_lqg_policy, step, theta, x0, eps, w, gamma=gamma)
        g_sf, _ = pathwise.rollout_score_function_gradient(
            _lqg_policy, step, theta, x0, eps, w, gamma=gamma
        )
        g_b, _ = pathwise.rollout_score_function_gradient(
            _lqg_policy, step, theta, x0, eps, w, gamma=gamma, baseline=baseline
        )
        return (
            _flat_lqg(g_pw),
            _flat_lqg(g_sf),
            _flat_lqg(g_b),
            _discounted_to_go(roll.rewards, gamma),
        )

    @jax.jit
    def sample(key, baseline):
        k0, k1, k2 = jax.random.split(key, 3)
        x0 = env.sample_initial_state(k0, env_params, (chunk,))
        eps = jax.random.normal(k1, (chunk, horizon, env.num_inputs))
        w = env.sample_process_noise(k2, env_params, (chunk, horizon))
        pw, sf, sfb, to_go = jax.vmap(one, in_axes=(0, 0, 0, None))(x0, eps, w, baseline)
        return pw, sf, sfb, jnp.mean(to_go, axis=0)

    return sample


def _draw(sample, key, baseline, n: int, chunk: int):
    parts = [jax.device_get(sample(k, baseline)) for k in jax.random.split(key, n // chunk)]
    return [np.concatenate([p[i] for p in parts]).astype(np.float64) for i in range(3)], np.mean(
        [p[3] for p in parts], axis=0
    )


def _mean_test(samples: np.ndarray, exact: np.ndarray) -> dict:
    n = samples.shape[0]
    mean = samples.mean(axis=0)
    cov = np.cov(samples, rowvar=False)
    se = np.sqrt(np.diag(cov) / n)
    z = (mean - exact) / se
    d = mean - exact
    t2 = float(n * d @ np.linalg.solve(cov, d))
    return {
        "mean": mean.tolist(),
        "exact": exact.tolist(),
        "se": se.tolist(),
        "z": z.tolist(),
        "max_abs_z": float(np.max(np.abs(z))),
        "passed": bool(np.max(np.abs(z)) < 3),
        "hotelling_t2": t2,
        "chi2_p": float(stats.chi2.sf(t2, df=samples.shape[1])),
    }


def _covariance_test(samples: np.ndarray, exact_cov: np.ndarray) -> dict:
    """Sample covariance against the exact one: relative errors of the trace and of the
    largest |entry|, with SEs from the spread of the per-sample products."""
    n = samples.shape[0]
    centered = samples - samples.mean(axis=0)
    squares = np.sum(centered**2, axis=1)
    trace, trace_se = squares.mean() * n / (n - 1), squares.std(ddof=1) / math.sqrt(n)
    exact_trace = float(np.trace(exact_cov))
    p, q = np.unravel_index(np.argmax(np.abs(exact_cov)), exact_cov.shape)
    products = centered[:, p] * centered[:, q]
    entry, entry_se = products.mean() * n / (n - 1), products.std(ddof=1) / math.sqrt(n)
    exact_entry = float(exact_cov[p, q])
    return {
        "trace": float(trace),
        "exact_trace": exact_trace,
        "trace_rel_error": float(trace / exact_trace - 1),
        "trace_rel_se": float(trace_se / exact_trace),
        "entry": [int(p), int(q)],
        "entry_value": float(entry),
        "exact_entry": exact_entry,
        "entry_rel_error": float(entry / exact_entry - 1),
        "entry_rel_se": float(entry_se / abs(exact_entry)),
    }


def lqg_study(horizons, n: int, chunk: int, key) -> dict:
    env, env_params = pgjax.envs.make("LQG")
    problem = env.problem(env_params)
    K, std = jnp.asarray(LQG_GAIN, jnp.float32), jnp.asarray(LQG_STD, jnp.float32)
    assert bool(pgjax.exact.lqg_is_stable(problem, K))
    theta = {"K": K, "std": std}
    rows = []
    for horizon in horizons:
        start = time.perf_counter()
        sample = make_lqg_sampler(env, env_params, theta, horizon, chunk)
        pilot_key, main_key = jax.random.split(jax.random.fold_in(key, horizon))
        zero = jnp.zeros((horizon,), jnp.float32)
        (pilot_pw, _, _), pilot_to_go = _draw(sample, pilot_key, zero, max(chunk, n // 16), chunk)
        baseline = jnp.asarray(pilot_to_go, jnp.float32)  # bₜ from the pilot: unbiased
        (pilot_pw, _, pilot_b), _ = _draw(sample, pilot_key, baseline, max(chunk, n // 16), chunk)
        # α* from the first 32768 pilot samples: the figures in benchmarks/README.md were
        # measured so (inverse_variance_alpha overflowed int32 beyond 46341 samples then;
        # fixed since), and a rerun with the same keys reproduces them
        alpha_star = float(
            pathwise.inverse_variance_alpha(pilot_pw[:32768], pilot_b[:32768], paired=True)
        )
        (pw, sf, sfb), _ = _draw(sample, main_key, baseline, n, chunk)
        estimates = {
            "pathwise": pw,
            "score_function": sf,
            "score_function_baseline": sfb,
            "mixture_0.5": np.asarray(pathwise.alpha_mixture(pw, sfb, alpha=0.5)),
            "mixture_alpha_star": np.asarray(pathwise.alpha_mixture(pw, sfb, alpha=alpha_star)),
        }
        exact = np.asarray(
            pgjax.exact.lqg_gradient(problem, K, std, horizon=horizon).flat(), np.float64
        )
        row = {
            "horizon": horizon,
            "n": n,
            "alpha_star": alpha_star,
            "estimators": {name: _mean_test(x, exact) for name, x in estimates.items()},
        }
        for name, x in estimates.items():
            row["estimators"][name]["trace_cov"] = float(np.trace(np.cov(x, rowvar=False)))
        if horizon == 1:
            b0 = float(baseline[0])
            exact_moments = {
                "pathwise": pgjax.exact.lqg_one_step_moments(problem, K, std, "pathwise"),
                "score_function": pgjax.exact.lqg_one_step_moments(
                    problem, K, std, "score_function"
                ),
                "score_function_baseline": pgjax.exact.lqg_one_step_moments(
                    problem, K, std, "score_function", baseline=b0
                ),
            }
            row["covariance"] = {
                name: _covariance_test(estimates[name], np.asarray(m.covariance, np.float64))
                for name, m in exact_moments.items()
            }
            for name, m in exact_moments.items():  # the closed-form mean, too
                row["covariance"][name]["exact_mean_matches_gradient"] = bool(
                    np.allclose(np.asarray(m.mean), exact, rtol=1e-4, atol=1e-5)
                )
        row["seconds"] = time.perf_counter() - start
        rows.append(row)
    return {
        "K": np.asarray(K).tolist(),
        "std": np.asarray(std).tolist(),
        "discount": float(env_params.discount),
        "rows": rows,
    }


def print_lqg(result: dict) -> None:
    print(f"{'H':>4} {'estimator':<26}{'max|z|':>8}{'T² (χ²₃ p)':>18}{'tr Σ':>12}  pass")
    for row in result["rows"]:
        for name, r in row["estimators"].items():
            label = name if name != "mixture_alpha_star" else f"mixture α*={row['alpha_star']:.3f}"
            print(
                f"{row['horizon']:>4} {label:<26}{r['max_abs_z']:>8.2f}"
                f"{r['hotelling_t2']:>9.2f} ({r['chi2_p']:.2f})"
                f"{r['trace_cov']:>12.4g}  {'ok' if r['passed'] else 'FAIL'}"
            )
    for row in result["rows"]:
        if "covariance" not in row:
            continue
        print(f"\nH = 1, sample covariance (n = {row['n']:,}) against lqg_one_step_moments:")
        print(f"{'estimator':<26}{'tr rel. err ± SE':>22}{'max entry':>10}{'rel. err ± SE':>22}")
        for name, c in row["covariance"].items():
            print(
                f"{name:<26}{c['trace_rel_error']:>+12.4f} ± {c['trace_rel_se']:<7.4f}"
                f"{tuple(c['entry'])!s:>10}{c['entry_rel_error']:>+12.4f} ± "
                f"{c['entry_rel_se']:<7.4f}"
            )


# ----------------------------------------------------------------------- 2. Pendulum-v1


def _pendulum_policy(actor):
    def policy(params, state):
        head = actor.apply(params, state[1])
        return head.mean, jnp.exp(head.log_std)

    return policy


def make_pendulum_sampler(env, env_params, actor, params, horizon: int, chunk: int, gamma: float):
    """``sample(key, baseline [H], direction [P]) -> sums`` over a chunk of trajectories
    of the pathwise, score-function and score-function-with-baseline estimates."""
    policy = _pendulum_policy(actor)
    flat0, unravel = ravel_pytree(params)

    def step(state, action, key):
        env_state, _ = state
        obs, env_state, reward, _, _ = env.step_env(key, env_state, action, env_params)
        return (env_state, obs), reward.astype(jnp.float32)

    def one(key, baseline, flat):
        reset_key, noise_key, env_key = jax.random.split(key, 3)
        obs, env_state = env.reset_env(reset_key, env_params)
        start = (env_state, obs)
        noise = jax.random.normal(noise_key, (horizon, 1))
        keys = jax.random.split(env_key, horizon)
        p = unravel(flat)
        g_pw, roll = pathwise.pathwise_gradient(policy, step, p, start, noise, keys, gamma=gamma)
        g_sf, _ = pathwise.rollout_score_function_gradient(
            policy, step, p, start, noise, keys, gamma=gamma
        )
        g_b, _ = pathwise.rollout_score_function_gradient(
            policy, step, p, start, noise, keys, gamma=gamma, baseline=baseline
        )
        flat_of = lambda g: ravel_pytree(g)[0]  # noqa: E731
        return flat_of(g_pw), flat_of(g_sf), flat_of(g_b), _discounted_to_go(roll.rewards, gamma)

    @jax.jit
    def sample(key, baseline, directions):
        pw, sf, sfb, to_go = jax.vmap(one, in_axes=(0, None, None))(
            jax.random.split(key, chunk), baseline, flat0
        )
        d = pw - sfb
        sums = {}
        for name, x in (("pw", pw), ("sf", sf), ("sfb", sfb), ("d", d)):
            sums[name] = jnp.sum(x, axis=0)
            sums[name + "2"] = jnp.sum(x * x, axis=0)
        sums["cross"] = jnp.sum(pw * sfb, axis=0)
        sums["to_go"] = jnp.sum(to_go, axis=0)  # [H]
        return sums, d @ directions.T  # [chunk, k]: d projected on fixed directions

    return sample, flat0.size


def _accumulate(sample, key, baseline, directions, n: int, chunk: int):
    """Sums over n trajectories, and the ``[n, k]`` projections of d."""
    total, projections = None, []
    for k in jax.random.split(key, n // chunk):
        sums, proj = jax.device_get(sample(k, baseline, directions))
        part = {name: np.asarray(v, np.float64) for name, v in sums.items()}
        total = part if total is None else {name: total[name] + part[name] for name in total}
        projections.append(np.asarray(proj, np.float64))
    return total, np.concatenate(projections)


PROJECTIONS = 16  # the pilot's pathwise direction and 15 random unit directions


def _projected_test(projections: np.ndarray) -> dict:
    """Hotelling's T² of the mean of d along k directions fixed before the main batch:
    (n − k) / (k (n − 1)) · T² ~ F(k, n − k) without bias (normal approximation of d̄)."""
    n, k = projections.shape
    mean = projections.mean(axis=0)
    cov = np.cov(projections, rowvar=False)
    t2 = float(n * mean @ np.linalg.solve(cov, mean))
    f = (n - k) / (k * (n - 1)) * t2
    z = mean / np.sqrt(np.diag(cov) / n)
    return {
        "projected_bias_z": float(z[0]),
        "projected_z_random": z[1:].tolist(),
        "projected_t2": t2,
        "projected_k": k,
        "projected_p": float(stats.f.sf(f, k, n - k)),
    }


def _moments(sums: dict, name: str, n: int):
    mean = sums[name] / n
    var = (sums[name + "2"] - n * mean**2) / (n - 1)
    return mean, np.maximum(var, 0.0)


def pendulum_study(
    label: str, actor, params, horizons, n: int, chunk: int, gamma: float, key
) -> dict:
    env0, env_params = pgjax.envs.make("Pendulum-v1")
    env = env0.with_transition_gradients()
    rows = []
    for horizon in horizons:
        start = time.perf_counter()
        sample, size = make_pendulum_sampler(env, env_params, actor, params, horizon, chunk, gamma)
        pilot_key, main_key = jax.random.split(jax.random.fold_in(key, horizon))
        pilot_n = max(chunk, n // 8)
        pilot, _ = _accumulate(
            sample, pilot_key, jnp.zeros((horizon,)), jnp.zeros((PROJECTIONS, size)), pilot_n, chunk
        )
        baseline = jnp.asarray(pilot["to_go"] / pilot_n, jnp.float32)
        random = np.asarray(jax.random.normal(jax.random.key(5), (PROJECTIONS - 1, size)))
        directions = np.concatenate([pilot["pw"][None], random])
        directions /= np.maximum(np.linalg.norm(directions, axis=1, keepdims=True), 1e-30)
        sums, projections = _accumulate(
            sample, main_key, baseline, jnp.asarray(directions, jnp.float32), n, chunk
        )
        means, traces = {}, {}
        for name in ("pw", "sf", "sfb", "d"):
            mean, var = _moments(sums, name, n)
            means[name], traces[name] = mean, float(np.sum(var))
        cross = float(np.sum((sums["cross"] - n * means["pw"] * means["sfb"]) / (n - 1)))
        denominator = traces["pw"] + traces["sfb"] - 2 * cross
        alpha_star = (
            float(np.clip((traces["sfb"] - cross) / denominator, 0, 1)) if denominator > 0 else 0.5
        )
        mix_trace = (
            alpha_star**2 * traces["pw"]
            + (1 - alpha_star) ** 2 * traces["sfb"]
            + 2 * alpha_star * (1 - alpha_star) * cross
        )
        _, var_d = _moments(sums, "d", n)
        se_d = np.sqrt(var_d / n)
        z = np.where(se_d > 0, means["d"] / np.where(se_d > 0, se_d, 1), 0.0)
        norm_sf = float(np.linalg.norm(means["sfb"]))
        rows.append(
            {
                "horizon": horizon,
                "n": n,
                "pilot_n": pilot_n,
                "parameters": int(size),
                "trace_pathwise": traces["pw"],
                "trace_score_function": traces["sf"],
                "trace_score_function_baseline": traces["sfb"],
                "trace_difference": traces["d"],
                "alpha_star": alpha_star,
                "trace_mixture_alpha_star": float(mix_trace),
                "norm_pathwise_mean": float(np.linalg.norm(means["pw"])),
                "norm_score_function_mean": norm_sf,
                "norm_difference": float(np.linalg.norm(means["d"])),
                "cosine_pw_sf": float(
                    means["pw"] @ means["sfb"] / max(np.linalg.norm(means["pw"]) * norm_sf, 1e-30)
                ),
                # E = 1 without bias, but the components are strongly correlated, so its
                # spread without bias is up to that of χ²₁ (and the |z| > 3 fraction is not
                # calibrated at 0.27 %): reported, not tested; the test is the projected one
                "bias_ratio": float(np.sum(means["d"] ** 2) / (traces["d"] / n)),
                "frac_abs_z_over_3": float(np.mean(np.abs(z) > 3)),
                **_projected_test(projections),
                "seconds": time.perf_counter() - start,
            }
        )
    return {"policy": label, "gamma": gamma, "rows": rows, "crossing": _crossing(rows)}


def _crossing(rows) -> dict:
    """The first H at which the pathwise trace exceeds each score function's."""
    out = {}
    for name in ("trace_score_function", "trace_score_function_baseline"):
        above = [r["horizon"] for r in rows if r["trace_pathwise"] > r[name]]
        out[name] = above[0] if above else None
    return out


def print_pendulum(result: dict) -> None:
    print(
        f"policy: {result['policy']}, γ = {result['gamma']}, "
        f"P = {result['rows'][0]['parameters']} parameters"
    )
    print(
        f"{'H':>4}{'n':>7}{'tr Σ_pw':>11}{'tr Σ_sf':>11}{'tr Σ_sf,b':>11}{'α*':>7}"
        f"{'tr Σ_α*':>11}{'‖d̄‖²/(trΣ_d/n)':>17}{'z_pilot':>9}{'T²₁₆ p':>9}"
    )
    for r in result["rows"]:
        print(
            f"{r['horizon']:>4}{r['n']:>7}{r['trace_pathwise']:>11.3g}"
            f"{r['trace_score_function']:>11.3g}{r['trace_score_function_baseline']:>11.3g}"
            f"{r['alpha_star']:>7.3f}{r['trace_mixture_alpha_star']:>11.3g}"
            f"{r['bias_ratio']:>17.3f}{r['projected_bias_z']:>9.2f}"
            f"{r['projected_p']:>9.3f}"
        )
    c = result["crossing"]
    print(
        f"pathwise trace first above the score function's at H = "
        f"{c['trace_score_function']} (no baseline), {c['trace_score_function_baseline']} "
        f"(pilot baseline); None: never in the horizons run"
    )


# ------------------------------------------------------------------ 3. APG, DPG, PPO

PPO_PENDULUM = ppo.PPOConfig(
    total_timesteps=1_000_000,
    num_envs=16,
    num_steps=128,
    update_epochs=10,
    num_minibatches=16,
    learning_rate=1e-3,
    gamma=0.95,
    ent_coef=0.0,
)  # benchmarks/learning.py ppo-pendulum
DPG_ENVS_ABOVE = (200_000, 64)  # at budgets ≥ 200k, 64 envs: 16× fewer gradient steps/step


def configs(budget: int) -> dict:
    dpg_envs = DPG_ENVS_ABOVE[1] if budget >= DPG_ENVS_ABOVE[0] else 4
    return {
        "apg": (apg, apg.APGConfig(total_timesteps=budget)),
        "dpg": (dpg, dpg.DPGConfig(total_timesteps=budget, num_envs=dpg_envs)),
        "ppo": (ppo, dataclasses.replace(PPO_PENDULUM, total_timesteps=budget)),
    }


class _Head:
    def __init__(self, policy):
        self.policy = policy

    def apply(self, params, obs):
        return self.policy.head(params, obs)


def greedy_returns(policy, params, episodes: int, key) -> np.ndarray:
    """``[seeds, episodes]`` undiscounted returns of whole 200-step episodes, greedy."""
    env, env_params = pgjax.envs.make("Pendulum-v1")
    flat = jax.vmap(lambda p: ravel_pytree(p)[0])(params)
    _, unravel = ravel_pytree(jax.tree.map(lambda x: x[0], params))
    evaluate = population.make_evaluate(env, env_params, _Head(policy), unravel, deterministic=True)
    seeds = flat.shape[0]
    points = jnp.repeat(flat, episodes, axis=0)  # member i·E + e: seed i's episode e
    returns = jax.jit(evaluate)(jax.random.split(key, seeds * episodes), points).mean
    return np.asarray(returns).reshape(seeds, episodes)


def learning_study(budgets, seeds: int, episodes: int, key, apg_alone=()):
    """Each of `budgets` for all three loops, then APG alone at each of `apg_alone`."""
    env, env_params = pgjax.envs.make("Pendulum-v1")
    rows, trained = [], {}
    runs = [(budget, name, *run) for budget in budgets for name, run in configs(budget).items()]
    runs += [(budget, "apg", *configs(budget)["apg"]) for budget in apg_alone]
    for budget, name, module, cfg in runs:
        trainer = module.make_train(cfg, env, env_params)
        keys = jax.random.split(jax.random.fold_in(key, budget), seeds)
        start = time.perf_counter()
        compiled = jax.jit(jax.vmap(trainer)).lower(keys).compile()
        compile_s = time.perf_counter() - start
        state, metrics = compiled(keys)
        jax.block_until_ready(state)
        wall_s = time.perf_counter() - start
        params = trainer.policy.params_of(state)
        returns = greedy_returns(trainer.policy, params, episodes, jax.random.key(7))
        per_seed = returns.mean(axis=1)
        curve = np.asarray(metrics["episode_return"], np.float64)  # [seeds, updates]
        tail = curve[:, -max(1, curve.shape[1] // 10) :]
        rows.append(
            {
                "algo": name,
                "budget": budget,
                "seeds": seeds,
                "same_budget_comparison": budget in budgets,
                "env_steps": trainer.num_updates * trainer.steps_per_update,
                "updates": trainer.num_updates,
                "steps_per_update": trainer.steps_per_update,
                "config": dataclasses.asdict(cfg),
                "compile_s": compile_s,
                "wall_s": wall_s,
                "eval_episodes": episodes,
                "greedy_return_per_seed": per_seed.tolist(),
                "greedy_return_mean": float(per_seed.mean()),
                "greedy_return_sd": float(per_seed.std(ddof=1)) if seeds > 1 else 0.0,
                # the loop's own episode_return over its last 10 % of updates (APG's: of
                # its H-step unrolls; DPG's and PPO's: completed episodes, NaN-free mean)
                "train_episode_return_last10pct": output.nan_as_none(
                    float(np.nanmean(tail)) if np.isfinite(tail).any() else math.nan
                ),
            }
        )
        print(
            f"  {name} @ {budget:,}: {rows[-1]['greedy_return_mean']:.1f} ± "
            f"{rows[-1]['greedy_return_sd']:.1f}, wall {wall_s:.1f} s "
            f"(compile {compile_s:.1f} s)",
            flush=True,
        )
        if name == "apg":
            trained[budget] = (trainer.policy, jax.tree.map(lambda x: x[0], params))
    return rows, trained


def print_learning(rows) -> None:
    print(
        f"{'algo':<5}{'budget':>11}{'env steps':>11}{'updates':>9}"
        f"{'greedy return (mean ± sd)':>28}{'compile s':>11}{'wall s':>9}{'× PPO wall':>11}"
    )
    for r in rows:
        ppo_wall = next(
            (x["wall_s"] for x in rows if x["algo"] == "ppo" and x["budget"] == r["budget"]),
            math.nan,
        )
        print(
            f"{r['algo']:<5}{r['budget']:>11,}{r['env_steps']:>11,}{r['updates']:>9,}"
            f"{r['greedy_return_mean']:>18.1f} ± {r['greedy_return_sd']:<7.1f}"
            f"{r['compile_s']:>11.1f}{r['wall_s']:>9.1f}{r['wall_s'] / ppo_wall:>11.2f}"
        )


# ----------------------------------------------------------------------------- figures


def _save(figure, path) -> None:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    output.write_bytes(path, buffer.getvalue())


def plot_pendulum(studies, path) -> None:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(6.5 * len(studies), 4.2 * 2))
    axes = figure.subplots(2, len(studies), squeeze=False)
    for column, study in enumerate(studies):
        rows = study["rows"]
        h = np.array([r["horizon"] for r in rows])
        top, bottom = axes[0, column], axes[1, column]
        for key, label in (
            ("trace_pathwise", "pathwise"),
            ("trace_score_function", "score function"),
            ("trace_score_function_baseline", "score function, pilot baseline"),
            ("trace_mixture_alpha_star", "α*-mixture (paired)"),
        ):
            top.plot(h, [r[key] for r in rows], marker="o", markersize=3, label=label)
        top.set(
            xscale="log",
            yscale="log",
            xlabel="horizon H",
            ylabel="tr Cov of one-trajectory estimate",
            title=f"Pendulum-v1, {study['policy']} (n = {rows[0]['n']:,}/H)",
        )
        top.legend(fontsize="small")
        bottom.plot(
            h,
            [r["projected_bias_z"] for r in rows],
            marker="o",
            markersize=3,
            label="z of d̄ along the pilot pathwise direction",
        )
        bottom.plot(
            h,
            [r["bias_ratio"] for r in rows],
            marker="s",
            markersize=3,
            label="‖d̄‖² / (tr Σ_d / n)  (mean 1 if unbiased)",
        )
        bottom.plot(
            h,
            [-math.log10(max(r["projected_p"], 1e-300)) for r in rows],
            marker="^",
            markersize=3,
            label=f"−log₁₀ p of T² on {rows[0]['projected_k']} fixed directions",
        )
        for level in (-3, 3):
            bottom.axhline(level, color="grey", ls="--", lw=0.8)
        bottom.axhline(1, color="grey", ls=":", lw=0.8)
        bottom.set(
            xscale="log",
            xlabel="horizon H",
            ylabel="SE units / ratio",
            title="pathwise − score function (pilot baseline), same trajectories",
        )
        bottom.legend(fontsize="small")
    figure.tight_layout()
    _save(figure, path)


def plot_lqg(result, path) -> None:
    from matplotlib.figure import Figure

    figure = Figure(figsize=(7, 4))
    ax = figure.subplots()
    names = list(result["rows"][0]["estimators"])
    width = 0.8 / len(names)
    for i, name in enumerate(names):
        z = [row["estimators"][name]["max_abs_z"] for row in result["rows"]]
        ax.bar(np.arange(len(z)) + i * width, z, width, label=name)
    ax.axhline(3, color="tab:red", ls="--", lw=1, label="|z| = 3")
    ax.set_xticks(
        np.arange(len(result["rows"])) + 0.4 - width / 2,
        [f"H = {row['horizon']}" for row in result["rows"]],
    )
    ax.set(
        ylabel="max_p |mean − exact| / SE",
        title=f"LQG: every estimator against lqg_gradient (n = {result['rows'][0]['n']:,} per H)",
    )
    ax.legend(fontsize="x-small")
    figure.tight_layout()
    _save(figure, path)


def plot_learning(rows, path) -> None:
    from matplotlib.figure import Figure

    budgets = sorted({r["budget"] for r in rows if r["same_budget_comparison"]})
    figure = Figure(figsize=(11, 4))
    left, right = figure.subplots(1, 2)
    for algo in ("apg", "dpg", "ppo"):
        mine = [next(r for r in rows if r["algo"] == algo and r["budget"] == b) for b in budgets]
        left.errorbar(
            budgets,
            [r["greedy_return_mean"] for r in mine],
            yerr=[r["greedy_return_sd"] for r in mine],
            marker="o",
            capsize=3,
            label=algo,
        )
        right.plot(budgets, [r["wall_s"] for r in mine], marker="o", label=algo)
    for r in rows:
        if not r["same_budget_comparison"]:
            left.errorbar(
                [r["budget"]],
                [r["greedy_return_mean"]],
                yerr=[r["greedy_return_sd"]],
                marker="*",
                markersize=10,
                color="tab:blue",
                capsize=3,
                label=f"{r['algo']} alone at {r['budget']:,}",
            )
            right.plot([r["budget"]], [r["wall_s"]], marker="*", markersize=10, color="tab:blue")
    left.set(
        xscale="log",
        xlabel="env-step budget",
        ylabel="greedy return (200 steps)",
        title=f"Pendulum-v1, mean ± sd over {rows[0]['seeds']} seeds",
    )
    right.set(
        xscale="log",
        yscale="log",
        xlabel="env-step budget",
        ylabel="wall s (compile included)",
        title="wall time, all seeds in one jit(vmap)",
    )
    left.legend(fontsize="small")
    right.legend(fontsize="small")
    figure.tight_layout()
    _save(figure, path)


# -------------------------------------------------------------------------------- main


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument(
        "--parts",
        nargs="+",
        default=["lqg", "learning", "pendulum"],
        choices=["lqg", "learning", "pendulum"],
    )
    parser.add_argument("--seeds", type=int, default=None)
    parser.add_argument(
        "--out",
        default="benchmarks/results",
        help="folder for pathwise*.json and *.png (default: %(default)s)",
    )
    args = parser.parse_args(argv)
    output.check_destinations(folders=[args.out], on_error=parser.error)
    info = machine()
    print(
        f"Pathwise vs score function — {info['cpu']}, {info['cores']} cores, jax "
        f"{info['jax']}{' (--quick)' if args.quick else ''}\n",
        flush=True,
    )
    quick = args.quick
    results = {"machine": info, "quick": quick}
    key = jax.random.key(0)
    t0 = time.perf_counter()

    if "lqg" in args.parts:
        horizons, n, chunk = (
            ([1, 10], 1 << 14, 1 << 12) if quick else ([1, 5, 20, 100], 1 << 20, 1 << 16)
        )
        start = time.perf_counter()
        results["lqg"] = lqg_study(horizons, n, chunk, jax.random.fold_in(key, 1))
        results["lqg"]["seconds"] = time.perf_counter() - start
        print(
            f"1. LQG, K = {results['lqg']['K']}, σ = {results['lqg']['std']}, "
            f"γ = {results['lqg']['discount']}, n = {n:,} per H (pilot n/16 for b and α*), "
            f"{results['lqg']['seconds']:.1f} s; pass: every component's |z| < 3"
        )
        print_lqg(results["lqg"])
        plot_lqg(results["lqg"], os.path.join(args.out, "pathwise_lqg.png"))
        print(flush=True)

    trained = {}
    if "learning" in args.parts:
        budgets = [20_000] if quick else [20_000, 1_000_000]
        apg_alone = [] if quick else [3_200_000]  # APGConfig's own budget (its docstring)
        seeds = args.seeds or (2 if quick else 3)
        episodes = 8 if quick else 16
        print(
            f"3. APG vs DPG vs PPO on Pendulum-v1, {seeds} seeds per run, greedy return over "
            f"{episodes} whole episodes per seed; 2 shared cores, so wall times compare "
            f"only within this run",
            flush=True,
        )
        start = time.perf_counter()
        rows, trained = learning_study(
            budgets, seeds, episodes, jax.random.fold_in(key, 3), apg_alone
        )
        results["learning"] = {"rows": rows, "seconds": time.perf_counter() - start}
        print_learning(rows)
        plot_learning(rows, os.path.join(args.out, "pathwise_learning.png"))
        print(flush=True)

    if "pendulum" in args.parts:
        horizons = [1, 5, 20, 50, 200] if quick else [1, 2, 5, 10, 20, 50, 100, 200]
        n, chunk = (512, 256) if quick else (4096, 512)
        cfg = apg.APGConfig()
        env, env_params = pgjax.envs.make("Pendulum-v1")
        actor = networks.policy_for_env(env, env_params, cfg.network, cfg.hidden, cfg.activation)
        init = actor.init(jax.random.key(11), jnp.zeros((1, 3), jnp.float32))
        policies = [("APG's MLP at init", actor, init)]
        if not trained and not quick:  # the trained policy of part 3, trained here alone
            print("training APG alone at 3,200,000 steps for part 2's trained policy", flush=True)
            seeds = args.seeds or 3
            _, trained = learning_study([], seeds, 16, jax.random.fold_in(key, 3), [3_200_000])
        if trained:
            budget = max(trained)
            policy, params = trained[budget]
            policies.append((f"after APG, {budget:,} steps (seed 0)", policy.module, params))
        studies = []
        for i, (label, module, params) in enumerate(policies):
            start = time.perf_counter()
            study = pendulum_study(
                label,
                module,
                params,
                horizons,
                n,
                chunk,
                cfg.gamma,
                jax.random.fold_in(key, 20 + i),
            )
            study["seconds"] = time.perf_counter() - start
            studies.append(study)
            print(
                f"2. Pendulum-v1, n = {n:,} trajectories per H (pilot n/8), "
                f"{study['seconds']:.1f} s"
            )
            print_pendulum(study)
            print(flush=True)
        results["pendulum"] = studies
        plot_pendulum(studies, os.path.join(args.out, "pathwise_pendulum.png"))

    results["seconds"] = time.perf_counter() - t0
    parts = "" if len(set(args.parts)) == 3 else "_" + "_".join(sorted(set(args.parts)))
    name = f"pathwise{parts}{'_quick' if quick else ''}.json"
    output.write_json(os.path.join(args.out, name), results)
    print(f"wrote {args.out}/{name} and pathwise_*.png ({results['seconds']:.0f} s)")


if __name__ == "__main__":
    main()
