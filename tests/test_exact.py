"""pgjax.exact against plain-numpy evaluation, Monte Carlo in the environments, finite
differences, and its own identities (two independent gradients must agree)."""

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax import exact
from tests import sequential, worlds
from tests.worlds import WORLDS

NUM_STATES, NUM_ACTIONS, NUM_FEATURES = 6, 3, 4
# kind ↦ (number of terminal states, discount)
KINDS = {"episodic": (2, 1.0), "discounted_episodic": (2, 0.95), "continuing": (0, 0.9)}
SE_BOUND = 4.5


def random_mdp(kind: str, seed: int = 0):
    """A dense random MDP (float64 under x64): with terminal states every state reaches
    one with probability ≥ 0.2 per step, so that every policy terminates."""
    num_terminal, discount = KINDS[kind]
    rng = np.random.default_rng(seed)
    transitions = rng.dirichlet(np.ones(NUM_STATES), size=(NUM_STATES, NUM_ACTIONS))
    terminal = np.arange(NUM_STATES) >= NUM_STATES - num_terminal
    if num_terminal:
        into_terminal = rng.dirichlet(np.ones(num_terminal), size=(NUM_STATES, NUM_ACTIONS))
        transitions = np.where(terminal, 0.0, 0.8 * transitions)
        transitions[..., terminal] += 0.2 * into_terminal
        transitions /= transitions.sum(-1, keepdims=True)
    start = np.where(terminal, 0.0, rng.uniform(0.1, 1.0, NUM_STATES))
    mdp = exact.TabularMDP(
        transitions=jnp.asarray(transitions),
        rewards=jnp.asarray(rng.normal(size=(NUM_STATES, NUM_ACTIONS))),
        start=jnp.asarray(start / start.sum()),
        terminal=jnp.asarray(terminal),
        discount=jnp.asarray(discount),
        observations=jnp.asarray(rng.normal(size=(NUM_STATES, 2))),
    )
    features = jnp.asarray(rng.normal(size=(NUM_STATES, NUM_ACTIONS, NUM_FEATURES)))
    theta = jnp.asarray(rng.normal(size=NUM_FEATURES))
    return mdp, features, theta


def numpy_restarting_chain(mdp, policy) -> np.ndarray:
    """P̄_π written out: a step into a terminal state continues from s ~ μ."""
    p = np.einsum("sa,sat->st", np.asarray(policy), np.asarray(mdp.transitions))
    terminal = np.asarray(mdp.terminal)
    chain = p[:, ~terminal].copy()
    restart = p[:, terminal].sum(-1, keepdims=True) * np.asarray(mdp.start)[None, ~terminal]
    full = np.zeros_like(p)
    full[:, ~terminal] = chain + restart
    return full


@functools.partial(jax.jit, static_argnames="objective")
def both_gradients(mdp, features, theta, objective):
    policy_fn = exact.softmax_policy(features)
    return (
        exact.autodiff_gradient(mdp, policy_fn, theta, objective),
        exact.theorem_gradient(mdp, policy_fn, theta, objective),
    )


@functools.partial(jax.jit, static_argnames="objective")
def objective_of_theta(mdp, features, theta, objective):
    return exact.objective(mdp, exact.softmax_policy(features)(theta), objective)


@pytest.mark.parametrize("objective", exact.OBJECTIVES)
@pytest.mark.parametrize("kind", KINDS)
def test_autodiff_and_theorem_gradients_agree(kind, objective):
    with jax.enable_x64(True):
        mdp, features, theta = random_mdp(kind, seed=1)
        autodiff, theorem = both_gradients(mdp, features, theta, objective)
        assert autodiff.dtype == jnp.float64
        np.testing.assert_allclose(theorem, autodiff, rtol=1e-5, atol=1e-5)
        assert np.linalg.norm(autodiff) > 1e-3  # not trivially zero


@pytest.mark.parametrize("objective", exact.OBJECTIVES)
@pytest.mark.parametrize("kind", KINDS)
def test_finite_differences_of_the_objective_match_the_gradient(kind, objective):
    with jax.enable_x64(True):
        mdp, features, theta = random_mdp(kind, seed=2)
        gradient, _ = both_gradients(mdp, features, theta, objective)
        step = 1e-5
        unit = np.eye(NUM_FEATURES)
        differences = [
            (
                objective_of_theta(mdp, features, theta + step * u, objective)
                - objective_of_theta(mdp, features, theta - step * u, objective)
            )
            / (2 * step)
            for u in unit
        ]
        np.testing.assert_allclose(differences, gradient, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("kind", KINDS)
def test_stationary_distribution_is_a_fixed_point_of_the_stepped_chain(kind):
    with jax.enable_x64(True):
        mdp, features, theta = random_mdp(kind, seed=3)
        policy = exact.softmax_policy(features)(theta)
        d = np.asarray(exact.stationary_distribution(mdp, policy))
        np.testing.assert_allclose(d @ numpy_restarting_chain(mdp, policy), d, atol=1e-12)
        np.testing.assert_allclose(d.sum(), 1.0, atol=1e-12)
        assert np.all(d > -1e-12)
        np.testing.assert_allclose(d[np.asarray(mdp.terminal)], 0.0, atol=1e-12)


def _iterative_policy_evaluation(mdp, policy, sweeps=5000):
    """Sutton & Barto §4.1 in plain numpy: V ← D(r_π + γ P_π V), Q from V."""
    transitions = np.asarray(mdp.transitions)
    rewards = np.asarray(mdp.rewards)
    policy = np.asarray(policy)
    live = ~np.asarray(mdp.terminal)
    gamma = float(mdp.discount)
    values = np.zeros(NUM_STATES)
    for _ in range(sweeps):
        q = rewards + gamma * transitions @ values
        new = np.where(live, (policy * q).sum(-1), 0.0)
        if np.max(np.abs(new - values)) < 1e-13:
            break
        values = new
    return values, np.where(live[:, None], rewards + gamma * transitions @ values, 0.0)


@pytest.mark.parametrize("kind", KINDS)
def test_linear_solve_equals_iterative_policy_evaluation(kind):
    with jax.enable_x64(True):
        mdp, features, theta = random_mdp(kind, seed=4)
        policy = exact.softmax_policy(features)(theta)
        values, q = _iterative_policy_evaluation(mdp, policy)
        np.testing.assert_allclose(exact.state_values(mdp, policy), values, atol=1e-10)
        np.testing.assert_allclose(exact.action_values(mdp, policy), q, atol=1e-10)
        advantages = exact.advantages(mdp, policy)
        np.testing.assert_allclose(advantages, q - values[:, None], atol=1e-10)
        np.testing.assert_allclose((np.asarray(policy) * advantages).sum(-1), 0.0, atol=1e-10)


@pytest.mark.parametrize("kind", KINDS)
def test_discounted_visitation_identities(kind):
    with jax.enable_x64(True):
        mdp, features, theta = random_mdp(kind, seed=5)
        policy = np.asarray(exact.softmax_policy(features)(theta))
        visits = np.asarray(exact.discounted_visitation(mdp, policy))
        # Σₜ γᵗ Pr(sₜ = s, still running), summed term by term.
        live = ~np.asarray(mdp.terminal)
        chain = np.einsum("sa,sat->st", policy, np.asarray(mdp.transitions))
        occupancy = np.where(live, np.asarray(mdp.start), 0.0)
        series = np.zeros(NUM_STATES)
        for t in range(2000):
            series += float(mdp.discount) ** t * occupancy
            occupancy = np.where(live, occupancy @ chain, 0.0)
        np.testing.assert_allclose(visits, series, atol=1e-10)
        policy_rewards = (policy * np.asarray(mdp.rewards)).sum(-1)
        np.testing.assert_allclose(visits @ policy_rewards, exact.start_value(mdp, policy))
        normalized = exact.discounted_visitation(mdp, policy, normalize=True)
        np.testing.assert_allclose(normalized, visits / visits.sum())


def test_average_reward_of_an_episodic_mdp_is_reward_per_step_of_its_episodes():
    """Renewal–reward: with γ = 1, J_avR = E[episode return] / E[episode length]."""
    with jax.enable_x64(True):
        mdp, features, theta = random_mdp("episodic", seed=6)
        policy = exact.softmax_policy(features)(theta)
        length = exact.discounted_visitation(mdp, policy).sum()
        np.testing.assert_allclose(
            exact.average_reward(mdp, policy), exact.start_value(mdp, policy) / length
        )


def test_average_value_of_a_continuing_mdp_is_average_reward_over_one_minus_gamma():
    with jax.enable_x64(True):
        mdp, features, theta = random_mdp("continuing", seed=7)
        policy = exact.softmax_policy(features)(theta)
        np.testing.assert_allclose(
            exact.average_value(mdp, policy), exact.average_reward(mdp, policy) / (1 - 0.9)
        )


@pytest.mark.parametrize("kind", ["episodic", "continuing"])
def test_differential_values_solve_the_poisson_equation(kind):
    with jax.enable_x64(True):
        mdp, features, theta = random_mdp(kind, seed=8)
        policy = np.asarray(exact.softmax_policy(features)(theta))
        q = np.asarray(exact.differential_action_values(mdp, policy))
        d = np.asarray(exact.stationary_distribution(mdp, policy))
        rate = float(exact.average_reward(mdp, policy))
        h = (policy * q).sum(-1)
        policy_rewards = (policy * np.asarray(mdp.rewards)).sum(-1)
        chain = numpy_restarting_chain(mdp, policy)
        np.testing.assert_allclose(h, policy_rewards - rate + chain @ h, atol=1e-10)
        np.testing.assert_allclose(d @ h, 0.0, atol=1e-10)


# vmapped, the two gradients' solves are independent batched LU kernels: in a process
# where they cannot deadlock XLA:CPU's scheduler (tests/sequential.py)
BOTH_GRADIENTS_VMAPPED = """
import jax, jax.numpy as jnp, numpy as np
from tests.test_exact import NUM_FEATURES, both_gradients, random_mdp
mdp, features, _ = random_mdp("discounted_episodic", seed=9)
thetas = jnp.asarray(np.random.default_rng(0).normal(size=(5, NUM_FEATURES)), jnp.float32)
autodiff, theorem = jax.jit(
    jax.vmap(lambda t: both_gradients(mdp, features, t, "start_value")))(thetas)
result = {"autodiff": autodiff, "theorem": theorem}
"""


def test_exact_functions_jit_and_vmap_in_float32():
    mdp, features, _ = random_mdp("discounted_episodic", seed=9)  # float32 without x64
    assert mdp.transitions.dtype == features.dtype == jnp.float32
    thetas = jnp.asarray(np.random.default_rng(0).normal(size=(5, NUM_FEATURES)), jnp.float32)
    vmapped = sequential.run(BOTH_GRADIENTS_VMAPPED)
    batched = (vmapped["autodiff"], vmapped["theorem"])
    assert batched[0].dtype == batched[1].dtype == np.float32
    for i, theta in enumerate(thetas):
        autodiff, theorem = both_gradients(mdp, features, theta, "start_value")
        assert autodiff.dtype == theorem.dtype == jnp.float32
        np.testing.assert_allclose(theorem, autodiff, rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(batched[0][i], autodiff, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(batched[1][i], theorem, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------- Monte Carlo in the worlds

# name ↦ (parameter overrides for the rollout, policy parameters θ or None for random)
MC_CASES = {
    "ShortCorridor": ({}, np.array([0.0, 0.4])),  # π(right) = σ(0.4) ≈ 0.6
    "AliasedGridworld": ({"max_steps_in_episode": 10_000}, None),
    "RockPaperScissors": ({"discount": 0.9, "max_steps_in_episode": 10_000}, None),
    "OneStepMDP": ({}, None),
}


def _mc_world(name):
    overrides, theta = MC_CASES[name]
    world = WORLDS[name]
    params = world.params.replace(**overrides)
    mdp = world.env.tabular(params)
    features = exact.observation_action_features(mdp)
    if theta is None:
        theta = np.random.default_rng(10).normal(size=features.shape[-1])
    policy = exact.softmax_policy(features)(jnp.asarray(theta, jnp.float32))
    return world, params, mdp, policy


@pytest.mark.parametrize("name", list(MC_CASES))
def test_state_values_match_monte_carlo_returns(name):
    world, params, mdp, policy = _mc_world(name)
    records = worlds.rollout(world, jax.random.key(11), policy, params)
    episodes = worlds.first_episodes(records, float(mdp.discount))
    if float(mdp.discount) == 1.0:
        assert episodes["finished"].all()
    values = np.asarray(exact.state_values(mdp, policy))
    for start in np.unique(episodes["start"]):
        returns = episodes["returns"][episodes["start"] == start]
        se = returns.std() / np.sqrt(returns.size)
        assert abs(returns.mean() - values[start]) <= SE_BOUND * se + 1e-4, start
    returns = episodes["returns"]
    se = returns.std() / np.sqrt(returns.size)
    assert abs(returns.mean() - float(exact.start_value(mdp, policy))) <= SE_BOUND * se + 1e-4


@pytest.mark.parametrize("name", list(MC_CASES))
def test_average_reward_matches_the_auto_reset_stream(name):
    """J_avR is the reward per step of gymnax's stream of episodes (after a burn-in)."""
    world, params, mdp, policy = _mc_world(name)
    records = worlds.rollout(world, jax.random.key(12), policy, params)
    per_env = records["reward"][worlds.NUM_STEPS // 2 :].mean(axis=0, dtype=np.float64)
    se = per_env.std() / np.sqrt(per_env.size)
    assert abs(per_env.mean() - float(exact.average_reward(mdp, policy))) <= SE_BOUND * se + 1e-5


# ----------------------------------------------------------------------------- errors


def test_bad_inputs_fail_at_trace_time_naming_the_argument():
    mdp, features, theta = random_mdp("continuing")
    policy = exact.softmax_policy(features)(theta)
    with pytest.raises(ValueError, match="mdp.transitions"):
        exact.state_values(mdp._replace(transitions=mdp.transitions[:, :, :-1]), policy)
    with pytest.raises(ValueError, match="mdp.rewards"):
        exact.state_values(mdp._replace(rewards=mdp.rewards[:, :-1]), policy)
    with pytest.raises(TypeError, match="mdp.rewards"):
        exact.state_values(mdp._replace(rewards=jnp.ones((6, 3), jnp.int32)), policy)
    with pytest.raises(ValueError, match="policy"):
        exact.state_values(mdp, policy[:, :-1])
    with pytest.raises(ValueError, match="mdp.discount"):
        exact.state_values(mdp._replace(discount=jnp.asarray(1.5)), policy)
    with pytest.raises(ValueError, match="mdp.observations"):
        exact.state_values(mdp._replace(observations=mdp.observations[:-1]), policy)
    with pytest.raises(ValueError, match="objective"):
        exact.theorem_gradient(mdp, exact.softmax_policy(features), theta, "J_1")
    with pytest.raises(ValueError, match="theta"):
        exact.softmax_policy(features)(theta[:-1])
    with pytest.raises(ValueError, match="features"):
        exact.softmax_policy(features[0])


# (function, argument, call on (mdp, features, theta, policy)): one bad argument each.
BAD_CALLS = [
    ("state_values", "policy", lambda m, f, t, p: exact.state_values(m, p[:, :-1])),
    ("action_values", "policy", lambda m, f, t, p: exact.action_values(m, p.astype(jnp.int32))),
    ("start_value", "policy", lambda m, f, t, p: exact.start_value(m, p.at[0].multiply(2.0))),
    ("advantages", "policy", lambda m, f, t, p: exact.advantages(m, -p)),
    ("objective", "policy", lambda m, f, t, p: exact.objective(m, None)),
    ("objective", "name", lambda m, f, t, p: exact.objective(m, p, "J_1")),
    (
        "average_reward",
        "mdp",
        lambda m, f, t, p: exact.average_reward((m.transitions, m.rewards), p),
    ),
    (
        "stationary_distribution",
        "mdp.start",
        lambda m, f, t, p: exact.stationary_distribution(m._replace(start=m.start[:-1]), p),
    ),
    (
        "discounted_visitation",
        "mdp.terminal",
        lambda m, f, t, p: exact.discounted_visitation(m._replace(terminal=m.terminal[:-1]), p),
    ),
    (
        "differential_action_values",
        "mdp.transitions",
        lambda m, f, t, p: exact.differential_action_values(
            m._replace(transitions=m.transitions.astype(jnp.int32)), p
        ),
    ),
    (
        "average_value",
        "mdp.discount",
        lambda m, f, t, p: exact.average_value(m._replace(discount=jnp.asarray(-0.1)), p),
    ),
    ("softmax_policy", "theta", lambda m, f, t, p: exact.softmax_policy(f)(t[:-1])),
    (
        "softmax_policy",
        "theta",
        lambda m, f, t, p: exact.softmax_policy(f)(jnp.zeros(t.shape, jnp.int32)),
    ),
    ("softmax_policy", "features", lambda m, f, t, p: exact.softmax_policy(f.astype(jnp.int32))),
    (
        "softmax_policy",
        "theta",
        lambda m, f, t, p: exact.theorem_gradient(m, exact.softmax_policy(f), t[:-1]),
    ),
    (
        "theorem_gradient",
        "policy_fn(theta)",
        lambda m, f, t, p: exact.theorem_gradient(m, lambda th: p[:, :-1], t),
    ),
    (
        "autodiff_gradient",
        "policy_fn(theta)",
        lambda m, f, t, p: exact.autodiff_gradient(m, lambda th: p[:-1], t),
    ),
    ("autodiff_gradient", "policy_fn", lambda m, f, t, p: exact.autodiff_gradient(m, p, t)),
    (
        "theorem_gradient",
        "objective",
        lambda m, f, t, p: exact.theorem_gradient(m, exact.softmax_policy(f), t, "J_1"),
    ),
    (
        "observation_action_features",
        "mdp.observations",
        lambda m, f, t, p: exact.observation_action_features(
            m._replace(observations=m.observations[:-1])
        ),
    ),
]


@pytest.mark.parametrize(
    "function, argument, call", BAD_CALLS, ids=[f"{f}-{a}" for f, a, _ in BAD_CALLS]
)
def test_bad_inputs_raise_input_error_naming_function_and_argument(function, argument, call):
    mdp, features, theta = random_mdp("episodic")
    policy = exact.softmax_policy(features)(theta)
    expected = re.escape(f"pgjax.exact.{function}: `{argument}`")
    with pytest.raises(pgjax.InputError, match=expected) as caught:
        call(mdp, features, theta, policy)
    assert caught.value.function == f"pgjax.exact.{function}"
    assert caught.value.argument == argument
    assert "\n" not in str(caught.value)  # one line


def test_policy_rows_must_be_distributions_where_concrete():
    mdp, features, theta = random_mdp("episodic")
    policy = np.asarray(exact.softmax_policy(features)(theta))
    halved = policy * np.where(np.arange(NUM_STATES) == 1, 0.5, 1.0)[:, None]
    with pytest.raises(pgjax.InputError, match=r"state_values: `policy` .*sum to 1.* row 1"):
        exact.state_values(mdp, halved)
    # Terminal rows are never used: zeros there are fine.
    on_live = np.where(np.asarray(mdp.terminal)[:, None], 0.0, policy)
    np.testing.assert_allclose(exact.state_values(mdp, on_live), exact.state_values(mdp, policy))
    # Traced policies (under jit or vmap) are unknown at trace time and pass unchecked.
    jax.jit(exact.state_values)(mdp, jnp.asarray(policy) * 2.0)


def test_input_errors_are_value_and_type_errors_and_raised_under_jit():
    mdp, features, theta = random_mdp("continuing")
    policy = exact.softmax_policy(features)(theta)
    with pytest.raises(ValueError, match=r"pgjax\.exact\.state_values: `policy`"):
        jax.jit(exact.state_values)(mdp, policy[:, :-1])
    with pytest.raises(TypeError, match=r"pgjax\.exact\.state_values: `mdp\.rewards`"):
        jax.jit(exact.state_values)(mdp._replace(rewards=mdp.rewards.astype(jnp.int32)), policy)
