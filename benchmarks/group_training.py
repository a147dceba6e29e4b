"""Training with the group estimators: reward and completion length against tokens, for
GRPO, Dr. GRPO, RLOO, DAPO and GSPO, and PPO with a critic, on token generation.

Two environments: ``TokenReversal`` (reverse 3 binary symbols, then the end token:
the answer has 4 tokens, completions up to 8) and ``TokenSequenceWorld``
(:func:`pgjax.exact.easy_hard_sequence_world`: V = 3, L = 3; an easy prompt that most
completions satisfy and a hard one whose only right answer is the 2-token ``a<end>``,
every 3-token completion wrong). Each row trains 8 seeds (``jax.random.key(0)``, the
seeds over the cores by ``learning.train_over_seeds``) of one loop on one environment
for 150 updates:

- the group loops (:mod:`pgjax.algos.group`, the presets at their defaults but for the
  shared sizes below): 64 completions an update, 8 prompts × G = 8;
- PPO (:mod:`pgjax.algos.ppo`) with its critic: 64 envs × ``max_length`` steps an
  update, γ = 1, λ = 0.95, no entropy bonus, its advantages normalised (PPOConfig's
  defaults otherwise);

each with 4 Adam steps an update (one epoch of 4 shuffled minibatches, the steps after
the first clipped against the policy that sampled), lr 1e-3, not annealed.

The x axis is tokens generated (real env transitions: a group loop simulates whole
rollouts of ``max_length`` steps and masks those after a completion's end; PPO's are all
real). Per update, over the seeds: the mean reward of the completions that ended
(``episode_return``), their mean length (``episode_length``) and, for the group loops,
the mean length of the completions rewarded below their group's mean
(``length_below_group_mean``: the wrong answers of the groups that had a right one, the
completions whose negative advantage GRPO's per-sequence mean divides by their length).
After training each seed's policy samples 1,024 completions: the success rate and the
mean lengths of its right and wrong ones.

The question (Liu et al. 2025, "Understanding R1-Zero-Like Training", §3.1): does the
length of wrong answers grow under GRPO's length normalisation, and not under Dr. GRPO's
constant? Each length is reported at the start (first 10% of updates) and the end (last
10%), mean ± standard error over the seeds.

    python benchmarks/group_training.py            # 2 tasks × 6 loops × 8 seeds
    python benchmarks/group_training.py --quick    # TokenReversal, grpo and ppo, 2 seeds
"""

from __future__ import annotations

import argparse
import io
import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from estimators import machine  # benchmarks/ is on sys.path when run as a script

import pgjax

if __name__ == "__main__":
    pgjax.use_cpu_cores()

import learning

from pgjax import output
from pgjax.algos import group, ppo, rollout
from pgjax.runs import registry

SEEDS = 8
GROUP_LOOPS = ("grpo", "drgrpo", "rloo", "dapo", "gspo")
LOOPS = (*GROUP_LOOPS, "ppo")
# env name -> updates of 64 completions
TASKS = {"TokenReversal": 150, "TokenSequenceWorld": 150}
EVAL_COMPLETIONS = 1024
NUM_ENVS = 64
STEPS_PER_UPDATE = dict(update_epochs=1, num_minibatches=4)


def config_of(loop: str, max_length: int, updates: int):
    """The loop's config at the shared sizes (the module docstring)."""
    if loop == "ppo":
        return ppo.PPOConfig(
            total_timesteps=updates * NUM_ENVS * max_length,
            num_envs=NUM_ENVS,
            num_steps=max_length,
            learning_rate=1e-3,
            anneal_lr=False,
            gamma=1.0,
            ent_coef=0.0,
            **STEPS_PER_UPDATE,
        )
    return group.PRESETS[loop](
        total_timesteps=updates * NUM_ENVS * max_length,
        num_envs=NUM_ENVS,
        group_size=8,
        max_episode_steps=max_length,
        **STEPS_PER_UPDATE,
    )


def evaluate(trainer, env, env_params, states, key, max_length: int) -> dict:
    """Each seed's final policy, sampling `EVAL_COMPLETIONS` completions: success rate
    (reward 1) and the mean lengths of right and wrong ones, ``[seeds]`` each."""
    policy = trainer.policy

    def act(params, obs):
        return policy.head(params, obs), jnp.zeros(obs.shape[:-1])

    sample = rollout.make_episode_rollout(env, env_params, act, EVAL_COMPLETIONS, max_length)

    def one_seed(state, key):
        batch, _ = sample(policy.params_of(state), key)
        mask = batch.mask
        reward = jnp.sum(jnp.where(mask, batch.transitions.reward, 0.0), axis=0)
        length = jnp.sum(mask, axis=0).astype(jnp.float32)
        right = reward >= 1.0
        return (
            jnp.mean(right),
            jnp.sum(jnp.where(right, length, 0.0)) / jnp.maximum(jnp.sum(right), 1),
            jnp.sum(jnp.where(right, 0.0, length)) / jnp.maximum(jnp.sum(~right), 1),
            jnp.sum(~right),
        )

    keys = jax.random.split(key, jax.tree.leaves(states)[0].shape[0])
    success, right, wrong, wrong_count = (
        np.asarray(x) for x in jax.jit(jax.vmap(one_seed))(states, keys)
    )
    return {
        "success": success.tolist(),
        "right_length": np.where(success > 0, right, np.nan).tolist(),
        "wrong_length": np.where(wrong_count > 0, wrong, np.nan).tolist(),
    }


def _start_end(values: np.ndarray) -> dict:
    """The mean over the first and the last 10% of updates per seed, then mean ± SE over
    the seeds (NaN updates, where nothing was measured, left out)."""
    tail = max(1, values.shape[1] // 10)
    out = {}
    for name, part in (("start", values[:, :tail]), ("end", values[:, -tail:])):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a seed with nothing measured
            per_seed = np.nanmean(part, axis=1)
        per_seed = per_seed[np.isfinite(per_seed)]
        out[name] = float(per_seed.mean()) if per_seed.size else None
        out[name + "_se"] = (
            float(per_seed.std(ddof=1) / np.sqrt(per_seed.size)) if per_seed.size > 1 else None
        )
    return out


def run(env_name: str, loop: str, seeds: int, updates: int) -> dict:
    env, env_params = pgjax.envs.make(env_name)
    max_length = env.task.max_length
    config = config_of(loop, max_length, updates)
    trainer = (ppo if loop == "ppo" else group).make_train(config, env, env_params)
    keys = jax.random.split(jax.random.key(0), seeds)
    states, metrics, compile_s, wall_s = learning.train_over_seeds(trainer, keys)
    metrics = {name: np.asarray(value, np.float64) for name, value in metrics.items()}
    tokens = (
        metrics["transitions"]
        if "transitions" in metrics
        else np.full(metrics["episode_return"].shape, float(trainer.steps_per_update))
    )
    evaluation = evaluate(trainer, env, env_params, states, jax.random.key(1), max_length)
    curves = {
        "tokens": np.cumsum(tokens.mean(axis=0)).tolist(),
        "reward": metrics["episode_return"].tolist(),
        "length": metrics["episode_length"].tolist(),
    }
    if "length_below_group_mean" in metrics:
        curves["wrong_length"] = metrics["length_below_group_mean"].tolist()
    return {
        "env": env_name,
        "loop": loop,
        "seeds": seeds,
        "updates": trainer.num_updates,
        "reward": _start_end(metrics["episode_return"]),
        "length": _start_end(metrics["episode_length"]),
        "wrong_length": (
            _start_end(metrics["length_below_group_mean"])
            if "length_below_group_mean" in metrics
            else None
        ),
        "evaluation": evaluation,
        "compile_s": compile_s,
        "wall_s": wall_s,
        "config": registry.config_as_dict(config),
        "curves": output.nan_as_none(curves),
    }


def _pm(part: dict | None, key: str) -> str:
    if part is None or part[key] is None:
        return f"{'—':>13}"
    se = part[key + "_se"]
    return f"{part[key]:>7.2f} ± {se:<4.2f}" if se is not None else f"{part[key]:>13.2f}"


def _mean(values) -> str:
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    return f"{values.mean():>7.2f}" if values.size else f"{'—':>7}"


HEADER = (
    f"{'env':<15}{'loop':<8}{'reward start':>14}{'reward end':>14}{'length start':>14}"
    f"{'length end':>14}{'wrong len start':>16}{'wrong len end':>14}"
    f"{'eval ok':>8}{'len ok':>8}{'len wrong':>10}{'wall s':>8}"
)


def row_line(r: dict) -> str:
    e = r["evaluation"]
    return (
        f"{r['env']:<15}{r['loop']:<8}{_pm(r['reward'], 'start'):>14}{_pm(r['reward'], 'end'):>14}"
        f"{_pm(r['length'], 'start'):>14}{_pm(r['length'], 'end'):>14}"
        f"{_pm(r['wrong_length'], 'start'):>16}{_pm(r['wrong_length'], 'end'):>14}"
        f"{_mean(e['success']):>8}{_mean(e['right_length']):>8}{_mean(e['wrong_length']):>10}"
        f"{r['wall_s']:>8.0f}"
    )


def plot(rows: list[dict], path: str) -> None:
    """Per environment: reward, completion length and wrong-answer length against
    tokens, the mean over the seeds of a 10-update running mean."""
    from matplotlib.figure import Figure

    envs = sorted({r["env"] for r in rows})
    figure = Figure(figsize=(15, 3.8 * len(envs)))
    axes = figure.subplots(len(envs), 3, squeeze=False)
    panels = (
        ("reward", "reward"),
        ("length", "completion length"),
        ("wrong_length", "length below the group's mean reward"),
    )
    for row_axes, env_name in zip(axes, envs, strict=True):
        for ax, (key, label) in zip(row_axes, panels, strict=True):
            for r in (r for r in rows if r["env"] == env_name):
                if key not in r["curves"]:
                    continue
                values = np.asarray(r["curves"][key], np.float64)
                kernel = np.ones(10) / 10
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)  # no seed measured it
                    mean = np.nanmean(values, axis=0)
                smooth = np.convolve(np.nan_to_num(mean), kernel, "valid")
                x = np.asarray(r["curves"]["tokens"])[len(kernel) - 1 :]
                ax.plot(x, smooth, label=r["loop"], lw=1.5)
            ax.set(xlabel="tokens generated", ylabel=label, title=f"{env_name}: {label}")
            ax.title.set_fontsize(10)
            ax.legend(fontsize=8)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    output.write_bytes(path, buffer.getvalue())


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=SEEDS)
    parser.add_argument("--loops", nargs="+", default=list(LOOPS), choices=list(LOOPS))
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--quick", action="store_true", help="grpo and ppo, 2 seeds, 20 updates")
    parser.add_argument(
        "--out", default="benchmarks/results", help="folder for group_training.json"
    )
    parser.add_argument(
        "--plot", default="benchmarks/figures/group_training.png", help="the figure's path"
    )
    args = parser.parse_args(argv)
    output.check_destinations(folders=[args.out], files=[args.plot], on_error=parser.error)
    seeds, loops, tasks = args.seeds, args.loops, {t: TASKS[t] for t in args.tasks}
    if args.quick:
        seeds, loops, tasks = 2, ["grpo", "ppo"], {"TokenReversal": 20}
    info = machine()
    print(
        f"group estimators in training — {info['cpu']}, {info['cores']} cores, {seeds} seeds; "
        "start / end: the first / last 10% of updates, mean ± SE over seeds\n"
    )
    print(HEADER + "\n" + "-" * len(HEADER), flush=True)
    rows = []
    for env_name, updates in tasks.items():
        for loop in loops:
            rows.append(run(env_name, loop, seeds, updates))
            print(row_line(rows[-1]), flush=True)
            output.write_json(
                os.path.join(args.out, "group_training.json"), {"machine": info, "rows": rows}
            )
    plot(rows, args.plot)
    print(f"\nwrote {args.out}/group_training.json and {args.plot}")


if __name__ == "__main__":
    main()
