"""pgjax.exact.traces against brute-force enumeration and its own fixed points, and the
sampled off-policy corrections (pgjax.vtrace_advantages, pgjax.retrace) against it.

One tiny MDP (4 states, one of them terminal, 3 actions, γ = 0.9), one target π and one
behaviour μ whose ratios π/μ range over [1/3, 3], so that every clip below binds for some
actions and not for others. The settings of each check run as one vmapped (or lax.mapped)
program: the suite is over its time budget (this file: about 10 CPU seconds beyond
the imports, 2026-12-24, 2-core AMD EPYC).

- Deterministic truths: the fixed points (V^{π_ρ̄}, Q^π), ρ̄ ≥ max π/μ giving V^π, long
  horizons converging to the linear solve, the on-policy gradient equal to the policy
  gradient theorem's, and a plain-numpy enumeration of every action/state sequence of
  1 to 3 steps, on which the estimators' recursions (written out in numpy from the
  docstrings of pgjax.vtrace_advantages / pgjax.retrace) are averaged exactly.
- Sampled against exact: trajectories from μ started at every (state, action) pair, the
  estimators' values at t = 0 averaged over NUM_SAMPLES draws per pair, within K_SE
  standard errors of the exact expectation; with a time limit inside the window, the
  cut passed as `truncated` (with the true next value) matches the exact expectation,
  the cut passed as `terminated` matches ``cut_as_termination=True`` and is far (> 5 SE)
  from the correct one.
"""

from __future__ import annotations

import ast
import functools
import pathlib
import statistics

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax import exact

NUM_STATES, NUM_ACTIONS, TERMINAL, GAMMA = 4, 3, 3, 0.9
LIVE = np.arange(NUM_STATES) != TERMINAL
# π/μ: [0.4, 1, 2.5], [3, 0.6, 1/3], [1/3, 1, 1.4] (the terminal row is never used)
BEHAVIOR = np.array([[0.5, 0.3, 0.2], [0.2, 0.5, 0.3], [0.3, 0.2, 0.5], [1 / 3] * 3])
TARGET = np.array([[0.2, 0.3, 0.5], [0.6, 0.3, 0.1], [0.1, 0.2, 0.7], [1 / 3] * 3])
RATIOS = TARGET[LIVE] / BEHAVIOR[LIVE]

# Four settings, run side by side: IMPALA's defaults, ρ̄ > c̄, ρ̄ < c̄ with λ < 1, and
# leaky V-trace; Retrace with c̄ = 1 (λ = 1 and 0.9), c̄ < 1 and c̄ > 1. Each threshold
# lies strictly inside the range of the ratios (test_every_clip_binds).
VTRACE_SETTINGS = {
    "rho_bar": np.array([1.0, 2.0, 0.6, 1.5]),
    "c_bar": np.array([1.0, 0.5, 1.5, 0.8]),
    "pg_rho_bar": np.array([1.0, 1.5, 0.8, 1.0]),
    "lambda_": np.array([1.0, 1.0, 0.8, 0.9]),
    "alpha": np.array([1.0, 1.0, 1.0, 0.5]),
}
RETRACE_SETTINGS = {
    "lambda_": np.array([1.0, 0.9, 1.0, 0.8]),
    "c_bar": np.array([1.0, 1.0, 0.5, 2.0]),
}
NUM_SETTINGS = 4

WINDOW = 5  # steps per sampled trajectory: the batch end is a cut 5 steps from t = 0
TIME_LIMITS = (3, 1)  # episodes cut inside the window
BRUTE_FORCE_HORIZONS = (1, 2, 3)
HORIZONS = tuple(sorted({*BRUTE_FORCE_HORIZONS, WINDOW, *TIME_LIMITS}))
NUM_SAMPLES = 4096  # trajectories per start pair (state, action)
PAIRS = [(s, a) for s in np.flatnonzero(LIVE) for a in range(NUM_ACTIONS)]


def tiny_mdp():
    """The MDP, a value vector V and an action-value table Q that are not fixed points.

    V and Q hold 7 at the terminal state, which neither the exact expectations nor the
    estimators may use (a terminal successor is worth 0).
    """
    rng = np.random.default_rng(30)
    # a step terminates with probability 0.05 to 0.25, so that most traces reach a cut
    ending = rng.uniform(0.05, 0.25, (NUM_STATES, NUM_ACTIONS, 1))
    moves = rng.dirichlet(np.ones(NUM_STATES - 1), size=(NUM_STATES, NUM_ACTIONS))
    transitions = np.insert((1 - ending) * moves, TERMINAL, ending[..., 0], axis=-1)
    start = np.where(LIVE, 1.0 / LIVE.sum(), 0.0)
    mdp = exact.TabularMDP(
        transitions=transitions,
        rewards=rng.uniform(-1.0, 2.0, (NUM_STATES, NUM_ACTIONS)),
        start=start,
        terminal=~LIVE,
        discount=np.array(GAMMA),
        observations=np.eye(NUM_STATES),
    )
    values = np.where(LIVE, rng.uniform(1.0, 3.0, NUM_STATES), 7.0)
    q = np.where(LIVE[:, None], rng.uniform(1.0, 3.0, (NUM_STATES, NUM_ACTIONS)), 7.0)
    return mdp, values, q


MDP, VALUES, Q = tiny_mdp()


def setting(k: int) -> tuple[dict, dict]:
    return (
        {name: float(v[k]) for name, v in VTRACE_SETTINGS.items()},
        {name: float(v[k]) for name, v in RETRACE_SETTINGS.items()},
    )


# --------------------------------------------------------- the estimators, in numpy
# Written from the docstrings of pgjax.vtrace_advantages and pgjax.retrace, time-major [T, M]:
# step t is (xₜ, aₜ, rₜ, xₜ₊₁); a termination or a cut ends every trace; the last step is a cut.


def numpy_vtrace(ratios, rewards, values, next_values, terminated, truncated, **s):
    def clipped(bar):
        return s["alpha"] * np.minimum(bar, ratios) + (1 - s["alpha"]) * ratios

    rho, c, pg_rho = (
        clipped(s["rho_bar"]),
        s["lambda_"] * clipped(s["c_bar"]),
        clipped(s["pg_rho_bar"]),
    )
    done = terminated | truncated
    done[-1] = True
    bootstrap = GAMMA * ~terminated
    deltas = rho * (rewards + bootstrap * next_values - values)
    targets, correction = np.empty_like(rewards), np.zeros_like(rewards[0])
    for t in reversed(range(len(rewards))):
        correction = deltas[t] + np.where(done[t], 0.0, GAMMA * c[t] * correction)
        targets[t] = values[t] + correction
    # inside an episode λ vₛ₊₁ + (1 − λ) V(xₛ₊₁), as rlax does (the paper's vₛ₊₁ at λ = 1)
    inside = s["lambda_"] * np.roll(targets, -1, axis=0) + (1 - s["lambda_"]) * next_values
    successor = np.where(done, next_values, inside)
    return targets, pg_rho * (rewards + bootstrap * successor - values)


def numpy_retrace(
    ratios, rewards, q_values, next_action_values, next_policy_probs, terminated, truncated, **s
):
    c = s["lambda_"] * np.minimum(s["c_bar"], ratios)
    expected = np.sum(next_policy_probs * next_action_values, axis=-1)
    done = terminated | truncated
    done[-1] = True
    targets = np.empty_like(rewards)
    trace = np.zeros_like(rewards[0])
    for t in reversed(range(len(rewards))):
        targets[t] = rewards[t] + GAMMA * ~terminated[t] * (
            expected[t] + np.where(done[t], 0, trace)
        )
        trace = c[t] * (targets[t] - q_values[t])  # what step t − 1 adds
    return targets


def enumerated(horizon: int) -> tuple[dict, np.ndarray]:
    """Every sequence of `horizon` steps from each start pair, as time-major arrays [n, M].

    The sequences continue through a termination (from the terminal state's rows of P
    and μ, which sum to 1), so that the probabilities of each start pair's sequences sum
    to 1; nothing after a termination may change the estimates at t = 0.
    """
    transitions = np.asarray(MDP.transitions)
    grid = np.indices((NUM_STATES,) * horizon + (NUM_ACTIONS,) * (horizon - 1)).reshape(
        2 * horizon - 1, -1
    )
    successors, later_actions = grid[:horizon], grid[horizon:]
    columns = []
    for s, a in PAIRS:
        count = successors.shape[1]
        states = np.concatenate([np.full((1, count), s), successors[:-1]])
        actions = np.concatenate([np.full((1, count), a), later_actions])
        columns.append((states, actions, successors))
    states, actions, successors = (
        np.concatenate(parts, axis=1) for parts in zip(*columns, strict=True)
    )
    probability = np.prod(transitions[states, actions, successors], axis=0)
    probability *= np.prod(BEHAVIOR[states[1:], actions[1:]], axis=0)
    terminated = ~LIVE[successors]
    truncated = np.zeros_like(terminated)
    truncated[-1] = ~terminated[-1]
    path = {
        "states": states,
        "actions": actions,
        "successors": successors,
        "terminated": terminated,
        "truncated": truncated,
    }
    return path, probability


def brute_force(horizon: int, naive: bool, k: int) -> dict:
    """E[v₀ | x₀ = s], E[Â₀ | s, a], E[G₀ | s, a] by summing over every sequence."""
    path, probability = enumerated(horizon)
    x, a, nxt = path["states"], path["actions"], path["successors"]
    terminated, truncated = path["terminated"], path["truncated"]
    if naive:
        terminated, truncated = terminated | truncated, np.zeros_like(truncated)
    vtrace_setting, retrace_setting = setting(k)
    ratios = TARGET[x, a] / BEHAVIOR[x, a]
    rewards = np.asarray(MDP.rewards)[x, a]
    targets, pg = numpy_vtrace(
        ratios, rewards, VALUES[x], VALUES[nxt], terminated, truncated, **vtrace_setting
    )
    returns = numpy_retrace(
        ratios, rewards, Q[x, a], Q[nxt], TARGET[nxt], terminated, truncated, **retrace_setting
    )

    def per_pair(f):
        return (probability * f[0]).reshape(len(PAIRS), -1).sum(-1).reshape(-1, NUM_ACTIONS)

    pg_pairs = per_pair(pg)
    return {
        "targets": np.sum(BEHAVIOR[LIVE] * per_pair(targets), axis=-1),
        "pg": pg_pairs,
        "retrace": per_pair(returns),
    }


# ------------------------------------------------------------------ exact, one program


@jax.jit
def exact_tables(mdp, target, behavior, values, q, vtrace_settings, retrace_settings):
    """Every horizon of HORIZONS, with the cut bootstrapped and taken for a termination,
    for each setting (vmapped: finite horizons are loops, no batched linear algebra)."""

    def one(vtrace_setting, retrace_setting):
        advantages_setting = dict(vtrace_setting)
        targets_setting = {k: v for k, v in vtrace_setting.items() if k != "pg_rho_bar"}
        tables = {}
        for n in HORIZONS:
            for naive in (False, True):
                cut = {"horizon": n, "cut_as_termination": naive}
                tables[n, naive] = {
                    "targets": exact.vtrace_expected_targets(
                        mdp, target, behavior, values, **targets_setting, **cut
                    ),
                    "pg": exact.vtrace_expected_pg_advantages(
                        mdp, target, behavior, values, **advantages_setting, **cut
                    ),
                    "retrace": exact.retrace_expected_targets(
                        mdp, target, behavior, q, **retrace_setting, **cut
                    ),
                }
        return tables

    return jax.vmap(one)(vtrace_settings, retrace_settings)


@pytest.fixture(scope="module")
def tables():
    """exact_tables in float64, as numpy: tables[horizon, naive][quantity][setting]."""
    with jax.enable_x64(True):
        out = exact_tables(MDP, TARGET, BEHAVIOR, VALUES, Q, VTRACE_SETTINGS, RETRACE_SETTINGS)
        return jax.tree.map(np.asarray, out)


def test_every_clip_binds():
    for name in ("rho_bar", "c_bar", "pg_rho_bar"):
        assert np.all(
            (RATIOS.min() < VTRACE_SETTINGS[name]) & (VTRACE_SETTINGS[name] < RATIOS.max())
        )
    assert np.all(RETRACE_SETTINGS["c_bar"] < RATIOS.max())
    assert np.any(VTRACE_SETTINGS["rho_bar"] != VTRACE_SETTINGS["c_bar"])


@pytest.mark.parametrize("naive", [False, True], ids=["bootstrapped_cut", "cut_as_termination"])
def test_expectations_equal_the_average_over_every_sequence(tables, naive):
    for horizon in BRUTE_FORCE_HORIZONS:
        for k in range(NUM_SETTINGS):
            truth = brute_force(horizon, naive, k)
            table = tables[horizon, naive]
            where = f"horizon {horizon}, setting {k}"
            np.testing.assert_allclose(
                table["targets"][k][LIVE], truth["targets"], atol=1e-12, err_msg=where
            )
            np.testing.assert_allclose(table["pg"][k][LIVE], truth["pg"], atol=1e-12, err_msg=where)
            np.testing.assert_allclose(
                table["retrace"][k][LIVE], truth["retrace"], atol=1e-12, err_msg=where
            )
            for name in ("targets", "pg", "retrace"):
                np.testing.assert_array_equal(table[name][k][~LIVE], 0.0)


# ------------------------------------------------------------ deterministic truths

LONG = 300  # γ^300 < 1e-13: a trace this long is the no-cut solve to rounding


@jax.jit
def truths(mdp, target, behavior, values, q, vtrace_settings, retrace_settings):
    """Fixed points and long horizons for each setting (lax.map: unbatched solves)."""
    v_pi = exact.state_values(mdp, target)
    q_pi = exact.action_values(mdp, target)

    def one(settings):
        vtrace_setting, retrace_setting = settings
        targets_setting = {k: v for k, v in vtrace_setting.items() if k != "pg_rho_bar"}
        fixed = exact.vtrace_fixed_point(
            mdp,
            target,
            behavior,
            rho_bar=vtrace_setting["rho_bar"],
            alpha=vtrace_setting["alpha"],
        )
        out = {
            "fixed_point": fixed,
            "π_ρ̄": exact.vtrace_policy(
                target, behavior, rho_bar=vtrace_setting["rho_bar"], alpha=vtrace_setting["alpha"]
            ),
        }
        for horizon in (None, 3):
            out[f"targets at V*, horizon {horizon}"] = exact.vtrace_expected_targets(
                mdp, target, behavior, fixed, **targets_setting, horizon=horizon
            )
            out[f"Retrace at Q^π, horizon {horizon}"] = exact.retrace_expected_targets(
                mdp, target, behavior, q_pi, **retrace_setting, horizon=horizon
            )
        for horizon in (None, LONG):
            out[f"targets, horizon {horizon}"] = exact.vtrace_expected_targets(
                mdp, target, behavior, values, **targets_setting, horizon=horizon
            )
            out[f"pg, horizon {horizon}"] = exact.vtrace_expected_pg_advantages(
                mdp, target, behavior, values, **vtrace_setting, horizon=horizon
            )
            out[f"Retrace, horizon {horizon}"] = exact.retrace_expected_targets(
                mdp, target, behavior, q, **retrace_setting, horizon=horizon
            )
        # on-policy (μ = π): V-trace evaluates V^π whatever ρ̄ ≥ 1... and its PG term is A^π
        out["on-policy targets at V^π"] = exact.vtrace_expected_targets(
            mdp, target, target, v_pi, **targets_setting
        )
        out["on-policy pg at V^π"] = exact.vtrace_expected_pg_advantages(
            mdp, target, target, v_pi, **vtrace_setting
        )
        return out

    common = {
        "V^π": v_pi,
        "Q^π": q_pi,
        "fixed point, ρ̄ = max π/μ": exact.vtrace_fixed_point(
            mdp, target, behavior, rho_bar=np.max(TARGET / BEHAVIOR)
        ),
        "fixed point, ρ̄ = ∞": exact.vtrace_fixed_point(mdp, target, behavior, rho_bar=np.inf),
    }
    return common, jax.lax.map(one, (vtrace_settings, retrace_settings))


@pytest.fixture(scope="module")
def truth_tables():
    with jax.enable_x64(True):
        out = truths(MDP, TARGET, BEHAVIOR, VALUES, Q, VTRACE_SETTINGS, RETRACE_SETTINGS)
        return jax.tree.map(np.asarray, out)


def numpy_state_values(policy):
    """V^π by value iteration in plain numpy (Sutton & Barto §4.1)."""
    transitions, rewards = np.asarray(MDP.transitions), np.asarray(MDP.rewards)
    values = np.zeros(NUM_STATES)
    for _ in range(1000):
        values = LIVE * np.sum(policy * (rewards + GAMMA * transitions @ values), axis=-1)
    return values


def test_vtrace_policy_is_theorem_1s_and_its_value_is_the_fixed_point(truth_tables):
    _, per_setting = truth_tables
    for k in range(NUM_SETTINGS):
        rho_bar, alpha = VTRACE_SETTINGS["rho_bar"][k], VTRACE_SETTINGS["alpha"][k]
        mass = alpha * np.minimum(rho_bar * BEHAVIOR, TARGET) + (1 - alpha) * TARGET
        policy = mass / mass.sum(-1, keepdims=True)
        np.testing.assert_allclose(per_setting["π_ρ̄"][k], policy, atol=1e-15)
        fixed = per_setting["fixed_point"][k]
        np.testing.assert_allclose(fixed, numpy_state_values(policy), atol=1e-12)
        for horizon in (None, 3):  # E[vₛ] at V = V^{π_ρ̄} is V^{π_ρ̄}, whatever c̄ and λ
            np.testing.assert_allclose(
                per_setting[f"targets at V*, horizon {horizon}"][k], fixed, atol=1e-12
            )
    # the clip matters: V-trace's fixed point is not V^π below max π/μ
    assert np.abs(per_setting["fixed_point"][0] - numpy_state_values(TARGET)).max() > 0.05


def test_rho_bar_above_every_ratio_gives_the_target_policys_values(truth_tables):
    common, _ = truth_tables
    v_pi = numpy_state_values(TARGET)
    np.testing.assert_allclose(common["V^π"], v_pi, atol=1e-12)
    np.testing.assert_allclose(common["fixed point, ρ̄ = max π/μ"], v_pi, atol=1e-12)
    np.testing.assert_allclose(common["fixed point, ρ̄ = ∞"], v_pi, atol=1e-12)


def test_retraces_fixed_point_is_q_pi_for_every_trace(truth_tables):
    common, per_setting = truth_tables
    for horizon in (None, 3):
        for k in range(NUM_SETTINGS):
            np.testing.assert_allclose(
                per_setting[f"Retrace at Q^π, horizon {horizon}"][k], common["Q^π"], atol=1e-12
            )


def test_a_long_horizon_equals_the_solve(truth_tables):
    _, per_setting = truth_tables
    for name in ("targets", "pg", "Retrace"):
        solved, long = per_setting[f"{name}, horizon None"], per_setting[f"{name}, horizon {LONG}"]
        np.testing.assert_allclose(long, solved, atol=1e-11)
        assert np.abs(solved).max() > 0.5  # not trivially 0


def test_on_policy_vtrace_targets_are_v_pi_and_its_pg_term_the_advantage(truth_tables):
    common, per_setting = truth_tables
    v_pi, q_pi = common["V^π"], common["Q^π"]
    for k in range(NUM_SETTINGS):
        np.testing.assert_allclose(per_setting["on-policy targets at V^π"][k], v_pi, atol=1e-12)
        # ρ^pg = α min(ρ̄_pg, 1) + (1 − α): min(ρ̄_pg, 1) for α = 1
        rho_pg = VTRACE_SETTINGS["alpha"][k] * min(VTRACE_SETTINGS["pg_rho_bar"][k], 1.0) + (
            1 - VTRACE_SETTINGS["alpha"][k]
        )
        advantage = LIVE[:, None] * (q_pi - v_pi[:, None])
        np.testing.assert_allclose(
            per_setting["on-policy pg at V^π"][k], rho_pg * advantage, atol=1e-12
        )


FEATURES = np.random.default_rng(31).normal(size=(NUM_STATES, NUM_ACTIONS, 5))
THETA = np.random.default_rng(32).normal(size=5)


@jax.jit
def gradients(mdp, features, theta, behavior, values, weights):
    policy_fn = exact.softmax_policy(features)
    policy = policy_fn(theta)
    v_pi = exact.state_values(mdp, policy)
    visits = exact.discounted_visitation(mdp, policy)
    setting = {"rho_bar": 2.0, "c_bar": 0.5, "pg_rho_bar": 1.5, "lambda_": 0.8, "horizon": 3}
    return {
        "theorem": exact.theorem_gradient(mdp, policy_fn, theta),
        "on-policy V-trace": exact.vtrace_expected_gradient(
            mdp, policy_fn, theta, policy, v_pi, visits, lambda_=0.5, c_bar=2.0
        ),
        "off-policy V-trace": exact.vtrace_expected_gradient(
            mdp, policy_fn, theta, behavior, values, weights, **setting
        ),
        "advantages": exact.vtrace_expected_pg_advantages(mdp, policy, behavior, values, **setting),
        "policy": policy,
    }


def test_the_expected_gradient_is_the_score_weighted_by_mu_and_the_advantages():
    weights = np.array([1.0, 2.0, 0.5, 3.0])
    with jax.enable_x64(True):
        out = jax.tree.map(np.asarray, gradients(MDP, FEATURES, THETA, BEHAVIOR, VALUES, weights))
    # on-policy with V = V^π and w = η^π: Σ η Σ π A^π ∇log π, the policy gradient theorem
    np.testing.assert_allclose(out["on-policy V-trace"], out["theorem"], atol=1e-12)
    # Σ_s w Σ_a μ Â (φ(s, a) − Σ_b π φ(s, b)), the softmax score written out
    policy = out["policy"]
    score = FEATURES - np.einsum("sb,sbk->sk", policy, FEATURES)[:, None]
    expected = np.einsum("s,sa,sa,sak->k", weights, BEHAVIOR, out["advantages"], score)
    np.testing.assert_allclose(out["off-policy V-trace"], expected, atol=1e-12)
    assert np.linalg.norm(expected) > 0.1


# ---------------------------------------------------------- sampled against exact

CONFIGS = (  # (time limit, how the cut is passed, the exact table it estimates)
    (None, "truncated", (WINDOW, False)),  # no limit: the batch end cuts 5 steps on
    (3, "truncated", (3, False)),
    (3, "terminated", (3, True)),
    (1, "truncated", (1, False)),
    (1, "terminated", (1, True)),
)
NUM_COMPARISONS = len(CONFIGS) * NUM_SETTINGS * (len(PAIRS) // NUM_ACTIONS + 2 * len(PAIRS))
FALSE_ALARM = 1e-3
# The means are of NUM_SAMPLES iid trajectories of bounded terms: normal to a good
# approximation. Bonferroni over every comparison of the file's sampled test (420):
# each may fail by chance with probability FALSE_ALARM / NUM_COMPARISONS, two-sided,
# which is K_SE ≈ 4.7 standard errors. (The keys are fixed: a pass stays a pass.)
K_SE = statistics.NormalDist().inv_cdf(1 - FALSE_ALARM / (2 * NUM_COMPARISONS))
BIAS_SE = 5.0  # the naive cut's bias must be at least this many standard errors
ROUNDING = 1e-5  # float32 estimators on values of order 1


@functools.partial(jax.jit, static_argnames="num_samples")
def sample(key, mdp, behavior, time_limit, num_samples):
    """Trajectories of WINDOW steps from μ, num_samples from each start pair (s, a₀) of PAIRS.

    A step into the terminal state terminates, and the episode's step `time_limit` is
    cut (truncated); either way the next step starts a new episode from s ~ start.
    Returns time-major ``[WINDOW, len(PAIRS) · num_samples]`` states, actions, the true
    successors and the two flags. Each draw is an inverse-CDF lookup of one uniform, all
    drawn at once (the lightest program to compile).
    """
    action_cdf = jnp.cumsum(behavior, axis=-1)[:, :-1]
    next_cdf = jnp.cumsum(mdp.transitions, axis=-1)[..., :-1]
    start_cdf = jnp.cumsum(mdp.start)[:-1]

    def trajectory(uniforms, state, action):
        def step(carry, u):
            x, forced, steps = carry
            a = jnp.where(forced >= 0, forced, jnp.sum(u[0] > action_cdf[x]))
            successor = jnp.sum(u[1] > next_cdf[x, a])
            terminated = mdp.terminal[successor]
            truncated = (steps + 1 >= time_limit) & ~terminated
            done = terminated | truncated
            reset = jnp.sum(u[2] > start_cdf)
            carry = (jnp.where(done, reset, successor), -1, jnp.where(done, 0, steps + 1))
            return carry, (x, a, successor, terminated, truncated)

        return jax.lax.scan(step, (state, action, 0), uniforms)[1]

    starts = np.repeat(np.array(PAIRS, np.int32), num_samples, axis=0)
    uniforms = jax.random.uniform(key, (len(starts), WINDOW, 3))
    records = jax.vmap(trajectory)(uniforms, starts[:, 0], starts[:, 1])  # [M, T] each
    return tuple(r.T for r in records)


@jax.jit
def sampled_estimates(inputs, flags, vtrace_settings, retrace_settings):
    """pgjax's V-trace targets, PG advantages and Retrace targets at t = 0, for every
    configuration (leading axis of `inputs` and `flags`) and setting: [configs, settings, M]."""

    def one(inputs, flags, vtrace_setting, retrace_setting):
        terminated, truncated = flags
        advantages = pgjax.vtrace_advantages(
            inputs["log_probs"],
            inputs["behavior_log_probs"],
            inputs["rewards"],
            inputs["values"],
            inputs["next_values"],
            terminated=terminated,
            truncated=truncated,
            gamma=GAMMA,
            **vtrace_setting,
        )
        returns = pgjax.retrace(
            inputs["log_probs"],
            inputs["behavior_log_probs"],
            inputs["rewards"],
            inputs["q_values"],
            inputs["next_action_values"],
            inputs["next_policy_probs"],
            terminated=terminated,
            truncated=truncated,
            gamma=GAMMA,
            **retrace_setting,
        )
        return {
            "targets": advantages.targets[0],
            "pg": advantages.pg_advantages[0],
            "retrace": returns[0],
        }

    over_settings = jax.vmap(one, in_axes=(None, None, 0, 0))
    return jax.vmap(over_settings, in_axes=(0, 0, None, None))(
        inputs, flags, vtrace_settings, retrace_settings
    )


def estimator_inputs(states, actions, successors):
    f32 = np.float32
    return {
        "log_probs": np.log(TARGET[states, actions]).astype(f32),
        "behavior_log_probs": np.log(BEHAVIOR[states, actions]).astype(f32),
        "rewards": np.asarray(MDP.rewards)[states, actions].astype(f32),
        "values": VALUES[states].astype(f32),
        "next_values": VALUES[successors].astype(f32),  # the TRUE successor's, at cuts too
        "q_values": Q[states, actions].astype(f32),
        "next_action_values": Q[successors].astype(f32),
        "next_policy_probs": TARGET[successors].astype(f32),
    }


@pytest.fixture(scope="module")
def sampled():
    """Means and standard errors of the estimates at t = 0, [configs, settings, ...]."""
    mdp32 = jax.tree.map(
        lambda x: np.asarray(x, np.float32) if np.asarray(x).dtype == np.float64 else x, MDP
    )
    data = {}
    for limit in (None, *TIME_LIMITS):
        key = jax.random.key(3000 + (limit or 0))
        data[limit] = sample(
            key, mdp32, BEHAVIOR.astype(np.float32), limit or WINDOW + 1, NUM_SAMPLES
        )
    stacked, flags = [], []
    for limit, passed_as, _ in CONFIGS:
        states, actions, successors, terminated, truncated = (np.asarray(r) for r in data[limit])
        if limit is None:
            assert not truncated.any()  # the batch end is the only cut
        else:  # the time limit cuts the first episode inside the window, often
            assert truncated[limit - 1].mean() > 0.25
        if passed_as == "terminated":
            terminated, truncated = terminated | truncated, np.zeros_like(truncated)
        stacked.append(estimator_inputs(states, actions, successors))
        flags.append((terminated, truncated))
    inputs = jax.tree.map(lambda *x: np.stack(x), *stacked)
    flags = jax.tree.map(lambda *x: np.stack(x), *flags)
    settings = [jax.tree.map(np.float32, s) for s in (VTRACE_SETTINGS, RETRACE_SETTINGS)]
    estimates = sampled_estimates(inputs, flags, *settings)
    out = {}
    for name, values in estimates.items():
        per_pair = np.asarray(values, np.float64).reshape(
            len(CONFIGS), NUM_SETTINGS, len(PAIRS), -1
        )
        mean = per_pair.mean(-1).reshape(len(CONFIGS), NUM_SETTINGS, -1, NUM_ACTIONS)
        var = per_pair.var(-1, ddof=1).reshape(mean.shape) / NUM_SAMPLES
        if name == "targets":  # E[v₀ | s] = Σ_a μ(a|s) E[v₀ | s, a]: stratified over a₀
            mu = BEHAVIOR[LIVE]
            mean, var = np.sum(mu * mean, -1), np.sum(mu**2 * var, -1)
        out[name] = (mean, np.sqrt(var))
    return out


def test_sampled_estimates_match_the_exact_expectations(tables, sampled):
    worst = 0.0
    for c, (limit, passed_as, table) in enumerate(CONFIGS):
        for name, (mean, se) in sampled.items():
            truth = tables[table][name][:, LIVE]
            # + float32 rounding: with the cut at t + 1 taken for a termination, Â₀ and G₀
            # are functions of (x₀, a₀) alone (no variance)
            z = (mean[c] - truth) / (se[c] + ROUNDING)
            worst = max(worst, np.abs(z).max())
            assert np.abs(z).max() < K_SE, (limit, passed_as, name, z)
    print(f"largest |sample mean − exact| / SE of {NUM_COMPARISONS}: {worst:.2f} (K_SE {K_SE:.2f})")
    assert worst > 1.0  # the standard errors are not absurdly large


def test_a_cut_passed_as_a_termination_is_biased(tables, sampled):
    """Passing the time limit's cut as `terminated` biases every estimate at t = 0.

    Measured (2026-12-24, NUM_SAMPLES = 4096 per start pair, the keys above), with the
    limit at step 3, sample mean − correct expectation, in units of the sample's SE, over
    the 4 settings and every state (targets) or pair (Â, G):

    - V-trace targets v₀: −0.18 to −0.62 (24.4 to 59.1 SE);
    - V-trace PG advantages Â₀: −0.08 to −1.36 (16.9 to 42.3 SE);
    - Retrace targets G₀: −0.18 to −0.75 (13.2 to 41.9 SE).

    With the limit at step 1 the naive Â₀ = ρ^pg(r − V) and G₀ = r have no variance at
    all, and their bias is γ ρ^pg E[V(x₁)] and γ E_π Q(x₁) exactly.
    """
    for c, (limit, passed_as, table) in enumerate(CONFIGS):
        if passed_as != "terminated":
            continue
        correct = (table[0], False)
        for name, (mean, se) in sampled.items():
            bias = mean[c] - tables[correct][name][:, LIVE]
            z = bias / (se[c] + ROUNDING)
            print(
                f"time limit {limit}, {name}: bias {bias.min():.3f} to {bias.max():.3f}, "
                f"|bias| / SE {np.abs(z).min():.1f} to {np.abs(z).max():.1f}"
            )
            assert np.all(np.abs(z) > BIAS_SE), (limit, name, z)


# ------------------------------------------------------------- arguments and modes


def test_the_truth_uses_nothing_of_the_estimator_layer():
    source = pathlib.Path(exact.traces.__file__).read_text()
    imported = {
        node.module if isinstance(node, ast.ImportFrom) else alias.name
        for node in ast.walk(ast.parse(source))
        if isinstance(node, (ast.Import, ast.ImportFrom))
        for alias in node.names
    }
    assert not any(name and name.startswith("pgjax.estimators") for name in imported), imported


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (
            lambda: exact.vtrace_expected_targets(MDP, TARGET, BEHAVIOR, VALUES[:3]),
            "pgjax.exact.vtrace_expected_targets: `values` must be V[s] shaped [S] = (4,), got "
            "(3,)",
        ),
        (
            lambda: exact.vtrace_expected_targets(MDP, TARGET, BEHAVIOR, VALUES, rho_bar=0.0),
            "`rho_bar` must be greater than 0 (∞ allowed), got 0",
        ),
        (
            lambda: exact.vtrace_expected_pg_advantages(MDP, TARGET, BEHAVIOR, VALUES, alpha=1.5),
            "`alpha` must lie in [0, 1], got 1.5",
        ),
        (
            lambda: exact.vtrace_expected_targets(MDP, TARGET, BEHAVIOR, VALUES, horizon=0),
            "`horizon` must be at least 1 (or None), got 0",
        ),
        (
            lambda: exact.vtrace_expected_targets(MDP, TARGET, BEHAVIOR, VALUES, horizon=2.0),
            "`horizon` must be None or a Python int (static), got 2.0",
        ),
        (
            lambda: exact.retrace_expected_targets(
                MDP, TARGET, BEHAVIOR, Q, lambda_=1.0, cut_as_termination=True
            ),
            "`cut_as_termination` needs a `horizon`",
        ),
        (
            lambda: exact.retrace_expected_targets(MDP, TARGET, BEHAVIOR, VALUES, lambda_=1.0),
            "`q` must be Q[s, a] shaped [S, A] = (4, 3), got (4,)",
        ),
        (
            lambda: exact.vtrace_expected_targets(MDP, TARGET, 2 * BEHAVIOR, VALUES),
            "`behavior` must have rows that sum to 1 on non-terminal states, got a sum of 2",
        ),
        (
            lambda: exact.vtrace_fixed_point(
                MDP, np.eye(4, 3)[[0, 0, 0, 0]], np.eye(4, 3)[[1, 1, 1, 1]]
            ),
            "`behavior` must take an action that `target` takes in every non-terminal state",
        ),
        (
            lambda: exact.vtrace_policy(TARGET, BEHAVIOR[:, :2], rho_bar=1.0),
            "pgjax.exact.vtrace_policy: `behavior` must be μ[s, a] shaped like `target`",
        ),
        (
            lambda: exact.vtrace_expected_gradient(
                MDP, exact.softmax_policy(FEATURES), THETA, BEHAVIOR, VALUES, np.ones(3)
            ),
            "`state_weights` must be w[s] shaped [S] = (4,), got (3,)",
        ),
    ],
)
def test_bad_arguments_are_one_line_input_errors(call, message):
    with pytest.raises(pgjax.InputError) as error:
        call()
    assert message in str(error.value)
    assert "\n" not in str(error.value)


@jax.jit
def modes(mdp, target, behavior, values, rho_bar, c_bar):
    """Thresholds traced under a plain jit (no vmap), out of range, and ∂/∂(V, ρ̄) at
    ρ̄ = c̄ = ∞ with an action μ never takes (μ(2|0) = 0: the masses are μ·π/μ = π)."""
    never = behavior.at[0].set(jnp.array([0.6, 0.4, 0.0], behavior.dtype))

    def mean_target(values, rho_bar):
        return jnp.mean(
            exact.vtrace_expected_targets(
                mdp, target, never, values, rho_bar=rho_bar, c_bar=jnp.inf
            )
        )

    return {
        "traced": exact.vtrace_expected_targets(
            mdp, target, behavior, values, rho_bar=rho_bar, c_bar=c_bar, horizon=3
        ),
        "out of range": exact.vtrace_expected_targets(
            mdp, target, behavior, values, rho_bar=-rho_bar, horizon=3
        ),
        "grad": jax.grad(mean_target, argnums=(0, 1))(values, jnp.inf),
    }


def test_jit_vmap_and_grad_agree_and_stay_finite(tables):
    with jax.enable_x64(True):
        out = jax.tree.map(np.asarray, modes(MDP, TARGET, BEHAVIOR, VALUES, 2.0, 0.5))
    # setting 1 (ρ̄ = 2, c̄ = 0.5, λ = α = 1) of the vmapped program, with static thresholds
    assert VTRACE_SETTINGS["rho_bar"][1] == 2.0 and VTRACE_SETTINGS["c_bar"][1] == 0.5
    np.testing.assert_allclose(out["traced"], tables[3, False]["targets"][1], atol=1e-12)
    assert np.all(np.isnan(out["out of range"][LIVE]))
    for gradient in out["grad"]:
        assert np.all(np.isfinite(gradient))
    np.testing.assert_array_equal(out["grad"][1], 0.0)  # unclipped: nothing depends on ρ̄
    assert np.abs(out["grad"][0]).max() > 0.1


def test_float32_in_float32_out():
    mdp = jax.tree.map(lambda x: np.asarray(x, np.float32) if x.dtype == np.float64 else x, MDP)
    pi, mu = TARGET.astype(np.float32), BEHAVIOR.astype(np.float32)
    shapes = jax.eval_shape(
        lambda: (
            exact.vtrace_expected_targets(mdp, pi, mu, VALUES.astype(np.float32), horizon=2),
            exact.vtrace_expected_pg_advantages(mdp, pi, mu, VALUES.astype(np.float32)),
            exact.retrace_expected_targets(mdp, pi, mu, Q.astype(np.float32), lambda_=0.9),
            exact.vtrace_fixed_point(mdp, pi, mu, rho_bar=2.0),
            exact.vtrace_policy(pi, mu, rho_bar=2.0),
        )
    )
    assert [(x.shape, x.dtype) for x in shapes] == [
        ((4,), np.float32),
        ((4, 3), np.float32),
        ((4, 3), np.float32),
        ((4,), np.float32),
        ((4, 3), np.float32),
    ]
