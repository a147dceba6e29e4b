"""rejax's PPO with pgjax's PPO settings, timed; prints one JSON line. Worker of throughput.py.

Runs under the rejax virtual environment's python (rejax 0.1.3 needs gymnax < 1.0, pgjax
needs gymnax ≥ 1.0; set-up in throughput.py's docstring), never inside pgjax's process:

    /tmp/rejax_venv/bin/python benchmarks/_rejax_ppo.py --settings '{...}' --seed 0 [--seeds 8]

`--settings` is the JSON throughput.py derives from ``pgjax.algos.ppo.PPOConfig`` (its
field names); :func:`make_ppo` maps each to rejax's name. rejax's own ``train`` is what
is timed, with one evaluation only, after the last update (``eval_freq`` = all the
steps, no initial evaluation): 128 episodes of the final stochastic policy, whose mean
return is the reported final return.

What rejax does differently and cannot be configured (so not a setting mismatch):
gradients are clipped elementwise (``optax.clip``) rather than by global norm, Adam's
ε is 1e-8 (pgjax 1e-5), layers use flax's default initialisation (pgjax orthogonal),
actor and critic have separate Adam states, and gymnax 0.0.9 has no truncation flag, so
a time-limit cut is bootstrapped as a termination.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os

import jax
import numpy as np
import optax
import rejax
from _timing import compile_and_run, run_record


def make_ppo(settings: dict) -> rejax.PPO:
    """A rejax PPO configured with pgjax's PPOConfig field values `settings`."""
    if not (settings["clip_value"] and settings["normalize_advantages"]):
        raise ValueError("rejax's PPO always clips the value loss and normalises advantages")
    batch = settings["num_envs"] * settings["num_steps"]
    if settings["total_timesteps"] % batch:
        raise ValueError(f"total_timesteps must be a multiple of num_envs × num_steps = {batch}")
    minibatch_steps = (
        settings["total_timesteps"]
        // batch
        * settings["update_epochs"]
        * settings["num_minibatches"]
    )
    learning_rate = (
        optax.linear_schedule(settings["learning_rate"], 0.0, minibatch_steps)
        if settings["anneal_lr"]
        else settings["learning_rate"]
    )
    return rejax.PPO.create(
        env=settings["env"],
        total_timesteps=settings["total_timesteps"],
        eval_freq=settings["total_timesteps"],
        skip_initial_evaluation=True,
        num_envs=settings["num_envs"],
        num_steps=settings["num_steps"],
        num_epochs=settings["update_epochs"],
        num_minibatches=settings["num_minibatches"],
        learning_rate=learning_rate,
        gamma=settings["gamma"],
        gae_lambda=settings["gae_lambda"],
        clip_eps=settings["clip_eps"],
        ent_coef=settings["ent_coef"],
        vf_coef=settings["vf_coef"],
        max_grad_norm=settings["max_grad_norm"],
        agent_kwargs={
            "hidden_layer_sizes": tuple(settings["hidden"]),
            "activation": settings["activation"],
        },
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--settings", required=True, help="PPOConfig fields as JSON")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--seeds",
        type=int,
        default=None,
        help="train seeds S, S+1, …, S+N-1 in one jit(vmap(train)) instead",
    )
    args = parser.parse_args(argv)
    settings = json.loads(args.settings)
    algo = make_ppo(settings)
    if args.seeds is None:
        (_, (_, returns)), compile_s, run_s = compile_and_run(algo.train, jax.random.key(args.seed))
        finals = [float(np.mean(returns[-1]))]
    else:
        keys = jax.vmap(jax.random.key)(np.arange(args.seed, args.seed + args.seeds))
        (_, (_, returns)), compile_s, run_s = compile_and_run(jax.vmap(algo.train), keys)
        finals = [float(np.mean(row[-1])) for row in np.asarray(returns)]
    record = run_record(
        f"rejax {importlib.metadata.version('rejax')}",
        args.seed,
        settings["total_timesteps"],
        compile_s,
        run_s,
        float(np.mean(finals)),
    )
    print(
        json.dumps(
            {
                **record,
                "final_returns": finals,
                "gymnax": importlib.metadata.version("gymnax"),
                "jax": jax.__version__,
                "xla_flags": os.environ.get("XLA_FLAGS", ""),
            }
        )
    )


if __name__ == "__main__":
    main()
