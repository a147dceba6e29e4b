"""The off-policy estimators of the tabular registry, against exact expectations.

Data from a behaviour μ, the gradient wanted that of π_θ. Truth comes from float64
numpy linear algebra on the MDP's tables (independent of pgjax.exact and of the
estimators), and for V-trace also from :func:`pgjax.exact.vtrace_expected_gradient`,
which is checked here against sampled gradients and against numpy where the two meet
(ρ̄ = c̄ = ∞). Tolerances: k standard errors, k the Bonferroni bound over every
component of every check (two-sided, familywise α = 10⁻³), fixed keys.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from pgjax import exact, variance
from pgjax.variance import tabular

THETA = jnp.array([-0.4, 0.3])  # ShortCorridor: π(RIGHT) = 0.67 in every (aliased) state
EPSILON = 0.6  # μ = 0.4 π + 0.6 uniform: ratios up to 1.34 (so c̄ = 1 binds)
EPISODES, REPEATS = 20, 1000
UNBIASED = ["is_trajectory", "is_per_decision"]
TRUNCATED = ["truncated_is(1)", "truncated_is(2)"]
VTRACE = {"vtrace(1,1)": (1.0, 1.0), "vtrace(2,1)": (2.0, 1.0), "vtrace(inf,inf)": (math.inf,) * 2}
RETRACE = ["retrace(0.5)", "retrace(1)"]
NAMES = [*UNBIASED, "weighted_is", *TRUNCATED, *VTRACE, *RETRACE]
CHECKS = len(UNBIASED) + len(TRUNCATED) + 2 * len(VTRACE) + len(RETRACE) + 1  # weighted, n = 1
K = float(scipy.stats.norm.isf(1e-3 / (2 * 2 * CHECKS)))  # 2 components each: ≈ 4.1


@functools.cache
def problem():
    return tabular.tabular_problem("ShortCorridor", max_steps=128)


@functools.cache
def setup():
    return tabular.behaviour_policy(problem(), THETA, tabular.Behaviour("mixture", EPSILON))


@functools.cache
def report(num_samples):
    names = NAMES if num_samples > 1 else ["weighted_is"]
    chosen = tabular.estimators(problem(), names, behavior=setup().behavior)
    return variance.compare(
        chosen,
        THETA,
        num_samples=num_samples,
        repeats=REPEATS,
        key=jax.random.key(3),
        reference=tabular.exact_gradient(problem(), THETA),
    )


# ------------------------------------------------------------------- numpy truth


def _tables():
    mdp = problem().mdp
    live = ~np.asarray(mdp.terminal)
    pi = np.asarray(problem().policy(THETA), np.float64)
    features = np.asarray(problem().features, np.float64)
    score = features - np.einsum("sa,sak->sk", pi, features)[:, None, :]
    return mdp, live, pi, score


def _visits_and_values(measure):
    """η(s) = Σₜ γᵗ Pr_ν(sₜ = s) and Q_ν(s, a) for a non-negative action table ν
    (a policy, or a sub-stochastic one such as min(c̄μ, π)): every path weighted by the
    product of ν along it, as a per-decision estimator's ratios weight it under μ."""
    mdp, live, _, _ = _tables()
    gamma = float(mdp.discount)
    transitions = np.asarray(mdp.transitions, np.float64) * live[None, None, :]
    rewards = np.asarray(mdp.rewards, np.float64)
    chain = live[:, None] * np.einsum("sa,sat->st", measure, transitions)
    inverse = np.linalg.inv(np.eye(len(live)) - gamma * chain)
    values = inverse @ (live * np.sum(measure * rewards, axis=1))
    visits = (np.asarray(mdp.start, np.float64) * live) @ inverse
    q = rewards + gamma * transitions @ values
    return visits, q


def _per_decision_expectation(measure):
    """E_μ[Σₜ γᵗ (Σ_{k≥t} γ^{k−t} Π_{i≤k} νᵢ/μᵢ rₖ) ∇log π(aₜ|sₜ)] = Σ η_ν ν Q_ν ∇log π."""
    _, live, _, score = _tables()
    visits, q = _visits_and_values(measure)
    return np.einsum("s,sa,sa,sak->k", visits * live, measure, q, score)


def _excursion_gradient():
    """Σ_s η_μ(s) Σₐ π(a|s) (Q^π − V^π)(s, a) ∇log π: Off-PAC's expected gradient
    (Degris et al. 2012) with the true Q^π, the states weighted by the behaviour."""
    _, live, pi, score = _tables()
    visits_mu, _ = _visits_and_values(np.asarray(setup().behavior, np.float64))
    _, q = _visits_and_values(pi)
    advantage = q - np.sum(pi * q, axis=1, keepdims=True)
    return np.einsum("s,sa,sa,sak->k", visits_mu * live, pi, advantage, score)


def _within(row, truth, k=K):
    z = np.abs(row["mean"][0] - truth) / np.maximum(row["mean_se"][0], 1e-12)
    return float(np.max(z)) <= k, z


def _far(row, truth):
    z = np.abs(row["mean"][0] - truth) / np.maximum(row["mean_se"][0], 1e-12)
    return float(np.max(z)) > K, z


# ------------------------------------------------------------------- the checks


def test_the_numpy_truth_is_the_exact_gradient_for_the_target():
    np.testing.assert_allclose(
        _per_decision_expectation(_tables()[2]),
        tabular.exact_gradient(problem(), THETA),
        rtol=1e-4,
    )


@pytest.mark.parametrize("name", UNBIASED)
def test_importance_sampling_is_unbiased(name):
    ok, z = _within(report(EPISODES)[name], tabular.exact_gradient(problem(), THETA))
    assert ok, (name, z)


@pytest.mark.parametrize("name", TRUNCATED)
def test_truncated_ratios_have_the_bias_of_the_clipped_measure(name):
    c_bar = float(name[len("truncated_is(") : -1])
    pi, mu = _tables()[2], np.asarray(setup().behavior, np.float64)
    truth = _per_decision_expectation(np.minimum(c_bar * mu, pi))
    ok, z = _within(report(EPISODES)[name], truth)
    assert ok, (name, z)
    if np.max(pi / mu) > c_bar:  # the clip binds: biased for ∇J, measurably
        far, z = _far(report(EPISODES)[name], tabular.exact_gradient(problem(), THETA))
        assert far, (name, z)


def test_weighted_importance_sampling_at_one_episode_ignores_the_ratios():
    # n = 1: the self-normalised weight is 1, so the estimate is the on-policy formula on
    # μ's episodes, whose expectation is Σ η_μ μ Q^μ ∇log π: biased, and consistent only
    # as n grows
    truth = _per_decision_expectation(np.asarray(setup().behavior, np.float64))
    ok, z = _within(report(1)["weighted_is"], truth)
    assert ok, z
    far, z = _far(report(1)["weighted_is"], tabular.exact_gradient(problem(), THETA))
    assert far, z


def _exact_vtrace(rho_bar, c_bar):
    visits, _ = _visits_and_values(np.asarray(setup().behavior, np.float64))
    policy_fn = exact.softmax_policy(problem().features)
    return exact.vtrace_expected_gradient(
        problem().mdp,
        policy_fn,
        THETA,
        setup().behavior,
        exact.state_values(problem().mdp, policy_fn(THETA)),
        jnp.asarray(visits, jnp.float32),
        rho_bar=rho_bar,
        c_bar=c_bar,
        pg_rho_bar=rho_bar,
    )


@pytest.mark.parametrize("name", list(VTRACE))
def test_vtrace_matches_pgjax_exact_expected_gradient(name):
    truth = np.asarray(_exact_vtrace(*VTRACE[name]), np.float64)
    ok, z = _within(report(EPISODES)[name], truth)
    assert ok, (name, z)
    # and it is biased for ∇J: the states are the behaviour's (and ρ̄ clips)
    far, z = _far(report(EPISODES)[name], tabular.exact_gradient(problem(), THETA))
    assert far, (name, z)


def test_exact_vtrace_without_clipping_is_the_off_pac_gradient():
    np.testing.assert_allclose(
        _exact_vtrace(math.inf, math.inf), _excursion_gradient(), rtol=1e-4, atol=1e-5
    )


@pytest.mark.parametrize("name", RETRACE)
def test_retrace_is_the_off_pac_gradient_with_a_retrace_critic(name):
    ok, z = _within(report(EPISODES)[name], _excursion_gradient())
    assert ok, (name, z)


def test_retrace_with_the_true_q_on_a_deterministic_world_does_not_depend_on_lambda():
    # ShortCorridor's rewards and moves are deterministic: every correction of the trace,
    # rₖ + γ E_π Q^π(xₖ₊₁, ·) − Q^π(xₖ, aₖ), is exactly 0, so the target is Q^π for any λ
    rows = report(EPISODES)
    np.testing.assert_allclose(rows["retrace(0.5)"]["mean"], rows["retrace(1)"]["mean"], rtol=1e-5)
    np.testing.assert_allclose(
        rows["retrace(0.5)"]["trace"], rows["retrace(1)"]["trace"], rtol=1e-4
    )


def test_on_policy_data_make_every_correction_the_on_policy_estimator():
    # μ = π exactly (mixture ε = 0): every ratio is exp(0) = 1 and the episodes, drawn
    # with the same keys from the same table, are the on-policy family's
    same = tabular.behaviour_policy(problem(), THETA, tabular.Behaviour("mixture", 0.0))
    chosen = tabular.estimators(
        problem(),
        ["reward_to_go_gamma_t", "gae(1)", *UNBIASED, "weighted_is", *TRUNCATED, *VTRACE],
        behavior=same.behavior,
        lambdas=(1.0,),
    )
    rows = variance.compare(chosen, THETA, num_samples=5, repeats=3, key=jax.random.key(4))
    monte_carlo = rows["reward_to_go_gamma_t"]["mean"]
    for name in [*UNBIASED, "weighted_is", *TRUNCATED]:
        np.testing.assert_allclose(rows[name]["mean"], monte_carlo, rtol=1e-5, err_msg=name)
    for name in VTRACE:  # the λ = 1 V-trace advantage is Gₜ − V(xₜ)
        np.testing.assert_allclose(rows[name]["mean"], rows["gae(1)"]["mean"], rtol=1e-4)
    assert same.gap == {"mean_tv": 0.0, "mean_kl": 0.0, "max_ratio": 1.0}


def test_the_policy_gap_of_a_mixture():
    pi = np.asarray(problem().policy(THETA), np.float64)
    tv = 0.5 * np.sum(np.abs(pi - 0.5), axis=1)[0]  # every live state alike (aliased)
    gap = setup().gap
    assert gap["mean_tv"] == pytest.approx(EPSILON * tv, rel=1e-5)
    assert gap["max_ratio"] == pytest.approx(np.max(pi / (0.4 * pi + 0.3)), rel=1e-5)


def test_a_lag_is_exact_gradient_ascent_from_the_behaviour():
    p = problem()
    start = jnp.array([1.0, -1.0])
    g = np.asarray(tabular.exact_gradient(p, start), np.float64)
    step = tabular.LAG_STEP / np.linalg.norm(g)
    one = tabular.behaviour_policy(p, start, tabular.Behaviour("lag", 1))
    np.testing.assert_allclose(one.theta, np.asarray(start) + step * g, rtol=1e-5)
    np.testing.assert_array_equal(one.behavior, p.policy(start))
    gaps = [
        tabular.behaviour_policy(p, start, tabular.Behaviour("lag", k)).gap["mean_tv"]
        for k in (0, 2, 8)
    ]
    assert gaps[0] == 0.0 and gaps[0] < gaps[1] < gaps[2]


def test_a_diverging_lag_is_refused_in_one_line():
    with pytest.raises(ValueError, match=r"^lag:8: exact gradient ascent .* diverged"):
        tabular.behaviour_policy(
            problem(), jnp.zeros(2), tabular.Behaviour("lag", 8), step_length=1.0
        )


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("uniform", tabular.Behaviour("uniform")),
        ("mixture:0.2", tabular.Behaviour("mixture", 0.2)),
        ("lag:4", tabular.Behaviour("lag", 4)),
        ("lag:1e1", tabular.Behaviour("lag", 10)),
    ],
)
def test_behaviour_forms_parse(text, expected):
    assert tabular.parse_behaviour(text) == expected
    assert str(expected) == text.replace("1e1", "10")


@pytest.mark.parametrize("text", ["mixture:1.5", "mixture", "lag:-1", "lag:2.5", "lag:x", "old"])
def test_bad_behaviour_forms_are_refused_in_one_line(text):
    with pytest.raises(ValueError, match=rf"^expected uniform, mixture:EPS .* got '{text}'$"):
        tabular.parse_behaviour(text)
