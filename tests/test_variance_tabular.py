"""The estimator registry on tabular worlds, against exact gradients from pgjax.exact.

Unbiased estimators must agree with ∇J₁ within a few of their standard errors; the
biased ones (γᵗ omitted with γ < 1, GAE(λ < 1) with an imperfect critic, ES smoothing)
must show bias far beyond them. Fixed keys throughout.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax import variance
from pgjax.variance import tabular

Z = 5.0
UNBIASED = ["episode_return", "reward_to_go_gamma_t", "true_v_baseline", "learned_v_baseline",
            "n_step(1)", "n_step(4)", "gae(0)", "gae(0.5)", "gae(1)", "qac_true_q",
            "is_trajectory", "is_per_decision"]
# fitted on the batch they weigh: consistent, with a bias of order 1/n
BATCH_FITTED = ["mean_baseline", "optimal_baseline", "compatible_critic"]
BIASED = ["reward_to_go", "gae(0), learned V", "gae(0.5), learned V", "es"]


def _theta(problem):
    return jax.random.normal(jax.random.key(5), (problem.num_parameters,)) * 0.3


@functools.cache
def gridworld_report():
    # γ = 0.9: the γᵗ factor matters; episodes end within 64 steps but for ~1e-4 of them
    problem = tabular.tabular_problem("AliasedGridworld", max_steps=64)
    theta = _theta(problem)
    chosen = UNBIASED + BATCH_FITTED + BIASED
    return variance.compare(tabular.estimators(problem, chosen, n_steps=(1, 4),
                                               lambdas=(0.0, 0.5, 1.0)),
                            theta, num_samples=50, repeats=2000, key=jax.random.key(0),
                            reference=tabular.exact_gradient(problem, theta))


def _max_z(row):
    return float(np.max(np.abs(row["bias"][0]) / np.maximum(row["bias_se"][0], 1e-12)))


@pytest.mark.parametrize("name", UNBIASED + BATCH_FITTED)
def test_unbiased_estimators_agree_with_the_exact_gradient(name):
    row = gridworld_report()[name]
    assert _max_z(row) <= Z, name
    assert row["cosine"][0] > 0.5  # they point the right way, not just on average


@pytest.mark.parametrize("name", BIASED)
def test_biased_estimators_show_the_bias_they_should(name):
    assert _max_z(gridworld_report()[name]) > Z, name


def test_a_true_critic_lowers_variance_below_monte_carlo():
    report = gridworld_report()
    assert report["gae(0)"]["trace"][0] < 0.5 * report["reward_to_go_gamma_t"]["trace"][0]
    assert report["true_v_baseline"]["trace"][0] < report["reward_to_go_gamma_t"]["trace"][0]


def test_short_corridor_importance_sampling_from_a_uniform_behaviour_is_unbiased():
    # −1 per step: trajectory and per-decision weights differ here, unlike the gridworld
    problem = tabular.tabular_problem("ShortCorridor", max_steps=128)
    theta = jnp.array([-0.4, 0.3])
    names = ["is_trajectory", "is_per_decision", "reward_to_go", "gae(0.5)"]
    report = variance.compare(tabular.estimators(problem, names, lambdas=(0.5,)), theta,
                              num_samples=20, repeats=2000, key=jax.random.key(1),
                              reference=tabular.exact_gradient(problem, theta))
    for name in names:
        assert _max_z(report[name]) <= Z, name
    assert report["is_per_decision"]["trace"][0] < report["is_trajectory"]["trace"][0]


def test_variance_is_a_quadratic_in_a_constant_baseline_minimal_at_b_star():
    # whole-episode estimator ĝ(b) = (R(τ) − b)·Σₜ∇log π: over one set of episodes its
    # covariance trace is exactly quadratic in b, and b* = E[‖S‖²R]/E[‖S‖²] minimises it
    problem = tabular.tabular_problem("ShortCorridor", max_steps=128)
    theta = jnp.array([-0.4, 0.3])
    ep = jax.jit(lambda key: tabular.sample_episodes(problem, key, problem.policy(theta),
                                                     20_000))(jax.random.key(2))
    scores = pgjax.softmax_linear_score(theta, problem.features[ep.states], ep.actions)
    episode_scores = np.asarray(jnp.sum(scores * ep.mask[..., None], axis=0), np.float64)
    returns = np.asarray(pgjax.episode_returns(ep.rewards, ep.terminated, ep.truncated,
                                               1.0)[0], np.float64)
    grid = np.linspace(-30.0, 10.0, 81)
    traces = np.array([np.trace(np.cov(((returns - b)[:, None] * episode_scores).T))
                       for b in grid])
    second_differences = np.diff(traces, 2)
    np.testing.assert_allclose(second_differences, second_differences[0], rtol=1e-6)
    b_star = float(pgjax.optimal_baseline(jnp.asarray(episode_scores, jnp.float32),
                                          jnp.asarray(returns, jnp.float32)))
    assert abs(grid[np.argmin(traces)] - b_star) <= grid[1] - grid[0]
    assert np.min(traces) < 0.5 * traces[np.argmin(np.abs(grid))]  # b = 0 is far worse


def test_unknown_estimator_names_are_refused_with_the_choices():
    problem = tabular.tabular_problem("ShortCorridor")
    with pytest.raises(ValueError, match="choose from"):
        tabular.estimators(problem, ["reward_to_go", "gae(0.77)"])


def test_worlds_without_an_exact_mdp_are_refused():
    with pytest.raises(ValueError, match="no exact MDP"):
        tabular.tabular_problem("CartPole-v1")
