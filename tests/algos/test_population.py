"""Population evaluation: against a plain loop over each member's episodes, keys per member."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import pgjax
from pgjax.algos import networks, population


def _cartpole_problem(num_episodes=2, max_steps=40):
    env, params = pgjax.envs.make("CartPole-v1")
    policy = networks.policy_for_env(env, params, "linear")
    _, unravel = ravel_pytree(policy.init(jax.random.key(0), jnp.zeros(4)))
    evaluate = population.make_evaluate(
        env, params, policy, unravel, num_episodes=num_episodes, max_steps=max_steps
    )
    return env, params, policy, unravel, evaluate


def _loop_return(env, params, policy, unravel, point, key, num_episodes, max_steps):
    """The same episodes one step at a time in Python: the key derivation the evaluation
    documents, greedy actions, rewards summed until the episode ends."""
    totals, lengths = [], 0
    for episode_key in jax.random.split(key, num_episodes):
        obs, state = env.reset(episode_key, params)
        total = 0.0
        for t in range(max_steps):
            lengths += 1
            logits = policy.apply(unravel(point), obs).logits
            action = int(np.argmax(np.asarray(logits)))
            obs, state, reward, terminated, truncated, _ = env.step(
                jax.random.fold_in(episode_key, t + 1), state, action, params
            )
            total += float(reward)
            if terminated or truncated:
                break
        totals.append(total)
    return np.mean(totals), lengths


def test_population_returns_equal_a_plain_loop_over_each_members_episodes():
    env, params, policy, unravel, evaluate = _cartpole_problem()
    balancing = np.zeros((5, 2), np.float32)
    balancing[2:4, 1] = 1.0  # push right when the pole leans or turns right
    points = jnp.stack(
        [
            jnp.asarray(balancing.reshape(-1)),
            jnp.zeros(10),
            jax.random.normal(jax.random.key(1), (10,)),
        ]
    )
    keys = jax.random.split(jax.random.key(2), 3)
    returns, transitions = jax.jit(evaluate)(keys, points)
    expected, lengths = zip(
        *[_loop_return(env, params, policy, unravel, points[i], keys[i], 2, 40) for i in range(3)],
        strict=True,
    )
    np.testing.assert_allclose(returns, expected)
    np.testing.assert_array_equal(transitions, lengths)  # the steps inside the episodes
    assert len(set(expected)) > 1 and len(set(lengths)) > 1  # the members really differ


def test_a_member_depends_on_its_own_key_only():
    *_, evaluate = _cartpole_problem()
    points = jax.random.normal(jax.random.key(1), (4, 10))
    keys = jax.random.split(jax.random.key(2), 4)
    same = jnp.stack([keys[0], keys[0], keys[2], keys[3]])
    returns = np.asarray(jax.jit(evaluate)(keys, points).mean)
    again = np.asarray(
        jax.jit(evaluate)(same, jnp.stack([points[0], points[0], points[2], points[3]])).mean
    )
    np.testing.assert_allclose(again, [returns[0], returns[0], returns[2], returns[3]])
