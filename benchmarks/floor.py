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
same update can go below. Last, where the rest goes: each part of the update (the
rollout, GAE, the shuffles, ∇L on a minibatch, the Adam steps) is timed alone and set
beside its products and the env, and what the parts cost together beyond their sum
apart (the loops around them, the metrics) is the measured update minus that sum.

    python benchmarks/floor.py                      # ~2 minutes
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
import optax
from estimators import machine

import pgjax
from pgjax import output
from pgjax.algos import learner, networks, ppo, rollout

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
                products.append(
                    {
                        "where": where,
                        "layer": layer,
                        "rows": rows,
                        "inner": inner,
                        "cols": cols,
                        "kind": kind,
                        "count": count,
                    }
                )

    for name, sizes in (("actor", actor), ("critic", critic)):
        add(
            f"minibatch step, {name}",
            sizes,
            minibatch,
            minibatch_steps,
            ("forward", "weight gradient", "input gradient"),
        )
    add("rollout step, actor", actor, config.num_envs, config.num_steps, ("forward",))
    add("after rollout, actor", actor, config.batch_size, 1, ("forward",))
    add("after rollout, critic", critic, config.batch_size, 2, ("forward",))  # V(s), V(s')
    return products


def env_seconds_per_update(config, env, env_params, updates: int = 200) -> float:
    """The environment alone: one update's ``num_envs × num_steps`` steps, random actions."""
    run = jax.jit(
        _speed.random_action_ceiling(env, env_params, config.num_envs, config.num_steps),
        static_argnums=1,
    )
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


def seconds_per_repeat(body, carry, repeats: int = 200) -> float:
    """Seconds per call of ``body(carry, key) -> carry`` in a compiled `repeats`-long scan."""

    def step(carry, key):
        return body(carry, key), None

    run = jax.jit(lambda c, k: jax.lax.scan(step, c, jax.random.split(k, repeats))[0])
    run = run.lower(carry, jax.random.key(0)).compile()
    best = float("inf")
    for _ in range(ROUNDS):
        start = time.perf_counter()
        jax.block_until_ready(run(carry, jax.random.key(1)))
        best = min(best, time.perf_counter() - start)
    return best / repeats


def _checksum(tree) -> jax.Array:
    """A scalar that depends on every leaf, so that nothing timed is dead code."""
    return sum(jnp.sum(jnp.asarray(leaf, jnp.float32)) for leaf in jax.tree.leaves(tree))


def update_parts(config: ppo.PPOConfig, env, env_params) -> dict[str, float]:
    """ms per update of each part of a PPO update, each timed alone on its own inputs.

    The parts are built from the same public pieces ``ppo.make_train`` composes: the
    rollout (:func:`pgjax.algos.rollout.continuing`: the policy at every step, action
    sampling, the env, the episode bookkeeping and the batched passes after it), GAE, the
    epochs' shuffles (:func:`pgjax.algos.learner.permutation` and the minibatch gathers),
    ∇L of ``ppo.loss`` on one minibatch, and one Adam step with global-norm clipping; the
    last two are counted once per minibatch step.
    """
    model = networks.for_env(env, env_params, config)
    tx = config.optimizer(config.num_updates * config.update_epochs * config.num_minibatches)
    sampler = rollout.continuing(env, env_params, model.apply, config.num_envs, config.num_steps)
    obs_shape = env.observation_space(env_params).shape
    params = model.init(jax.random.key(0), jnp.zeros((1,) + obs_shape))
    env_state = sampler.reset(jax.random.key(1))
    _, batch, _ = jax.jit(sampler.collect)(params, env_state, jax.random.key(2))
    tr = batch.transitions
    data = jax.tree.map(
        lambda x: x.reshape((config.batch_size,) + x.shape[2:]), ppo.minibatch_data(config, tr)
    )
    rows = config.batch_size // config.num_minibatches
    minibatch = jax.tree.map(lambda x: x[:rows], data)
    steps = config.update_epochs * config.num_minibatches
    grad_fn = jax.value_and_grad(lambda p, b: ppo.loss(model, config, p, b), has_aux=True)
    grads = grad_fn(params, minibatch)[1]

    def collect(carry, key):
        state, total = carry
        state, batch, stats = sampler.collect(params, state, key)
        return state, total + _checksum((batch, stats))

    def targets(total, key):
        noise = jax.random.uniform(key) * 1e-9  # a new input each repeat: not hoisted
        return total + jnp.sum(
            pgjax.gae(
                tr.reward,
                tr.value + noise,
                tr.next_value,
                terminated=tr.terminated,
                truncated=tr.truncated,
                gamma=config.gamma,
                lambda_=config.gae_lambda,
            )
        )

    def shuffles(total, key):
        for epoch_key in jax.random.split(key, config.update_epochs):
            order = learner.permutation(epoch_key, config.batch_size)
            total = total + _checksum(
                jax.tree.map(
                    lambda x, order=order: x[order].reshape(
                        (config.num_minibatches, -1) + x.shape[1:]
                    ),
                    data,
                )
            )
        return total

    def loss_gradient(p, key):
        (_, _), g = grad_fn(p, minibatch)
        return jax.tree.map(lambda w, d: w - 1e-9 * d, p, g)

    def adam(carry, key):
        p, opt_state = carry
        updates, opt_state = tx.update(grads, opt_state, p)
        return optax.apply_updates(p, updates), opt_state

    ms = lambda seconds, count=1: 1e3 * seconds * count  # noqa: E731
    return {
        "rollout": ms(seconds_per_repeat(collect, (env_state, jnp.float32(0)))),
        "GAE": ms(seconds_per_repeat(targets, jnp.float32(0))),
        "shuffles": ms(seconds_per_repeat(shuffles, jnp.float32(0))),
        "loss and gradient": ms(seconds_per_repeat(loss_gradient, params), steps),
        "Adam": ms(seconds_per_repeat(adam, (params, tx.init(params))), steps),
    }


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
    print(
        f"PPO update products, CartPole-v1, PPOConfig() — {info['cpu']}, {info['cores']} "
        f"cores, jax {info['jax']}"
    )
    print(f"{'where':<26}{'layer':>6}{'product':>16}{'kind':>17}{'µs':>8}{'×':>5}{'ms':>8}")
    for p in products:
        shape = f"{p['rows']}×{p['inner']}×{p['cols']}"
        print(
            f"{p['where']:<26}{p['layer']:>6}{shape:>16}{p['kind']:>17}{p['us']:>8.2f}"
            f"{p['count']:>5}{p['us'] * p['count'] / 1e3:>8.3f}"
        )
    steps = config.batch_size
    print(
        f"\nproducts alone: {floor_ms:.2f} ms per update = at most "
        f"{steps / floor_ms * 1e3:,.0f} env steps/s"
    )
    print(f"the environment alone (random actions): {env_ms:.2f} ms per update")
    print(
        f"products + environment: {floor_ms + env_ms:.2f} ms per update = at most "
        f"{steps / (floor_ms + env_ms) * 1e3:,.0f} env steps/s"
    )
    print(
        f"pgjax, measured: {update_ms:.2f} ms per update = {steps / update_ms * 1e3:,.0f} "
        f"env steps/s ({floor_ms / update_ms:.0%} of it is the products); "
        f"{update_ms / (floor_ms + env_ms):.2f}× products + environment"
    )
    parts = update_parts(config, env, env_params)
    products_of = {
        "rollout": sum(
            p["us"] * p["count"] for p in products if not p["where"].startswith("minibatch")
        )
        / 1e3,
        "loss and gradient": sum(
            p["us"] * p["count"] for p in products if p["where"].startswith("minibatch")
        )
        / 1e3,
    }
    print("\nwhere an update's time goes, each part timed alone (ms per update)")
    print(f"{'part':<22}{'measured':>10}{'products':>10}{'env':>8}{'the rest':>10}")
    breakdown = []
    for name, part_ms in parts.items():
        row = {
            "part": name,
            "ms": part_ms,
            "products_ms": products_of.get(name, 0.0),
            "env_ms": env_ms if name == "rollout" else 0.0,
        }
        row["rest_ms"] = part_ms - row["products_ms"] - row["env_ms"]
        breakdown.append(row)
    glue = update_ms - sum(parts.values())
    breakdown.append(
        {
            "part": "together, not apart",
            "ms": glue,
            "products_ms": 0.0,
            "env_ms": 0.0,
            "rest_ms": glue,
        }
    )
    for row in breakdown:
        print(
            f"{row['part']:<22}{row['ms']:>10.3f}{row['products_ms']:>10.3f}"
            f"{row['env_ms']:>8.3f}{row['rest_ms']:>10.3f}"
        )
    print(
        f"{'the update':<22}{update_ms:>10.3f}{floor_ms:>10.3f}{env_ms:>8.3f}"
        f"{update_ms - floor_ms - env_ms:>10.3f}"
    )
    result = {
        "machine": info,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "config": {
            "num_envs": config.num_envs,
            "num_steps": config.num_steps,
            "update_epochs": config.update_epochs,
            "num_minibatches": config.num_minibatches,
            "hidden": list(config.hidden),
        },
        "products": products,
        "floor_ms_per_update": floor_ms,
        "floor_steps_per_s": steps / floor_ms * 1e3,
        "env_ms_per_update": env_ms,
        "pgjax_ms_per_update": update_ms,
        "pgjax_over_products_and_env": update_ms / (floor_ms + env_ms),
        "breakdown": breakdown,
    }
    output.write_json(args.json, result)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
