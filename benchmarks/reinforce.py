"""REINFORCE studies: baselines and reward-to-go on CartPole, and three small worlds.

- **CartPole-v1**: REINFORCE without a baseline, with the mean, the learned V(s) and the
  least-squares (vanilla PG) baseline, and with whole-episode returns, at equal
  simulated env steps. Final return = mean over the completed episodes of the last 10%
  of updates (``learning.summarize``); mean ± standard error over seeds.
- **ShortCorridor** (Sutton & Barto Example 13.1, linear policy): the final P(right)
  against the exact optimum argmaxₚ J(p), found with :mod:`pgjax.exact`.
- **AliasedGridworld** (linear policy): π(E | grey) and π(W | grey) in the two aliased
  cells, which the best stochastic policy plays 50/50.
- **RockPaperScissors** against the best-responding opponent: the distance of the policy
  to uniform play, max over the opponent's previous move o of ½‖π(·|o) − u‖₁ (the first
  round is left out: there the opponent's model is uniform, it plays ROCK, PAPER is best).

    python benchmarks/reinforce.py            # 8 seeds, ~5 minutes on 2 CPU cores
    python benchmarks/reinforce.py --quick    # 2 seeds, tiny settings (compile-bound)
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from estimators import machine  # benchmarks/ is on sys.path when run as a script
from learning import summarize

import pgjax
from pgjax import exact, output
from pgjax.algos import networks, reinforce, trainer
from pgjax.envs import aliased_gridworld, rock_paper_scissors

CARTPOLE_BASE = reinforce.ReinforceConfig(total_timesteps=300_000)
CARTPOLE_VARIANTS = {
    "no baseline": dict(baseline="none"),
    "mean baseline": dict(baseline="mean"),
    "learned baseline": dict(baseline="learned"),
    "least-squares baseline": dict(baseline="least_squares"),
    "whole-episode return": dict(baseline="none", returns="episode"),
}
SMALL_WORLDS = {
    "ShortCorridor": (
        {},
        reinforce.ReinforceConfig(
            total_timesteps=4_000_000,
            num_envs=8,
            max_episode_steps=200,
            gamma=1.0,
            baseline="none",
            learning_rate=1e-2,
            anneal_lr=True,
            network="linear",
        ),
    ),
    "AliasedGridworld": (
        {},
        reinforce.ReinforceConfig(
            total_timesteps=1_000_000,
            num_envs=16,
            gamma=0.9,
            baseline="learned",
            learning_rate=3e-2,
            network="linear",
        ),
    ),
    "RockPaperScissors": (
        {"best_responds": True},
        reinforce.ReinforceConfig(
            total_timesteps=1_000_000,
            num_envs=16,
            gamma=0.99,
            baseline="learned",
            learning_rate=1e-2,
            network="linear",
        ),
    ),
}


def _biased_start(env_name, params):
    """A linear policy far from the studied optimum, so that convergence shows: P(right) =
    0.1 in the corridor, π(E|grey) ≈ 0.85 in the gridworld, ROCK ≈ 0.8 in every round."""
    policy = params["params"]["policy"]
    theta = policy["theta"]  # [features + bias, actions]
    if env_name == "ShortCorridor":
        theta = theta.at[-1, 0].set(jnp.log(9.0))
    elif env_name == "AliasedGridworld":  # the wall-to-the-south feature: grey cells only
        theta = theta.at[2, aliased_gridworld.EAST].set(3.0)
    else:
        theta = theta.at[-1, rock_paper_scissors.ROCK].set(2.0)
    return {"params": {**params["params"], "policy": {**policy, "theta": theta}}}


def _policy_probe(env_name, model):
    """params -> the probabilities a study watches, a small vector."""
    if env_name == "ShortCorridor":
        obs = jnp.ones((1, 1))
        return lambda params: jax.nn.softmax(model.apply(params, obs)[0].logits)[0, 1:]
    if env_name == "AliasedGridworld":
        grey = jnp.asarray(aliased_gridworld.WALLS[aliased_gridworld.GREY_CELLS[0]])[None]
        return lambda params: jax.nn.softmax(model.apply(params, grey)[0].logits)[0]
    contexts = jnp.concatenate([jnp.zeros((1, 3)), jnp.eye(3)])  # first round, then o = 0..2
    return lambda params: jax.nn.softmax(model.apply(params, contexts)[0].logits).reshape(-1)


def _train(config, env_name, seeds, key, probe=False, **overrides):
    """Trains `seeds` seeds at once; metrics. With `probe`, from a biased linear policy
    (:func:`_biased_start`) and with the watched probabilities of every update."""
    env, env_params = pgjax.envs.make(env_name, **overrides)
    base = reinforce.make_train(config, env, env_params)
    init, update = base.init, base.update
    if probe:

        def init(key):
            state = base.init(key)
            return state._replace(params=_biased_start(env_name, state.params))

        watch = _policy_probe(env_name, networks.for_env(env, env_params, config))

        def update(state):
            state, metrics = base.update(state)
            return state, {**metrics, "probe": watch(state.params)}

    train = trainer.Trainer(init, update, base.num_updates, base.steps_per_update)
    keys = jax.random.split(key, seeds)
    start = time.perf_counter()
    _, metrics = jax.jit(jax.vmap(train))(keys)
    metrics = jax.device_get(metrics)
    return metrics, train, time.perf_counter() - start


def _mean_se(x):
    x = np.asarray(x, np.float64)
    return float(np.mean(x)), float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0


def cartpole_study(seeds, quick):
    rows = []
    for name, change in CARTPOLE_VARIANTS.items():
        config = dataclasses.replace(CARTPOLE_BASE, **change)
        if quick:
            config = dataclasses.replace(config, total_timesteps=40_000, num_envs=4)
        metrics, train, wall = _train(config, "CartPole-v1", seeds, jax.random.key(0))
        final, running, steps_to = summarize(metrics, train.steps_per_update, 475.0)
        mean, se = _mean_se(final)
        rows.append(
            {
                "study": "cartpole",
                "variant": name,
                "config": dataclasses.asdict(config),
                "seeds": seeds,
                "final_return": final.tolist(),
                "mean": mean,
                "se": se,
                "all_updates_return": np.nanmean(metrics["episode_return"], axis=1).tolist(),
                "steps_to_475": steps_to,
                "valid_steps_per_update": float(np.mean(metrics["transitions"])),
                "wall_s": wall,
                "curve_steps": (
                    (np.arange(running.shape[1]) + 1) * train.steps_per_update
                ).tolist(),
                "curve": running.tolist(),
            }
        )
    return rows


def short_corridor_optimum(env_params) -> float:
    """argmaxₚ J(p) of the exact MDP on a fine grid of p = π(RIGHT)."""
    env, _ = pgjax.envs.make("ShortCorridor")
    mdp = env.tabular(env_params)
    grid = jnp.linspace(1e-3, 1 - 1e-3, 99_901)

    def value(p):
        policy = jnp.broadcast_to(jnp.stack([1 - p, p]), (4, 2))
        return exact.start_value(mdp, policy)

    return float(grid[jnp.argmax(jax.vmap(value)(grid))])


def _quick(config):
    return dataclasses.replace(
        config, total_timesteps=max(config.total_timesteps // 50, config.num_envs * 200)
    )


def small_world_study(env_name, seeds, quick):
    overrides, config = SMALL_WORLDS[env_name]
    config = _quick(config) if quick else config
    metrics, train, wall = _train(
        config, env_name, seeds, jax.random.key(1), probe=True, **overrides
    )
    probe = np.asarray(metrics["probe"], np.float64)  # [seeds, updates, k]
    tail = max(1, probe.shape[1] // 10)
    row = {
        "study": env_name,
        "config": dataclasses.asdict(config),
        "overrides": overrides,
        "seeds": seeds,
        "wall_s": wall,
        "curve_steps": ((np.arange(probe.shape[1]) + 1) * train.steps_per_update).tolist(),
    }
    if env_name == "ShortCorridor":
        _, env_params = pgjax.envs.make(env_name)
        optimum = short_corridor_optimum(env_params)
        p_right = probe[:, -tail:, 0].mean(axis=1)
        row.update(
            target=optimum,
            final=p_right.tolist(),
            start=float(probe[0, 0, 0]),
            curve=probe[..., 0].tolist(),
            error=np.abs(p_right - optimum).tolist(),
            quantity="P(right)",
        )
    elif env_name == "AliasedGridworld":
        east, west = (
            probe[:, -tail:, a].mean(axis=1)
            for a in (aliased_gridworld.EAST, aliased_gridworld.WEST)
        )
        share = east / (east + west)
        row.update(
            target=0.5,
            final=share.tolist(),
            p_east=east.tolist(),
            p_west=west.tolist(),
            error=np.abs(share - 0.5).tolist(),
            start=float(probe[0, 0, 1] / (probe[0, 0, 1] + probe[0, 0, 3])),
            curve=(probe[..., 1] / (probe[..., 1] + probe[..., 3])).tolist(),
            quantity="π(E|grey) / (π(E|grey) + π(W|grey))",
        )
    else:
        policies = probe.reshape(probe.shape[:2] + (rock_paper_scissors.NUM_CONTEXTS, 3))
        # contexts 1..3 only: in the first round the opponent's model of the agent is still
        # uniform, so it plays ROCK (ties go to the lowest index) and PAPER is best there
        after = policies[:, :, 1:]
        distance = 0.5 * np.abs(after - 1 / 3).sum(axis=-1).max(axis=-1)  # [seeds, updates]
        row.update(
            target=0.0,
            final=distance[:, -tail:].mean(axis=1).tolist(),
            start=float(distance[0, 0]),
            curve=distance.tolist(),
            error=distance[:, -tail:].mean(axis=1).tolist(),
            final_policies=policies[:, -1].tolist(),
            quantity="max over o of TV(π(·|o), uniform)",
        )
    returns = np.asarray(metrics["episode_return"], np.float64)
    row["final_return"] = returns[:, -tail:].mean(axis=1).tolist()
    row["mean"], row["se"] = _mean_se(row["final"])
    return row


def print_tables(cartpole, worlds):
    print(
        f"{'CartPole-v1 variant':<26}{'final return (mean ± se)':>26}"
        f"{'all updates (mean ± se)':>25}{'valid steps/upd':>17}{'wall s':>8}"
    )
    for r in cartpole:
        overall, overall_se = _mean_se(r["all_updates_return"])
        print(
            f"{r['variant']:<26}{r['mean']:>17.1f} ± {r['se']:<6.1f}"
            f"{overall:>16.1f} ± {overall_se:<6.1f}"
            f"{r['valid_steps_per_update']:>17.0f}{r['wall_s']:>8.1f}"
        )
    print()
    print(
        f"{'small world':<19}{'quantity':<38}{'start':>7}{'target':>8}"
        f"{'final (mean ± se)':>20}{'max |err|':>10}{'wall s':>8}"
    )
    for r in worlds:
        print(
            f"{r['study']:<19}{r['quantity']:<38}{r['start']:>7.3f}{r['target']:>8.3f}"
            f"{r['mean']:>11.3f} ± {r['se']:<6.3f}{max(r['error']):>10.3f}{r['wall_s']:>8.1f}"
        )


def plot(cartpole, worlds, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        1, 1 + len(worlds), figsize=(4.5 * (1 + len(worlds)), 3.4), squeeze=False
    )
    ax = axes[0, 0]
    for r, color in zip(cartpole, plt.rcParams["axes.prop_cycle"].by_key()["color"], strict=False):
        curves = np.asarray(r["curve"], np.float64)
        ax.plot(
            r["curve_steps"],
            np.nanmean(curves, axis=0),
            color=color,
            lw=1.5,
            label=f"{r['variant']} ({r['mean']:.0f})",
        )
    ax.set_title("REINFORCE on CartPole-v1 (mean of seeds)")
    ax.set_xlabel("simulated env steps")
    ax.set_ylabel("episode return")
    ax.legend(loc="upper left", fontsize=7)
    for ax, r in zip(axes[0, 1:], worlds, strict=True):
        for curve in np.asarray(r["curve"], np.float64):
            ax.plot(r["curve_steps"], curve, color="tab:blue", alpha=0.5, lw=1)
        ax.axhline(r["target"], color="tab:red", ls="--", lw=1, label="target")
        ax.set_title(r["study"])
        ax.set_xlabel("simulated env steps")
        ax.set_ylabel(r["quantity"], fontsize=8)
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--quick", action="store_true", help="tiny settings, seconds")
    parser.add_argument(
        "--out",
        default="benchmarks/results",
        help="folder for reinforce.json and reinforce.png (default: %(default)s)",
    )
    args = parser.parse_args(argv)
    output.check_destinations(folders=[args.out], on_error=parser.error)
    seeds = 2 if args.quick else args.seeds
    info = machine()
    print(
        f"pgjax REINFORCE studies — {info['cpu']}, {info['cores']} cores, jax {info['jax']}, "
        f"{seeds} seeds\n"
    )
    cartpole = cartpole_study(seeds, args.quick)
    worlds = [small_world_study(name, seeds, args.quick) for name in SMALL_WORLDS]
    print_tables(cartpole, worlds)
    output.write_json(
        os.path.join(args.out, "reinforce.json"),
        {"machine": info, "cartpole": cartpole, "small_worlds": worlds},
    )
    plot(cartpole, worlds, os.path.join(args.out, "reinforce.png"))
    print(f"\nwrote {args.out}/reinforce.json and reinforce.png")


if __name__ == "__main__":
    main()
