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
from pgjax import exact, variance
from pgjax.variance import tabular

Z = 5.0
UNBIASED = [
    "episode_return",
    "reward_to_go_gamma_t",
    "mean_baseline",
    "optimal_baseline",
    "rtg_optimal_baseline",
    "true_v_baseline",
    "learned_v_baseline",
    "n_step(1)",
    "n_step(4)",
    "gae(0)",
    "gae(0.5)",
    "gae(1)",
    "qac_true_q",
    "is_trajectory",
    "is_per_decision",
]
# fitted on the batch they weigh: consistent, with a bias of order 1/n
BATCH_FITTED = [
    "mean_baseline_batch",
    "optimal_baseline_batch",
    "rtg_optimal_baseline_batch",
    "compatible_critic",
]
CROSS_FITTED = {
    "mean_baseline": "mean_baseline_batch",
    "optimal_baseline": "optimal_baseline_batch",
    "rtg_optimal_baseline": "rtg_optimal_baseline_batch",
}
BIASED = ["reward_to_go", "gae(0), learned V", "gae(0.5), learned V", "es"]


def _theta(problem):
    return jax.random.normal(jax.random.key(5), (problem.num_parameters,)) * 0.3


@functools.cache
def gridworld_report():
    # γ = 0.9: the γᵗ factor matters; episodes end within 64 steps but for ~1e-4 of them
    problem = tabular.tabular_problem("AliasedGridworld", max_steps=64)
    theta = _theta(problem)
    chosen = UNBIASED + BATCH_FITTED + BIASED
    return variance.compare(
        tabular.estimators(problem, chosen, n_steps=(1, 4), lambdas=(0.0, 0.5, 1.0)),
        theta,
        num_samples=50,
        repeats=2000,
        key=jax.random.key(0),
        reference=tabular.exact_gradient(problem, theta),
    )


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
    report = variance.compare(
        tabular.estimators(problem, names, lambdas=(0.5,)),
        theta,
        num_samples=20,
        repeats=2000,
        key=jax.random.key(1),
        reference=tabular.exact_gradient(problem, theta),
    )
    for name in names:
        assert _max_z(report[name]) <= Z, name
    assert report["is_per_decision"]["trace"][0] < report["is_trajectory"]["trace"][0]


def test_variance_is_a_quadratic_in_a_constant_baseline_minimal_at_b_star():
    # whole-episode estimator ĝ(b) = (R(τ) − b)·Σₜ∇log π: over one set of episodes its
    # covariance trace is exactly quadratic in b, and b* = E[‖S‖²R]/E[‖S‖²] minimises it
    problem = tabular.tabular_problem("ShortCorridor", max_steps=128)
    theta = jnp.array([-0.4, 0.3])

    @jax.jit  # one program: the scores and returns eagerly were ~45 op-by-op compiles
    def episodes(key):
        ep = tabular.sample_episodes(problem, key, problem.policy(theta), 20_000)
        scores = pgjax.softmax_linear_score(theta, problem.features[ep.states], ep.actions)
        flags = dict(terminated=ep.terminated, truncated=ep.truncated, gamma=1.0)
        return jnp.sum(scores * ep.mask[..., None], axis=0), pgjax.episode_returns(
            ep.rewards, **flags
        )[0]

    episode_scores, returns = (np.asarray(x, np.float64) for x in episodes(jax.random.key(2)))
    grid = np.linspace(-30.0, 10.0, 81)
    traces = np.array([np.trace(np.cov(((returns - b)[:, None] * episode_scores).T)) for b in grid])
    second_differences = np.diff(traces, 2)
    np.testing.assert_allclose(second_differences, second_differences[0], rtol=1e-6)
    b_star = float(
        jax.jit(pgjax.optimal_baseline)(
            jnp.asarray(episode_scores, jnp.float32), jnp.asarray(returns, jnp.float32)
        )
    )
    assert abs(grid[np.argmin(traces)] - b_star) <= grid[1] - grid[0]
    assert np.min(traces) < 0.5 * traces[np.argmin(np.abs(grid))]  # b = 0 is far worse


# ------------------------------------------------- fitted constant baselines, cross-fitted
#
# ShortCorridor at θ = 0 (p = π(RIGHT) = 1/2): ∇log π(a) = σₐ e with e = (½, −½),
# σ_LEFT = +1, σ_RIGHT = −1, so ‖∇log π‖² = ½ at every step; rewards −1, γ = 1.
# Expected remaining lengths m(s) = E[T | s] solve m = 1 + P_π m: m = (12, 10, 6); second
# moments m₂ = 2m − 1 + P_π m₂: m₂ = (236, 190, 106). Hence V = −m = (−12, −10, −6),
# Q(0, ·) = (−13, −11), Q(1, ·) = (−7, −13), Q(2, ·) = (−11, −1) (LEFT, RIGHT), and
#
# - per-step formula E[Σₜ‖∇log πₜ‖² Gₜ] / E[Σₜ‖∇log πₜ‖²] = E[Σₜ Gₜ] / E[T]
#   = −E[T(T + 1)/2] / E[T] = −(236 + 12) / 24 = −31/3; with ‖∇log π‖² constant it is
#   also the limit of the batch mean of Gₜ (``mean_baseline``);
# - reward-to-go optimum E[uᵀv] / E[‖v‖²] (u = Σₜ Gₜ∇log πₜ, v = Σₜ ∇log πₜ), from the
#   recursions of _exact_constants below, all vectors multiples of e (eᵀe = ½):
#   c = E‖v‖² = ½m = (6, 5, 3); ∇V = h = (−4, −2, −6)e; x = E[uᵀv] solves
#   x = s + P_π x with s(s) = Σₐ ½[½Q(s, a) + σₐ h(s′)] = (−7, −6, −4): x = (−74, −60, −34),
#   so b = −74/6 = −37/3;
# - whole-episode optimum E[‖v‖² R] / E[‖v‖²]: z = E[‖v‖²R] solves z = s + P_π z with
#   s(s) = Σₐ ½[½Q + σₐ k(s′) − c(s′)], k = ∇V: s = (−12.5, −10.5, −6.5), z = (−130, −105,
#   −59), b* = −130/6 = −65/3.
#
# The tabular worlds' time limit (128 here) shifts these by < 3·10⁻⁴ (an exact dynamic
# programme over the 128 steps gives −12.33304 for −37/3), far below the tolerances.
PER_STEP_B, RTG_B, WHOLE_B = -31 / 3, -37 / 3, -65 / 3
E_V_SQUARED = 6.0  # E‖v‖² at θ = 0, above


@jax.jit  # one program for π_θ (problem.policy's), not op-by-op dispatch
def _policy(features, theta):
    return exact.softmax_policy(features)(theta)


def _score_table(problem, theta):
    """∇log π_θ(a|s) for every (s, a), ``[S, A, K]``, in float64 numpy."""
    pi = np.asarray(_policy(problem.features, theta), np.float64)
    features = np.asarray(problem.features, np.float64)
    return features - np.einsum("sa,sak->sk", pi, features)[:, None, :]


def _exact_constants(problem, theta) -> dict:
    """The limits of the three fitted constants, by linear solves in float64 numpy.

    For rewards r(s, a) and deterministic-or-not transitions P, with x = D(source + κ P_π x)
    solved as (I − κ D P_π) x = D source (D zeroes terminal states), and u, v as in the
    registry (v = Σₜ γᵗψₜ for reward-to-go, Σₜ ψₜ for the whole episode):
    c = E‖v‖², ∇V = E[u] and h = E[G₀ v] (vectors per state), x = E[uᵀv], from
    uᵀv = G₀‖ψ₀‖² + γG₀ψ₀ᵀv′ + γψ₀ᵀu′ + γ²u′ᵀv′ and E[v′ | s′] = 0.
    """
    mdp = problem.mdp
    gamma = float(mdp.discount)
    live = ~np.asarray(mdp.terminal)
    transitions = np.asarray(mdp.transitions, np.float64) * live[None, None, :]
    rewards = np.asarray(mdp.rewards, np.float64)
    start = np.asarray(mdp.start, np.float64)
    pi = np.asarray(_policy(problem.features, theta), np.float64)
    psi = _score_table(problem, theta)
    chain = np.einsum("sa,sat->st", pi, transitions)

    def solve(source, kappa):
        matrix = np.eye(len(start)) - kappa * live[:, None] * chain
        return np.linalg.solve(matrix, (live * source.T).T)

    def ahead(x):  # (P x)(s, a)
        return np.einsum("sat,t...->sa...", transitions, x)

    def on_policy(x):  # Σₐ π(a|s) x(s, a)
        return np.einsum("sa,sa...->s...", pi, x)

    values = solve(on_policy(rewards), gamma)
    q = rewards + gamma * ahead(values)
    norms = np.sum(psi**2, axis=-1)
    grad_v = solve(on_policy(psi * q[..., None]), gamma)
    h = solve(on_policy(psi * q[..., None]), gamma**2)
    c = solve(on_policy(norms), gamma**2)
    x = solve(
        on_policy(
            norms * q
            + gamma**2 * np.sum(psi * ahead(h), -1)
            + gamma * np.sum(psi * ahead(grad_v), -1)
        ),
        gamma**2,
    )
    c_plain = solve(on_policy(norms), 1.0)
    z = solve(
        on_policy(
            norms * q + 2 * gamma * np.sum(psi * ahead(grad_v), -1) + rewards * ahead(c_plain)
        ),
        gamma,
    )
    visits = np.linalg.solve((np.eye(len(start)) - live[:, None] * chain).T, start) * live
    return {
        "mean_baseline": visits @ values / visits.sum(),
        "per_step": visits @ on_policy(norms * q) / (visits @ on_policy(norms)),
        "rtg_optimal_baseline": start @ x / (start @ c),
        "optimal_baseline": start @ z / (start @ c_plain),
        "E_v_squared": start @ c,
    }


def _episode_terms(problem, theta, ep) -> dict:
    """Per episode i, the numerator and denominator terms (aᵢ, cᵢ) whose sums' ratio each
    batch-fitted constant is, in float64 numpy from the episodes' own arrays."""
    gamma = float(problem.mdp.discount)
    mask = np.asarray(ep.mask, np.float64)
    rewards = np.asarray(ep.rewards, np.float64) * mask
    to_go = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1])
    for t in reversed(range(rewards.shape[0])):
        running = (rewards[t] + gamma * running) * mask[t]
        to_go[t] = running
    weights = gamma ** np.arange(rewards.shape[0])[:, None] * mask
    psi = _score_table(problem, theta)[np.asarray(ep.states), np.asarray(ep.actions)]
    u = np.einsum("tn,tnk->nk", weights * to_go, psi)
    v = np.einsum("tn,tnk->nk", weights, psi)
    whole_v = np.einsum("tn,tnk->nk", mask, psi)
    returns = to_go[0]
    return {
        "mean_baseline": (np.sum(to_go * mask, 0), np.sum(mask, 0)),
        "rtg_optimal_baseline": (np.sum(u * v, 1), np.sum(v * v, 1)),
        "optimal_baseline": (np.sum(whole_v**2, 1) * returns, np.sum(whole_v**2, 1)),
    }


def test_exact_constants_at_theta_zero_are_the_derived_fractions():
    problem = tabular.tabular_problem("ShortCorridor", max_steps=128)
    exact = _exact_constants(problem, jnp.zeros(2))
    np.testing.assert_allclose(exact["per_step"], PER_STEP_B, rtol=1e-12)
    np.testing.assert_allclose(exact["mean_baseline"], PER_STEP_B, rtol=1e-12)
    np.testing.assert_allclose(exact["rtg_optimal_baseline"], RTG_B, rtol=1e-12)
    np.testing.assert_allclose(exact["optimal_baseline"], WHOLE_B, rtol=1e-12)
    np.testing.assert_allclose(exact["E_v_squared"], E_V_SQUARED, rtol=1e-12)


@pytest.mark.parametrize("name", ["mean_baseline", "optimal_baseline", "rtg_optimal_baseline"])
def test_fitted_constants_converge_to_their_exact_values(name):
    # one batch of 40 000 episodes: the batch fit is Σaᵢ / Σcᵢ, whose standard error is
    # the delta method's std(aᵢ − b̂cᵢ) / (√n · mean cᵢ)
    problem, theta = _corridor_at_zero()
    ep, fitted = _large_batch()
    exact = _exact_constants(problem, theta)[name]
    a, c = _episode_terms(problem, theta, ep)[name]
    b_hat = a.sum() / c.sum()
    se = np.std(a - b_hat * c, ddof=1) / (np.sqrt(len(a)) * c.mean())
    np.testing.assert_allclose(fitted[f"{name}_batch"], b_hat, rtol=1e-4)  # the same fit
    assert abs(b_hat - exact) <= Z * se, (name, b_hat, exact, se)
    loo = np.asarray(fitted[name])
    assert loo.shape == (len(a),)
    assert abs(loo.mean() - exact) <= Z * se
    np.testing.assert_allclose(loo, (a.sum() - a) / (c.sum() - c), rtol=1e-3)
    if name == "rtg_optimal_baseline":  # precise enough to tell −37/3 from −31/3
        assert Z * se < abs(RTG_B - PER_STEP_B) / 2


@functools.cache
def _corridor_at_zero():
    return tabular.tabular_problem("ShortCorridor", max_steps=128), jnp.zeros(2)


@functools.cache
def _large_batch():
    problem, theta = _corridor_at_zero()

    @jax.jit
    def run(key):
        ep = tabular.sample_episodes(problem, key, problem.policy(theta), 40_000)
        return ep, tabular.fitted_baselines(problem, theta, ep)

    return run(jax.random.key(11))


def test_cross_fitted_baselines_are_unbiased_where_the_batch_fit_is_not():
    # n = 5 episodes: the batch fits' O(1/n) bias stands out by many standard errors, the
    # leave-one-out fits' mean is the exact gradient within 3 of them
    problem, theta = _corridor_at_zero()
    names = [*CROSS_FITTED, *CROSS_FITTED.values()]
    report = variance.compare(
        tabular.estimators(problem, names),
        theta,
        num_samples=5,
        repeats=20_000,
        key=jax.random.key(4),
        bootstrap=10,
        reference=tabular.exact_gradient(problem, theta),
    )
    for cross_fitted, batch_fitted in CROSS_FITTED.items():
        assert _max_z(report[cross_fitted]) <= 3.0, cross_fitted
        assert _max_z(report[batch_fitted]) > Z, batch_fitted


def _fixed_rtg_baselines(problem, constants: dict):
    """{name: Σₜ γᵗ∇log πₜ(Gₜ − b) averaged over n episodes} for fixed constants b, all
    from the same episodes; θ is ``{name: θ}`` so that the pytree holds every estimate."""
    gamma = problem.mdp.discount

    def estimate(key, params, n):
        theta = next(iter(params.values()))
        ep = tabular.sample_episodes(problem, key, problem.policy(theta), n)
        scores = pgjax.softmax_linear_score(theta, problem.features[ep.states], ep.actions)
        flags = dict(terminated=ep.terminated, truncated=ep.truncated, gamma=gamma)
        to_go = pgjax.discounted_returns(ep.rewards, **flags)
        weights = pgjax.discount_weights(**flags) * ep.mask
        return {
            name: jnp.sum(scores * (weights * (to_go - b))[..., None], axis=(0, 1)) / n
            for name, b in constants.items()
        }

    return estimate


def test_the_reward_to_go_optimum_has_less_variance_than_the_per_step_constant():
    # tr Cov[u − bv] = E‖u‖² − 2bE[uᵀv] + b²E‖v‖² − ‖E u‖², so at one episode per estimate
    # tr(−31/3) − tr(−37/3) = E‖v‖² (−31/3 + 37/3)² = 6 · 2² = 24 exactly. Both estimators
    # from the same episodes (variance.compare's two steps, estimate_repeats and
    # statistics, so that the paired differences of the repeats are at hand): their
    # standard error sets the margin.
    problem, theta = _corridor_at_zero()
    constants = {"per_step": PER_STEP_B, "rtg_optimal": RTG_B}
    params = {name: theta for name in constants}
    repeats = 40_000
    flat = np.asarray(
        variance.estimate_repeats(
            _fixed_rtg_baselines(problem, constants), params, 1, repeats, jax.random.key(6)
        )
    )
    squares, traces = {}, {}
    for i, name in enumerate(sorted(constants)):  # ravel order: sorted keys
        g = flat[:, 2 * i : 2 * i + 2]
        stats = variance.statistics(g, bootstrap=10)
        traces[name] = float(stats["trace"])
        g = g.astype(np.float64)
        squares[name] = np.sum((g - g.mean(0)) ** 2, axis=1) * repeats / (repeats - 1)
        np.testing.assert_allclose(squares[name].mean(), traces[name], rtol=1e-4)
    difference = squares["per_step"] - squares["rtg_optimal"]
    se = np.std(difference, ddof=1) / np.sqrt(repeats)
    assert traces["per_step"] - traces["rtg_optimal"] > Z * se, (traces, se)
    exact_gap = E_V_SQUARED * (PER_STEP_B - RTG_B) ** 2
    assert abs(difference.mean() - exact_gap) <= Z * se, (difference.mean(), se)


def test_the_registry_applies_the_constants_it_fits():
    # γ = 0.9: the γᵗ weights of the reward-to-go forms matter; one batch, by hand
    problem = tabular.tabular_problem("AliasedGridworld", max_steps=64)
    theta = _theta(problem)
    names = [*CROSS_FITTED, *CROSS_FITTED.values()]
    key, n = jax.random.key(8), 50
    family = tabular.estimators(problem, names)["on_policy"]

    @jax.jit
    def run(key):
        ep = tabular.sample_episodes(problem, key, problem.policy(theta), n)
        return (family.estimate(key, theta, n), ep, tabular.fitted_baselines(problem, theta, ep))

    got, ep, fitted = run(key)
    gamma = float(problem.mdp.discount)
    mask = np.asarray(ep.mask, np.float64)
    psi = _score_table(problem, theta)[np.asarray(ep.states), np.asarray(ep.actions)]
    rewards = np.asarray(ep.rewards, np.float64) * mask
    to_go = np.flip(np.cumsum(np.flip(rewards * gamma ** np.arange(64)[:, None], 0), 0), 0)
    to_go = to_go / gamma ** np.arange(64)[:, None] * mask
    weights = gamma ** np.arange(64)[:, None] * mask
    for name in names:
        b = np.asarray(fitted[name], np.float64)
        if name.startswith("optimal"):
            expected = np.mean((to_go[0] - b)[:, None] * np.einsum("tn,tnk->nk", mask, psi), 0)
        else:
            expected = np.einsum("tn,tnk->k", weights * (to_go - b), psi) / n
        np.testing.assert_allclose(got[name], expected, rtol=1e-4, atol=1e-5, err_msg=name)


def test_unknown_estimator_names_are_refused_with_the_choices():
    problem = tabular.tabular_problem("ShortCorridor")
    with pytest.raises(ValueError, match="choose from"):
        tabular.estimators(problem, ["reward_to_go", "gae(0.77)"])


def test_worlds_without_an_exact_mdp_are_refused():
    with pytest.raises(ValueError, match="no exact MDP"):
        tabular.tabular_problem("CartPole-v1")
