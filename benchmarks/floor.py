"""The matrix-product floor of one PPO update: how fast any implementation could be here.

A PPO update on CartPole-v1 with ``PPOConfig()`` must do a fixed set of matrix products
whatever library runs it: in each of the 16 minibatch steps, for each layer of the
actor and of the critic, the forward product, the weight gradient and (above the first
layer) the input gradient, on 128 rows; in the rollout, the policy's forward products
on 4 rows at each of the 128 steps; after it, one batched forward pass of both networks
over the 512 observations and of the critic over the 512 successors. This script times
each of those products alone in a compiled loop (the loop's own cost subtracted), adds
them up, and sets the sum beside a measured pgjax update. The sum is a floor: it leaves
out the environment, the activations, the losses, Adam and the shuffles. The
environment's own time is measured apart: the same 4 envs × 128 steps of CartPole-v1
per update with uniformly random actions (``_speed.random_action_ceiling``, gymnax's
auto-reset included), so that products + environment is what no implementation of the
same update can go below.

    python benchmarks/floor.py                      # ~1 minute
    taskset -c 1 python benchmarks/floor.py         # one core: steadier on a shared machine

Divide a library's measured ms per update (``throughput.py``: 512 env steps / its
steps/s) by the floor to see the largest speed-up any implementation could reach on
the same work at float32.
"""

from __future__ import annotations

import argparse
import itertools
import os
import time

import _speed  # benchmarks/ is on sys.path
import jax
import jax.numpy as jnp
from estimators import machine

import pgjax
from pgjax import output
from pgjax.algos import ppo

LOOP = 2000  # products per timing
ROUNDS = 7  # timings per product; the fastest is kept


def time_loop(body, *args) -> float:
    """Seconds per iteration of a compiled LOOP-long scan of `body` on `args`."""
    def step(carry, _):
        out = body(*[a + carry for a in args])  # depends on the carry: not hoisted
        return jnp.sum(out) * 1e-9, None

    run = jax.jit(lambda: jax.lax.scan(step, jnp.float32(0), None, length=LOOP)[0])
    run = run.lower().compile()
    best = float("inf")
    for _ in range(ROUNDS):
        start = time.perf_counter()
        jax.block_until_ready(run())
        best = min(best, time.perf_counter() - start)
    return best / LOOP


def product_seconds(rows: int, inner: int, cols: int, kind: str, loop_cost: float) -> float:
    """One product's time: forward [rows, inner] @ [inner, cols], or its gradients."""
    shapes, body = {
        "forward": (((rows, inner), (inner, cols)), jnp.matmul),
        "weight gradient": (((rows, inner), (rows, cols)), lambda x, delta: x.T @ delta),
        "input gradient": (((rows, cols), (inner, cols)), lambda delta, w: delta @ w.T),
    }[kind]
    keys = jax.random.split(jax.random.key(rows * 7 + inner * 3 + cols), 2)
    args = [jax.random.normal(k, shape) for k, shape in zip(keys, shapes, strict=True)]
    return max(time_loop(body, *args) - loop_cost, 0.0)


def update_products(config: ppo.PPOConfig, obs_dim: int, num_actions: int) -> list[dict]:
    """Every product of one update: rows, inner, cols, kind, and how many times it runs."""
    minibatch = config.batch_size // config.num_minibatches
    minibatch_steps = config.update_epochs * config.num_minibatches
    actor = [obs_dim, *config.hidden, num_actions]
    critic = [obs_dim, *config.hidden, 1]
    products = []

    def add(where, sizes, rows, count, kinds):
        for layer, (inner, cols) in enumerate(itertools.pairwise(sizes)):
            for kind in kinds:
                if kind == "input gradient" and layer == 0:
                    continue  # nothing upstream of the observations needs a gradient
                products.append({"where": where, "layer": layer, "rows": rows, "inner": inner,
                                 "cols": cols, "kind": kind, "count": count})

    for name, sizes in (("actor", actor), ("critic", critic)):
        add(f"minibatch step, {name}", sizes, minibatch, minibatch_steps,
            ("forward", "weight gradient", "input gradient"))
    add("rollout step, actor", actor, config.num_envs, config.num_steps, ("forward",))
    add("after rollout, actor", actor, config.batch_size, 1, ("forward",))
    add("after rollout, critic", critic, config.batch_size, 2, ("forward",))  # V(s), V(s')
    return products


def env_seconds_per_update(config, env, env_params, updates: int = 200) -> float:
    """The environment alone: one update's ``num_envs × num_steps`` steps, random actions."""
    run = jax.jit(_speed.random_action_ceiling(env, env_params, config.num_envs,
                                               config.num_steps), static_argnums=1)
    compiled = run.lower(jax.random.key(0), updates).compile()
    best = float("inf")
    for _ in range(ROUNDS):
        start = time.perf_counter()
        jax.block_until_ready(compiled(jax.random.key(1)))
        best = min(best, time.perf_counter() - start)
    return best / updates


def measured_update_seconds(config, env, env_params, updates: int = 100) -> float:
    trainer = ppo.make_train(config, env, env_params)
    state = jax.jit(trainer.init)(jax.random.key(0))
    run = jax.jit(lambda s: trainer.run(s, updates)).lower(state).compile()
    best = float("inf")
    for _ in range(ROUNDS):
        start = time.perf_counter()
        jax.block_until_ready(run(state))
        best = min(best, time.perf_counter() - start)
    return best / updates


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", default="benchmarks/results/floor.json")
    args = parser.parse_args(argv)
    output.check_destinations(files=[args.json], on_error=parser.error)
    config = ppo.PPOConfig()
    env, env_params = pgjax.envs.make("CartPole-v1")
    obs_dim = env.observation_space(env_params).shape[0]
    products = update_products(config, obs_dim, env.action_space(env_params).n)
    time_loop(jnp.matmul, jnp.ones((64, 64)), jnp.ones((64, 64)))  # warm-up, not counted
    loop_cost = time_loop(lambda x: x, jnp.zeros((config.num_envs, obs_dim)))
    for p in products:
        p["us"] = 1e6 * product_seconds(p["rows"], p["inner"], p["cols"], p["kind"], loop_cost)
    floor_ms = sum(p["us"] * p["count"] for p in products) / 1e3
    env_ms = 1e3 * env_seconds_per_update(config, env, env_params)
    update_ms = 1e3 * measured_update_seconds(config, env, env_params)
    info = machine()
    print(f"PPO update products, CartPole-v1, PPOConfig() — {info['cpu']}, {info['cores']} "
          f"cores, jax {info['jax']}")
    print(f"{'where':<26}{'layer':>6}{'product':>16}{'kind':>17}{'µs':>8}{'×':>5}{'ms':>8}")
    for p in products:
        shape = f"{p['rows']}×{p['inner']}×{p['cols']}"
        print(f"{p['where']:<26}{p['layer']:>6}{shape:>16}{p['kind']:>17}{p['us']:>8.2f}"
              f"{p['count']:>5}{p['us'] * p['count'] / 1e3:>8.3f}")
    steps = config.batch_size
    print(f"\nproducts alone: {floor_ms:.2f} ms per update = at most "
          f"{steps / floor_ms * 1e3:,.0f} env steps/s")
    print(f"the environment alone (random actions): {env_ms:.2f} ms per update")
    print(f"products + environment: {floor_ms + env_ms:.2f} ms per update = at most "
          f"{steps / (floor_ms + env_ms) * 1e3:,.0f} env steps/s")
    print(f"pgjax, measured: {update_ms:.2f} ms per update = {steps / update_ms * 1e3:,.0f} "
          f"env steps/s ({floor_ms / update_ms:.0%} of it is the products); "
          f"{update_ms / (floor_ms + env_ms):.2f}× products + environment")
    result = {"machine": info, "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "config": {"num_envs": config.num_envs, "num_steps": config.num_steps,
                         "update_epochs": config.update_epochs,
                         "num_minibatches": config.num_minibatches,
                         "hidden": list(config.hidden)},
              "products": products, "floor_ms_per_update": floor_ms,
              "floor_steps_per_s": steps / floor_ms * 1e3,
              "env_ms_per_update": env_ms, "pgjax_ms_per_update": update_ms,
              "pgjax_over_products_and_env": update_ms / (floor_ms + env_ms)}
    output.write_json(args.json, result)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
