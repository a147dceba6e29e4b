"""When does truncation-correct bootstrapping matter? Three treatments of a time-limit cut.

A time limit ends an episode that could have gone on. pgjax's loops bootstrap such a cut
from V(s_cut) of the state the agent really reached (gymnax's
``info["final_observation"]``). Two common alternatives are compared with it, on the
same loop, seeds and key; only what the loop is told at a cut differs:

- ``correct``: truncated, bootstrapped from V(s_cut) (pgjax's default);
- ``naive``: the cut is reported as a termination, so its value is taken to be 0;
- ``through_reset``: truncated, but bootstrapped from the observation after the
  auto-reset, V(s₀′) of the next episode's first state (a common bug: bootstrapping
  from the ``obs`` that ``step`` returns).

:class:`TimeLimitTreatment` does this as a gymnax wrapper, so the loops run unchanged.
The grid: PPO and A2C (IMPALA on the discrete envs) on Pendulum-v1,
MountainCarContinuous-v0, CartPole-v1 and Acrobot-v1 with their own time limits and
shortened ones, at γ = 0.95, 0.99 and 0.999 (the effective horizon 1/(1 − γ) = 20, 100,
1000 steps against the limit). One program per (loop, env, limit, treatment) trains
the three γ × ``--seeds`` seeds at once (γ is a traced config leaf: :mod:`pgjax.runs.sweep`),
from checkpoints (a killed study resumes inside a program), and each program's three cells
are written to ``--out/truncation/cells/`` as it ends.

Per cell:

- **learning**: the final return (the mean over the completed episodes of the last 10 % of
  updates, as in benchmarks/learning.py) and the area under the curve (the mean of the
  running return over all updates) of every seed;
- **the mechanism**, at each seed's final parameters: episodes of the trained policy in
  the env with its limit raised by H steps, where the states at the original limit are
  the cut states s_cut (of the episodes still running then). Their true continuation
  value is estimated by the Monte-Carlo return of the next H = ⌈ln 100/(1 − γ)⌉ steps
  (92, 461 and 4,603: the tail beyond them weighs γᴴ ≤ 1 %);
  against it the trained critic's V(s_cut), the naive target 0 and the through-reset
  target V(s₀′); and the advantage bias the wrong bootstrap causes k steps before the cut,
  with the trained critic, which decays as (γλ)ᵏ.

The comparison: per (loop, env, limit, γ), the seed-paired differences naive − correct and
through_reset − correct of the final return and the AUC (the same seed starts from the
same parameters under every treatment), their mean, 95 % t confidence interval and the
paired t-test's p-value, with Holm's correction over every comparison of the study.

    python benchmarks/truncation.py              # the grid, 16 seeds (see --budget)
    python benchmarks/truncation.py --quick      # CartPole, limit 25, A2C, 2 seeds: a smoke test

Writes truncation.json (every cell and comparison) to --out, truncation.png to --figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import shutil
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from estimators import machine  # benchmarks/ is on sys.path when run as a script

import pgjax

if __name__ == "__main__":
    pgjax.use_cpu_cores()

import learning
from gymnax.wrappers.purerl import GymnaxWrapper

from pgjax import output
from pgjax.algos import a2c, impala, networks, ppo
from pgjax.runs import sweep

TREATMENTS = ("correct", "naive", "through_reset")
GAMMAS = (0.95, 0.99, 0.999)
SEEDS = 16
ALPHA = 0.05  # the family-wise error rate of the Holm-corrected tests


class TimeLimitTreatment(GymnaxWrapper):
    """`env`, with what its time-limit cuts tell the loop set by `treatment`.

    A step that is truncated and not terminated (a cut) is passed on unchanged
    (``correct``), as a termination with ``truncated`` False (``naive``), or with
    ``info["final_observation"]`` replaced by the auto-reset observation, the one
    ``step`` returns (``through_reset``). Terminations, rewards, states and every other
    step are the wrapped env's.
    """

    def __init__(self, env, treatment: str):
        if treatment not in TREATMENTS:
            raise ValueError(f"treatment must be one of {TREATMENTS}, got {treatment!r}")
        super().__init__(env)
        self.treatment = treatment

    def step(self, key, state, action, params=None):
        obs, state, reward, terminated, truncated, info = self._env.step(key, state, action, params)
        cut = truncated & ~terminated
        if self.treatment == "naive":
            terminated = terminated | cut
            truncated = jnp.zeros_like(truncated)
            info = {**info, "terminated": terminated, "truncated": truncated}
        elif self.treatment == "through_reset":
            final = jax.tree.map(
                lambda reset, reached: jnp.where(cut, reset, reached),
                obs,
                info["final_observation"],
            )
            info = {**info, "final_observation": final}
        return obs, state, reward, terminated, truncated, info


class Env(NamedTuple):
    threshold: float  # benchmarks/learning.py's bar, for the learning curves
    limits: tuple[int, ...]  # its own time limit first, then the shortened one
    steps: int  # env steps per seed


ENVS = {
    "CartPole-v1": Env(475.0, (500, 100), 200_000),
    "Acrobot-v1": Env(-100.0, (500, 200), 200_000),
    "Pendulum-v1": Env(-300.0, (200, 50), 300_000),
    "MountainCarContinuous-v0": Env(90.0, (999, 200), 200_000),
}
DISCRETE = ("CartPole-v1", "Acrobot-v1")


def base_config(algo: str, env: str, steps: int):
    """The loop's config for `env`: benchmarks/learning.py's task settings where it has
    them (PPO on Pendulum: 16 envs × 128 steps, 10 epochs), its defaults otherwise."""
    task = learning.TASKS.get(f"{algo}-{env.split('-')[0].lower()}")
    classes = {"ppo": ppo.PPOConfig, "a2c": a2c.A2CConfig, "impala": impala.IMPALAConfig}
    config = task.config if task is not None else classes[algo]()
    return dataclasses.replace(config, total_timesteps=steps)


class Program(NamedTuple):
    algo: str
    env: str
    limit: int
    treatment: str

    @property
    def name(self) -> str:
        return f"{self.algo}-{self.env}-limit{self.limit}-{self.treatment}"


def grid(algos, envs) -> list[Program]:
    """Every program of the study: PPO everywhere, A2C and IMPALA on the discrete envs
    (A2C solves neither continuous env with its defaults: benchmarks/README.md)."""
    programs = []
    for algo in algos:
        for env in envs:
            if algo != "ppo" and env not in DISCRETE:
                continue
            for limit in ENVS[env].limits:
                programs.extend(Program(algo, env, limit, t) for t in TREATMENTS)
    return programs


EPISODES = 32  # per seed, for the mechanism


def continuation_steps(gamma: float) -> int:
    """H = ⌈ln 100 / (1 − γ)⌉: the return beyond it weighs γᴴ ≤ 1 % of the value scale."""
    return math.ceil(math.log(100) / (1 - gamma))


@functools.cache
def _cut_study(module, env_name: str, limit: int, horizon: int):
    """The jitted :func:`cut_states` over seeds for one network, env and H, γ and λ
    traced, so that the three treatments of a (loop, env, limit, γ) share one program."""
    return jax.jit(
        jax.vmap(
            lambda params, key, gamma, lambda_: cut_states(
                module,
                params,
                key,
                gamma,
                lambda_,
                env_name=env_name,
                limit=limit,
                horizon=horizon,
            ),
            in_axes=(0, 0, None, None),
        )
    )


def cut_states(module, params, key, gamma, lambda_, *, env_name: str, limit: int, horizon: int):
    """The mechanism at one seed's final parameters (see the module docstring).

    EPISODES episodes of the trained policy run for ``limit + H`` steps in the env with
    its limit raised by `horizon` H; those with no termination in their first `limit`
    steps would have been cut at s_cut = s_limit by the original limit. Returns
    ``(reached [E], G [E], V(s_cut) [E], V(s₀′) [E], {treatment: Â [limit, E]})``:
    which episodes reach the cut, the discounted return of the H steps after it, the
    critic there and at a fresh reset's first state, and GAE(γ, λ) over the first `limit`
    steps with the cut bootstrapped as each treatment does, all with the trained critic.
    """
    env, env_params = pgjax.envs.make(env_name, max_steps_in_episode=limit + horizon)
    num_envs = EPISODES
    reset_key, steps_key = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(
        jax.random.split(reset_key, num_envs), env_params
    )
    _, reset_values = module.apply(params, obs)  # V(s₀′): the through-reset target

    def step(carry, step_key):
        obs, state, alive = carry
        head, value = module.apply(params, obs)
        action_key, env_key = jax.random.split(step_key)
        action = networks.sample(action_key, head)
        next_obs, state, reward, terminated, _, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(env_key, num_envs), state, action, env_params
        )
        record = (reward.astype(jnp.float32), value, alive, terminated)
        return (next_obs, state, alive & ~terminated), record

    keys = jax.random.split(steps_key, limit + horizon)
    _, (rewards, values, alive, terminated) = jax.lax.scan(
        step, (obs, state, jnp.ones(num_envs, bool)), keys
    )
    reached = alive[limit]
    discounts = gamma ** jnp.arange(horizon, dtype=jnp.float32)
    continuation = jnp.sum(discounts[:, None] * rewards[limit:] * alive[limit:], axis=0)
    cut_values = values[limit]
    last = jnp.zeros((limit, num_envs), bool).at[-1].set(True)  # the step whose successor is s_cut
    next_values = values[1 : limit + 1]
    flags = {
        "correct": (terminated[:limit], last, next_values),
        "naive": (terminated[:limit] | last, None, next_values),
        "through_reset": (terminated[:limit], last, next_values.at[-1].set(reset_values)),
    }
    advantages = {
        name: pgjax.gae(
            rewards[:limit],
            values[:limit],
            bootstrap,
            terminated=term,
            truncated=trunc,
            gamma=gamma,
            lambda_=lambda_,
        )
        for name, (term, trunc, bootstrap) in flags.items()
    }
    return reached, continuation, cut_values, reset_values, advantages


BIAS_LAGS = (0, 1, 2, 5, 10, 20, 50, 100)


def mechanism(module, params, env_name, limit, gamma, lambda_) -> dict[str, Any]:
    """:func:`cut_states` for every seed, summarised over the cut episodes of all seeds."""
    seeds = jax.tree.leaves(params)[0].shape[0]
    reached, true_value, cut_values, reset_values, advantages = jax.device_get(
        _cut_study(module, env_name, limit, continuation_steps(gamma))(
            params, jax.random.split(jax.random.key(7), seeds), gamma, lambda_
        )
    )
    out: dict[str, Any] = {
        "continuation_steps": continuation_steps(gamma),
        "cut_fraction": float(reached.mean()),
    }
    if not reached.any():
        return out
    g = true_value[reached]
    out.update(
        true_value_mean=float(g.mean()),
        true_value_se=float(g.std(ddof=1) / math.sqrt(g.size)) if g.size > 1 else math.nan,
        critic_error_mean=float((cut_values[reached] - g).mean()),
        critic_error_rmse=float(np.sqrt(((cut_values[reached] - g) ** 2).mean())),
        naive_target_error_mean=float(-g.mean()),
        through_reset_target_error_mean=float((reset_values[reached] - g).mean()),
    )
    correct = advantages["correct"]  # [seeds, limit, envs]
    out["advantage_std"] = float(correct.transpose(0, 2, 1)[reached].std())
    out["advantage_bias"] = {
        name: {
            str(k): float((advantages[name] - correct)[:, limit - 1 - k, :][reached].mean())
            for k in BIAS_LAGS
            if k < limit
        }
        for name in ("naive", "through_reset")
    }
    return out


def _cell_path(cells: str, program: Program, gamma: float) -> str:
    return os.path.join(cells, f"{program.name}-gamma{gamma}.json")


def _stored(path: str, expected: dict) -> dict | None:
    """The cell stored at `path` if it is one of this study's settings, None if absent;
    a file that is not (corrupt, or other seeds or steps) ends the run in one line."""
    if not os.path.exists(path):
        return None
    try:
        with open(path) as file:
            cell = json.load(file)
        same = all(cell[name] == value for name, value in expected.items())
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise SystemExit(
            f"truncation.py: {path}: not a cell of this study ({error}); delete it"
        ) from None
    if not same:
        raise SystemExit(
            f"truncation.py: {path} holds a cell of other settings "
            f"({', '.join(f'{k}={cell.get(k)!r}' for k in expected)}); delete it or pick --out"
        )
    return cell


def run_program(program: Program, seeds: int, steps: int, folder: str) -> list[dict]:
    """Trains the three γ × `seeds` of `program` (resuming from its checkpoints), writes
    its cells as they are summarised, and returns them."""
    cells = str(output.ensure_folder(os.path.join(folder, "cells")))
    identity = [
        {**program._asdict(), "gamma": gamma, "seeds": seeds, "steps": steps} for gamma in GAMMAS
    ]
    stored = [_stored(_cell_path(cells, program, g["gamma"]), g) for g in identity]
    if all(cell is not None for cell in stored):
        return stored  # type: ignore[return-value]
    env, env_params = pgjax.envs.make(program.env, max_steps_in_episode=program.limit)
    wrapped = TimeLimitTreatment(env, program.treatment)
    config = base_config(program.algo, program.env, steps)
    checkpoints = os.path.join(folder, "checkpoints", program.name)
    started = time.perf_counter()
    result = sweep.train(
        program.algo,
        wrapped,
        env_params,
        config,
        {"gamma": list(GAMMAS)},
        seeds=range(seeds),
        checkpoints=checkpoints,
        progress=True,
        run_info={"env": program.env, "limit": program.limit, "treatment": program.treatment},
    )
    wall_s = time.perf_counter() - started
    policy = registry_policy(program.algo, config, wrapped, env_params)
    threshold = ENVS[program.env].threshold
    out = []
    for index, cell in enumerate(identity):
        metrics = result.metrics[index]
        steps_per_update = int(result.steps_total[index][0])
        final, running, _ = learning.summarize(metrics, steps_per_update, threshold)
        started_mechanism = time.perf_counter()
        cell = {
            **cell,
            "final_return": final.tolist(),
            "auc": np.nanmean(running, axis=1).tolist(),
            "curve_steps": (steps_per_update * np.arange(1, running.shape[1] + 1)).tolist(),
            "curve_mean": np.nanmean(running, axis=0).tolist(),
            "mechanism": mechanism(
                policy.module,
                result.policies[index],
                program.env,
                program.limit,
                cell["gamma"],
                float(config.gae_lambda),
            ),
            "train_wall_s": wall_s / len(GAMMAS),
        }
        cell["mechanism_wall_s"] = time.perf_counter() - started_mechanism
        output.write_json(_cell_path(cells, program, cell["gamma"]), output.nan_as_none(cell))
        out.append(cell)
    shutil.rmtree(checkpoints, ignore_errors=True)  # its cells are written
    return out


def registry_policy(algo, config, env, env_params):
    from pgjax.runs import registry

    return registry.get(algo).make_train(config, env, env_params).policy


def _paired(a, b) -> dict[str, float]:
    """b − a over the seeds where both are finite: mean, 95 % t interval, paired t-test p."""
    from scipy import stats

    a, b = np.asarray(a, float), np.asarray(b, float)
    both = np.isfinite(a) & np.isfinite(b)
    d = b[both] - a[both]
    n = int(d.size)
    if n < 2:
        return {"n": n, "mean": math.nan, "low": math.nan, "high": math.nan, "p": math.nan}
    se = float(d.std(ddof=1) / math.sqrt(n))
    half = float(stats.t.ppf(0.975, n - 1)) * se
    p = (
        float(stats.ttest_rel(b[both], a[both]).pvalue)
        if se > 0
        else (1.0 if d.mean() == 0 else 0.0)
    )
    return {
        "n": n,
        "mean": float(d.mean()),
        "low": float(d.mean()) - half,
        "high": float(d.mean()) + half,
        "p": p,
    }


def compare(cells: list[dict]) -> list[dict]:
    """Per (loop, env, limit, γ), naive − correct and through_reset − correct of the final
    return and the AUC, with Holm's step-down correction over every test made."""
    by_key: dict[tuple, dict[str, dict]] = {}
    for cell in cells:
        key = (cell["algo"], cell["env"], cell["limit"], cell["gamma"])
        by_key.setdefault(key, {})[cell["treatment"]] = cell
    rows = []
    for (algo, env, limit, gamma), treated in sorted(by_key.items()):
        if "correct" not in treated:
            continue
        base = treated["correct"]
        for name in ("naive", "through_reset"):
            if name not in treated:
                continue
            row = {"algo": algo, "env": env, "limit": limit, "gamma": gamma, "treatment": name}
            row["correct_final_mean"] = float(np.nanmean(base["final_return"]))
            for measure in ("final_return", "auc"):
                row[measure] = _paired(base[measure], treated[name][measure])
            rows.append(row)
    tests = [
        (row, m) for row in rows for m in ("final_return", "auc") if math.isfinite(row[m]["p"])
    ]
    order = sorted(range(len(tests)), key=lambda i: tests[i][0][tests[i][1]]["p"])
    running = 0.0
    for rank, i in enumerate(order):  # Holm: p₍ᵢ₎·(m − i + 1), kept monotone
        row, m = tests[i]
        running = max(running, min(1.0, row[m]["p"] * (len(tests) - rank)))
        row[m]["p_holm"] = running
        row[m]["significant"] = running < ALPHA
    return rows


def table(rows: list[dict]) -> str:
    header = (
        f"{'loop':<7}{'env':<26}{'limit':>6}{'γ':>7}  {'treatment':<14}{'correct final':>14}"
        f"{'Δ final [95% CI]':>30}{'p (Holm)':>10}{'Δ AUC [95% CI]':>30}{'p (Holm)':>10}"
    )
    lines = [header, "-" * len(header)]
    for row in rows:

        def cell(m, row=row):
            r = row[m]
            star = "*" if r.get("significant") else " "
            interval = f"{r['mean']:+.1f} [{r['low']:+.1f}, {r['high']:+.1f}]"
            return f"{interval:>30}{r.get('p_holm', math.nan):>9.3f}{star}"

        lines.append(
            f"{row['algo']:<7}{row['env']:<26}{row['limit']:>6}{row['gamma']:>7}  "
            f"{row['treatment']:<14}{row['correct_final_mean']:>14.1f}"
            f"{cell('final_return')}{cell('auc')}"
        )
    return "\n".join(lines)


def mechanism_table(cells: list[dict]) -> str:
    header = (
        f"{'loop':<7}{'env':<26}{'limit':>6}{'γ':>7}  {'treatment':<14}{'cut %':>6}"
        f"{'true V(s_cut)':>14}{'critic err':>11}{'naive tgt err':>14}{'reset tgt err':>14}"
        f"{'naive Â bias k=0/10/50':>26}"
    )
    lines = [header, "-" * len(header)]
    for c in cells:
        m = c["mechanism"]
        if "true_value_mean" not in m:
            lines.append(
                f"{c['algo']:<7}{c['env']:<26}{c['limit']:>6}{c['gamma']:>7}  "
                f"{c['treatment']:<14}{0:>6.0f}  (no episode reaches the limit)"
            )
            continue
        bias = m["advantage_bias"]["naive"]
        lags = "/".join(f"{bias[k]:+.1f}" if k in bias else "–" for k in ("0", "10", "50"))
        lines.append(
            f"{c['algo']:<7}{c['env']:<26}{c['limit']:>6}{c['gamma']:>7}  {c['treatment']:<14}"
            f"{100 * m['cut_fraction']:>6.0f}{m['true_value_mean']:>14.1f}"
            f"{m['critic_error_mean']:>+11.1f}{m['naive_target_error_mean']:>+14.1f}"
            f"{m['through_reset_target_error_mean']:>+14.1f}{lags:>26}"
        )
    return "\n".join(lines)


def plot(rows: list[dict], path: str) -> None:
    """One column per env, the final return above and the AUC below: the seed-paired
    Δ (treatment − correct) with its 95 % interval at each limit and γ, one marker per
    loop and treatment, filled where the Holm-corrected test rejects."""
    from matplotlib.figure import Figure

    envs = sorted({row["env"] for row in rows})
    figure = Figure(figsize=(4.6 * len(envs), 7.2))
    axes = figure.subplots(2, len(envs), squeeze=False)
    colours = {"naive": "tab:red", "through_reset": "tab:purple"}
    shapes = {"ppo": "o", "a2c": "s", "impala": "^"}
    for column, env in enumerate(envs):
        mine = [row for row in rows if row["env"] == env]
        places = sorted({(row["limit"], row["gamma"]) for row in mine}, key=lambda x: (-x[0], x[1]))
        series = sorted({(row["algo"], row["treatment"]) for row in mine})
        width = 0.8 / max(1, len(series))
        for line, (measure, label) in enumerate(
            (("final_return", "Δ final return"), ("auc", "Δ area under the curve"))
        ):
            ax = axes[line, column]
            for j, (algo, treatment) in enumerate(series):
                for row in (r for r in mine if (r["algo"], r["treatment"]) == (algo, treatment)):
                    x = places.index((row["limit"], row["gamma"])) - 0.4 + (j + 0.5) * width
                    r = row[measure]
                    ax.errorbar(
                        x,
                        r["mean"],
                        yerr=[[r["mean"] - r["low"]], [r["high"] - r["mean"]]],
                        fmt=shapes.get(algo, "o"),
                        color=colours[treatment],
                        mfc=colours[treatment] if r.get("significant") else "white",
                        ms=5,
                        lw=1,
                    )
            ax.axhline(0.0, color="grey", lw=0.8)
            ax.set_xticks(range(len(places)))
            ax.set_xticklabels([f"T={lim}\nγ={g}" for lim, g in places], fontsize=7)
            ax.set_ylabel(f"{label} vs correct", fontsize=8)
            if line == 0:
                ax.set_title(env, fontsize=10)
                for algo, treatment in series:
                    ax.plot(
                        [],
                        [],
                        shapes.get(algo, "o"),
                        color=colours[treatment],
                        mfc="white",
                        label=f"{algo} {treatment}",
                    )
                ax.legend(fontsize=6, loc="best")
    figure.suptitle(
        "time-limit cut: naive and through-reset against correct bootstrapping "
        "(95 % CI over seeds; filled: Holm-significant)",
        fontsize=10,
    )
    figure.tight_layout()
    figure.savefig(path, dpi=110)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--algos", nargs="+", default=["ppo", "a2c", "impala"], choices=["ppo", "a2c", "impala"]
    )
    parser.add_argument("--envs", nargs="+", default=list(ENVS), choices=list(ENVS))
    parser.add_argument("--seeds", type=int, default=SEEDS)
    parser.add_argument(
        "--quick",
        action="store_true",
        help="CartPole-v1 at limit 25, A2C, 2 seeds, 2,000 steps: a smoke test",
    )
    parser.add_argument(
        "--out",
        default="benchmarks/results",
        help="folder for truncation.json and the cells (default: %(default)s)",
    )
    parser.add_argument(
        "--figures", default=None, help="folder for truncation.png (default: --out)"
    )
    args = parser.parse_args(argv)
    if args.seeds < 2:
        parser.error(f"--seeds must be at least 2 (a paired test needs two), got {args.seeds}")
    figures = args.figures or args.out
    folder = os.path.join(args.out, "truncation")
    output.check_destinations(
        folders=[args.out, figures, os.path.join(folder, "cells")], on_error=parser.error
    )
    if args.quick:
        programs = [Program("a2c", "CartPole-v1", 25, t) for t in TREATMENTS]
        seeds, steps = 2, {"CartPole-v1": 2_000}
    else:
        programs = grid(args.algos, args.envs)
        seeds, steps = args.seeds, {name: env.steps for name, env in ENVS.items()}
    info = machine()
    print(
        f"truncation study — {info['cpu']}, {info['cores']} cores, jax {info['jax']}: "
        f"{len(programs)} programs × {len(GAMMAS)} γ × {seeds} seeds",
        flush=True,
    )
    cells: list[dict] = []
    started = time.perf_counter()
    for number, program in enumerate(programs):
        cells.extend(run_program(program, seeds, steps[program.env], folder))
        print(
            f"[{number + 1}/{len(programs)}] {program.name}: {time.perf_counter() - started:.0f} s",
            flush=True,
        )
    rows = compare(cells)
    print("\n" + table(rows) + "\n\n" + mechanism_table(cells))
    output.write_json(
        os.path.join(args.out, "truncation.json"),
        output.nan_as_none(
            {
                "machine": info,
                "seeds": seeds,
                "wall_s": time.perf_counter() - started,
                "comparisons": rows,
                "cells": cells,
            }
        ),
    )
    plot(rows, os.path.join(figures, "truncation.png"))
    print(f"\nwrote {args.out}/truncation.json and {figures}/truncation.png")


if __name__ == "__main__":
    main()
