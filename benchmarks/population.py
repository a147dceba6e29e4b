"""Population evaluation throughput: linear policies on CartPole-v1 beside the env ceiling.

For each population size, ``pgjax.algos.population.make_evaluate`` runs one episode per
member to the time limit (500 steps, masked after the end) with a linear policy whose
parameters are random per member, and the random-action ceiling steps the same number
of environments for the same number of steps with actions drawn uniformly — the speed
of the environment alone under the same vmap and scan. Both are compiled first, then
timed in alternating rounds; env steps/s counts every simulated step (members × steps),
and the ratio is training evaluation / ceiling.

    python benchmarks/population.py            # 1024 and 4096 members, ~1 minute
    python benchmarks/population.py --quick    # 256 members, one round
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
from estimators import machine  # benchmarks/ is on sys.path

import pgjax
from pgjax import output
from pgjax.algos import networks, population

ENV = "CartPole-v1"


def random_action_ceiling(env, env_params, members: int, num_steps: int):
    num_actions = env.action_space(env_params).n

    def run(key):
        reset_key, key = jax.random.split(key)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(reset_key, members), env_params
        )

        def step(carry, key):
            state, total = carry
            action_key, env_key = jax.random.split(key)
            actions = jax.random.randint(action_key, (members,), 0, num_actions)
            _, state, reward, *_ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(env_key, members), state, actions, env_params
            )
            return (state, total + jnp.sum(reward)), None

        (_, total), _ = jax.lax.scan(
            step, (state, jnp.float32(0)), jax.random.split(key, num_steps)
        )
        return total

    return run


def time_alternating(functions: dict, rounds: int) -> dict:
    times = {name: [] for name in functions}
    for _ in range(rounds):
        for name, (fn, args) in functions.items():
            start = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def measure(members: int, rounds: int) -> dict:
    env, env_params = pgjax.envs.make(ENV)
    policy = networks.policy_for_env(env, env_params, "linear")
    params = policy.init(jax.random.key(0), jnp.zeros(env.observation_space(env_params).shape))
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    returns = population.make_evaluate(env, env_params, policy, unravel)

    def evaluate(keys, points):
        return returns(keys, points).mean

    points = jax.random.normal(jax.random.key(1), (members, flat.size))
    num_steps = int(env_params.max_steps_in_episode)
    ceiling = random_action_ceiling(env, env_params, members, num_steps)
    key = jax.random.key(2)
    keys = jax.random.split(key, members)
    compiled = {
        "evaluate": (jax.jit(evaluate).lower(keys, points).compile(), (keys, points)),
        "ceiling": (jax.jit(ceiling).lower(key).compile(), (key,)),
    }
    seconds = time_alternating(compiled, rounds)
    steps = members * num_steps
    return {
        "members": members,
        "steps": steps,
        "seconds": seconds,
        "evaluate_steps_per_s": steps / seconds["evaluate"],
        "ceiling_steps_per_s": steps / seconds["ceiling"],
        "fraction_of_ceiling": seconds["ceiling"] / seconds["evaluate"],
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--json", default="benchmarks/results/population.json")
    args = parser.parse_args(argv)
    output.check_destinations(files=[args.json], on_error=parser.error)
    sizes, rounds = ((256,), 1) if args.quick else ((1024, 4096), 5)
    info = machine()
    print(
        f"Population evaluation on {ENV}, linear policy, one 500-step episode per member — "
        f"{info['cpu']}, {info['cores']} cores, jax {info['jax']}"
    )
    rows = [measure(m, rounds) for m in sizes]
    print(f"{'members':>8}{'evaluate steps/s':>18}{'env ceiling steps/s':>21}{'ratio':>8}")
    for r in rows:
        print(
            f"{r['members']:>8}{r['evaluate_steps_per_s']:>18,.0f}"
            f"{r['ceiling_steps_per_s']:>21,.0f}{r['fraction_of_ceiling']:>8.0%}"
        )
    output.write_json(args.json, {"machine": info, "env": ENV, "rounds": rounds, "rows": rows})
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
