"""One-step MDPs: J(θ) = Σ d(s) Σ π R and its likelihood-ratio gradient (Silver, UCL RL
course (2015), lecture 7 "Policy Gradient", "One-Step MDPs")."""

import jax
import jax.numpy as jnp
import numpy as np

from pgjax import exact
from tests.worlds import WORLDS

WORLD = WORLDS["OneStepMDP"]


def test_every_episode_is_one_step_and_terminates():
    env, params = WORLD.env, WORLD.params
    obs, state = env.reset(jax.random.key(0), params)
    context = int(state.context)
    np.testing.assert_array_equal(obs, np.eye(3)[context])
    obs, state, _, terminated, truncated, info = env.step(jax.random.key(1), state, 1, params)
    assert bool(terminated) and not bool(truncated)
    np.testing.assert_array_equal(info["final_observation"], np.zeros(3))
    assert int(state.time) == 0 and obs.sum() == 1.0  # the next episode's context


def test_exact_objective_and_gradient_are_the_one_step_formulas():
    mdp = WORLD.env.tabular(WORLD.params)
    d = np.asarray(WORLD.params.context_probs)
    rewards = np.asarray(WORLD.params.mean_rewards)
    features = exact.observation_action_features(mdp)
    theta = jnp.asarray(np.random.default_rng(0).normal(size=features.shape[-1]), jnp.float32)
    full_policy = exact.softmax_policy(features)(theta)
    policy = np.asarray(full_policy)[:3]  # the contexts; the terminal row never acts
    np.testing.assert_allclose(
        exact.start_value(mdp, full_policy), np.sum(d[:, None] * policy * rewards), rtol=1e-5
    )
    # ∇J = Σ_s d(s) Σ_a π(a|s) ∇log π(a|s) R(s, a), with the softmax score φ − E_π[φ].
    phi = np.asarray(features)[:3]
    score = phi - np.einsum("sa,sak->sk", policy, phi)[:, None, :]
    expected = np.einsum("s,sa,sak,sa->k", d, policy, score, rewards)
    policy_fn = exact.softmax_policy(features)
    np.testing.assert_allclose(exact.theorem_gradient(mdp, policy_fn, theta), expected, atol=1e-5)
    np.testing.assert_allclose(exact.autodiff_gradient(mdp, policy_fn, theta), expected, atol=1e-5)


@jax.jit
def _noisy_rewards(keys, params):
    """The rewards of action 1 taken in context 2, one step per key."""
    state = jax.vmap(lambda _: WORLD.state_at(2))(keys)
    return jax.vmap(WORLD.env.step_env, in_axes=(0, 0, None, None))(keys, state, 1, params)[2]


def test_reward_noise_has_the_given_standard_deviation():
    params = WORLD.params
    keys = jax.random.split(jax.random.key(2), 20_000)
    # one compiled program for the 20 000 steps (eagerly, the vmap compiled each op)
    rewards = np.asarray(_noisy_rewards(keys, params), np.float64)
    # The sample standard deviation of n Gaussians has standard error ≈ σ / √(2n).
    assert abs(rewards.std() - 0.5) <= 4.5 * 0.5 / np.sqrt(2 * rewards.size)
