"""The canon of gradient estimators on pgjax's tabular worlds, against the exact gradient.

A :class:`TabularProblem` is one of pgjax's small worlds (ShortCorridor,
AliasedGridworld, RockPaperScissors, OneStepMDP) with the linear softmax policy of
Silver, UCL RL course (2015), lecture 7 "Policy Gradient", over observation-action
features, π_θ(a|s) ∝ exp(φ(s, a)ᵀθ), φ(s, a) = e_a ⊗ o(s)
(:func:`pgjax.exact.observation_action_features`), so that aliased states share their
action probabilities. Its :func:`exact_gradient` is ∇J₁(θ) from :mod:`pgjax.exact`.

Episodes are sampled from the environment's own ``reset_env`` / ``step_env`` (the real
rewards, not their expectations), each run to ``max_steps`` with the steps after its end
masked; the state of every step is known as a row of the exact MDP, so true values
V^π and Q^π can serve as critics. A time-limit cut (an episode still running at
``max_steps``) is truncation: estimators with a critic bootstrap it from V(s_T); the
pure Monte-Carlo ones cannot, and are biased by the cut — choose ``max_steps`` long
enough that it is rare (for ShortCorridor at θ = 0 the probability of reaching 128
steps is 2·10⁻⁶).

:func:`estimators` builds the registry: every on-policy estimator shares one batch of
n episodes per repeat (a :class:`~pgjax.variance.Family`), the off-policy ones a batch
from the behavior policy, and ES and finite differences spend their n episodes on
their own evaluations. Each weight below multiplies ∇log π(aₜ|sₜ) = φ(sₜ, aₜ) −
Σ_b π(b|sₜ)φ(sₜ, b), summed over an episode's steps and averaged over its n episodes
(γᵗ Gₜ is unbiased for ∇J₁; see Sutton & Barto 2018, §13.3):

================================  =======================================================
``episode_return``                R(τ) on every step (no causality)
``reward_to_go``                  Gₜ, without γᵗ (biased when γ < 1)
``reward_to_go_gamma_t``          γᵗ Gₜ
``mean_baseline``                 γᵗ (Gₜ − b̄₋ᵢ), b̄₋ᵢ the mean of Gₜ over the steps of the
                                  *other* episodes (leave-one-out: unbiased)
``mean_baseline_batch``           γᵗ (Gₜ − b̄), b̄ the mean of Gₜ over the whole batch, the
                                  episode's own steps included (an O(1/n) bias)
``optimal_baseline``              (R(τ) − b*₋ᵢ) Σₜ ∇log πₜ with the whole-episode b* =
                                  E[‖Σₜ∇log πₜ‖² R(τ)] / E[‖Σₜ∇log πₜ‖²], exactly variance-
                                  optimal for ``episode_return``, fitted on the other
                                  episodes (leave-one-out: unbiased)
``optimal_baseline_batch``        the same, b* fitted on the whole batch (O(1/n) bias)
``rtg_optimal_baseline``          γᵗ (Gₜ − b₋ᵢ) with b = E[uᵀv] / E[‖v‖²], u = Σₜ γᵗ Gₜ ∇log πₜ,
                                  v = Σₜ γᵗ ∇log πₜ: the constant of least variance for
                                  ``reward_to_go_gamma_t`` (for ``reward_to_go`` too when
                                  γ = 1), fitted on the other episodes (leave-one-out)
``rtg_optimal_baseline_batch``    the same, b fitted on the whole batch (O(1/n) bias)
``true_v_baseline``               γᵗ (Gₜ − V^π(sₜ))
``learned_v_baseline``            γᵗ (Gₜ − V̂(oₜ)), V̂ the mean return per observation,
                                  cross-fitted on the other half of the batch (so still
                                  unbiased)
``n_step(n)``                     γᵗ Âₜ⁽ⁿ⁾ with the true V (n-step advantage)
``gae(λ)``                        γᵗ GAE(γ, λ) with the true V (λ = 0: the TD(0) actor-critic
                                  δ)
``gae(λ), learned V``             the same with V̂: biased for λ < 1, as an imperfect critic
                                  makes it
``qac_true_q``                    γᵗ Q^π(sₜ, aₜ)
``compatible_critic``             γᵗ ψₜᵀŵ ψₜ, ŵ the least-squares compatible critic fitted to
                                  Gₜ (on the batch: an O(1/n) bias)
``is_trajectory``                 behavior data, γᵗ ρ(τ) Gₜ with ρ(τ) = p_θ(τ)/p_μ(τ)
``is_per_decision``               behavior data, γᵗ Ĝₜ with per-decision ratios (Precup et
                                  al. 2000), Ĝₜ = Σ_{k≥t} γ^{k−t} ρ_{0:k} rₖ
``weighted_is``                   behavior data, γᵗ n w̃ᵢ Gₜ with w̃ᵢ = ρ(τᵢ)/Σⱼ ρ(τⱼ) (self-
                                  normalised, Sutton & Barto eq. 5.6): biased, consistent;
                                  at n = 1 it ignores the ratios
``truncated_is(c_bar)``           behavior data, ``is_per_decision`` with every ratio min(c̄,
                                  ρ): biased where c̄ binds, the expectation that of the
                                  on-policy formula under the measure min(c̄μ, π)
``vtrace(rho_bar,c_bar)``         behavior data, γᵗ Âₜ with Âₜ = :func:`pgjax.vtrace_advantages`'s
                                  pg_advantages (true V^π, λ = 1, ρ̄_pg = ρ̄, Espeholt et
                                  al. 2018): biased, as μ's states are weighted; its
                                  expectation is :func:`pgjax.exact.vtrace_expected_gradient`
                                  with the behaviour's discounted visits
``retrace(λ)``                    behavior data, γᵗ ρₜ (Q^ret_t − V^π(sₜ)): the Off-PAC
                                  actor (Degris, White & Sutton 2012; ACER's update without
                                  its truncation and bias correction) with
                                  :func:`pgjax.retrace`'s target on the true Q^π; expectation
                                  Σ_s η_μ(s) Σₐ π (Q^π − V^π) ∇log π: biased by μ's states
``es``                            ES on J(θ) = return of one episode, n antithetic
                                  evaluations
``finite_differences``            central differences, n/(2D) episodes per evaluation,
                                  common random numbers
================================  =======================================================

**The fitted constant baselines.** A constant fitted on the batch it is applied to
depends on each episode's own score, and biases the estimate by O(1/n) (Kool, van Hoof
& Welling 2019; :mod:`pgjax.estimators.advantages`). The default names fit it, for each
episode, on the n − 1 others (closed forms: each sum taken over the other episodes), which
is exactly unbiased at any n ≥ 2; the ``*_batch`` names keep the batch fit. Unbiasedness
is paid for in variance where n is small: b₋ᵢ is fitted on n − 1 episodes and no longer
cancels part of episode i's own noise as the batch fit does, so in mean squared error the
batch fit can be the better choice for small batches (measured variances:
``benchmarks/README.md``, section ``variance.py``). The two optimal constants answer
different questions (Greensmith, Bartlett & Baxter 2004): the
whole-episode b* minimises the variance of (R(τ) − b) Σₜ∇log πₜ, the reward-to-go b that
of Σₜ γᵗ ∇log πₜ (Gₜ − b) = u − b v, whose trace is E‖u‖² − 2b E[uᵀv] + b² E‖v‖² − ‖E u‖²
because E[v] = 0 (:func:`pgjax.reward_to_go_optimal_baseline`). On ShortCorridor at θ = 0
(the uniform policy) they are b* = −65/3 and b = −37/3, and the per-step formula
E[Σₜ‖∇log πₜ‖² Gₜ] / E[Σₜ‖∇log πₜ‖²] often used for reward-to-go gives −31/3, with a
larger variance than −37/3 (tests/variance/test_tabular.py derives all three).
:func:`fitted_baselines` returns the constants a batch fits.

**The behaviour policy** of the off-policy estimators (default uniform) is a table μ;
:func:`behaviour_policy` makes one from a :class:`Behaviour` (:func:`parse_behaviour`:
``uniform``, ``mixture:EPS`` for μ = (1 − ε)π + ε·uniform, or ``lag:K``: μ = π_θ and the
target K exact-gradient updates later, as an actor K updates behind its learner) and
reports the policy gap (:func:`policy_gap`: mean total variation, mean KL(π‖μ), the
largest π/μ). tests/variance/test_offpolicy.py checks every off-policy estimator's mean
against its exact expectation (numpy, and :func:`pgjax.exact.vtrace_expected_gradient`);
``benchmarks/offpolicy_variance.py`` draws their MSE against the lag.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

import pgjax
from pgjax import exact
from pgjax._batching import unbatched_under_vmap
from pgjax.variance._statistics import Family

if TYPE_CHECKING:
    from gymnax.environments import environment

    from pgjax.envs import SmallWorld

TRUNCATIONS = (1.0, 2.0)
VTRACE_LEVELS = ((1.0, 1.0), (2.0, 1.0), (math.inf, math.inf))
RETRACE_LAMBDAS = (0.5, 1.0)
LAG_STEP = 0.1  # how far the first of ``lag:K``'s exact-gradient updates moves θ
BLACK_BOX = ("es", "finite_differences")


class TabularProblem(NamedTuple):
    """A small world, its exact MDP and the softmax policy over its features."""

    env: SmallWorld  # or any environment with SmallWorld's tabular view
    env_params: environment.EnvParams
    mdp: exact.TabularMDP
    features: jax.Array  # [S, A, K] φ(s, a)
    max_steps: int

    @property
    def num_parameters(self) -> int:
        return self.features.shape[-1]

    def policy(self, theta: jax.Array) -> jax.Array:
        """π_θ[s, a]."""
        return exact.softmax_policy(self.features)(theta)


def tabular_problem(name: str, *, max_steps: int | None = None, **overrides: Any) -> TabularProblem:
    """The problem of the small world `name` (``pgjax.envs.make(name, **overrides)``).

    `max_steps` caps the episodes (default: the env's ``max_steps_in_episode``).
    """
    env, env_params = pgjax.envs.make(name, **overrides)
    if not hasattr(env, "tabular"):
        raise ValueError(
            f"tabular_problem: {name!r} has no exact MDP; use one of pgjax's "
            "small worlds (ShortCorridor, AliasedGridworld, RockPaperScissors, "
            "OneStepMDP)"
        )
    mdp = env.tabular(env_params)
    steps = int(env_params.max_steps_in_episode) if max_steps is None else int(max_steps)
    return TabularProblem(env, env_params, mdp, exact.observation_action_features(mdp), steps)


def exact_gradient(problem: TabularProblem, theta: jax.Array) -> jax.Array:
    """∇J₁(θ), the start-state objective's exact gradient."""
    return _exact_gradient(problem.mdp, problem.features, theta)


@jax.jit  # one program per world's shapes, kept across calls (a lambda per call recompiled)
def _exact_gradient(mdp: exact.TabularMDP, features: jax.Array, theta: jax.Array) -> jax.Array:
    return exact.theorem_gradient(mdp, exact.softmax_policy(features), theta)


class Episodes(NamedTuple):
    """n episodes, time-major ``[T, n]``; ``mask`` marks the steps of each episode."""

    states: jax.Array  # rows of the exact MDP
    actions: jax.Array
    rewards: jax.Array
    terminated: jax.Array
    truncated: jax.Array  # still running at the last step
    next_states: jax.Array
    mask: jax.Array


def sample_episodes(
    problem: TabularProblem, key: jax.Array, policy: jax.Array, num_episodes: int
) -> Episodes:
    """`num_episodes` episodes acting by the table `policy[s, a]`, run to ``max_steps``."""
    env, params = problem.env, problem.env_params
    reset_key, key = jax.random.split(key)
    _, state = jax.vmap(env.reset_env, in_axes=(0, None))(
        jax.random.split(reset_key, num_episodes), params
    )
    cumulative = jnp.cumsum(policy, axis=-1)[:, :-1]  # inverse-CDF sampling: one uniform

    def step(carry, step_key):
        state, alive = carry
        action_key, env_key = jax.random.split(step_key)
        s = jax.vmap(env.tabular_index)(state)
        u = jax.random.uniform(action_key, (num_episodes, 1))
        a = jnp.sum(u > cumulative[s], axis=-1).astype(jnp.int32)
        _, state, r, terminated, _ = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))(
            jax.random.split(env_key, num_episodes), state, a, params
        )
        record = (
            s,
            a,
            r.astype(jnp.float32),
            terminated,
            jax.vmap(env.tabular_index)(state),
            alive,
        )
        return (state, alive & ~terminated), record

    alive = jnp.ones(num_episodes, bool)
    (_, running), (s, a, r, term, s_next, mask) = jax.lax.scan(
        step, (state, alive), jax.random.split(key, problem.max_steps)
    )
    truncated = jnp.zeros_like(term).at[-1].set(running)
    return Episodes(s, a, r, term & mask, truncated, s_next, mask)


def fitted_baselines(
    problem: TabularProblem, theta: jax.Array, episodes: Episodes
) -> dict[str, jax.Array]:
    """The constant baselines the registry's estimators fit on a batch of `episodes`.

    ``{name: b}`` for ``mean_baseline``, ``optimal_baseline`` and ``rtg_optimal_baseline``
    (``[n]``: episode i's constant, fitted on the other episodes) and their ``*_batch``
    forms (a scalar fitted on all of them); see the module docstring for each formula.
    """
    return _Batch(problem, theta, episodes).baselines


def _visit_sums(index: jax.Array, values: jax.Array, size: int, axis=None) -> jax.Array:
    """Σ of `values` over the entries whose `index` is j, for each j < `size` (last axis).

    A product with the one-hot of `index` (shared by every estimator of a batch, so
    computed once): far cheaper than a ``[T, n, K]`` array of per-step scores.
    With `axis` (0: time), the sums are taken along it only.
    """
    one_hot = jax.nn.one_hot(index, size, dtype=values.dtype)
    if axis is None:
        return jnp.einsum("...j,...->j", one_hot, values)
    return jnp.einsum("tnj,tn->nj", one_hot, values)


class _Batch:
    """One batch of episodes and what the estimators share, each computed once, on use."""

    def __init__(self, problem: TabularProblem, theta, ep: Episodes):
        self.problem, self.theta, self.ep = problem, theta, ep
        self.gamma = problem.mdp.discount
        num_states, num_actions = problem.mdp.rewards.shape
        self.size = num_states * num_actions
        self.pair = ep.states * num_actions + ep.actions  # [T, n] the (s, a) of each step
        self.mask = ep.mask.astype(jnp.float32)
        self.flags: dict[str, Any] = dict(
            terminated=ep.terminated, truncated=ep.truncated, gamma=self.gamma
        )
        self.policy = problem.policy(theta)

    @functools.cached_property
    def score_table(self) -> jax.Array:
        """∇log π_θ(a|s) for every (s, a): ``[S·A, K]``."""
        num_states, num_actions = self.problem.mdp.rewards.shape
        states = jnp.repeat(jnp.arange(num_states), num_actions)
        actions = jnp.tile(jnp.arange(num_actions), num_states)
        return pgjax.softmax_linear_score(self.theta, self.problem.features[states], actions)

    def gradient(self, weights: jax.Array) -> jax.Array:
        """(1/n) Σᵢ Σₜ wₜᵢ ∇log π(aₜᵢ|sₜᵢ) over the valid steps."""
        sums = _visit_sums(self.pair, weights * self.mask, self.size)
        return sums @ self.score_table / self.ep.mask.shape[1]

    @functools.cached_property
    def gamma_t(self):
        return pgjax.discount_weights(**self.flags)

    @functools.cached_property
    def to_go(self):
        return pgjax.discounted_returns(self.ep.rewards, **self.flags)

    @functools.cached_property
    def whole(self):
        return pgjax.episode_returns(self.ep.rewards, **self.flags)

    @functools.cached_property
    def values(self):
        v = exact.state_values(self.problem.mdp, self.policy)
        return v[self.ep.states], v[self.ep.next_states]

    @functools.cached_property
    def learned_values(self):
        return _cross_fitted_values(self.problem, self.ep, self.to_go)

    @functools.cached_property
    def episode_scores(self) -> jax.Array:
        """Σₜ ∇log π(aₜ|sₜ) of each episode, ``[n, K]``."""
        counts = _visit_sums(self.pair, self.mask, self.size, axis=0)  # [n, S·A]
        return counts @ self.score_table

    @functools.cached_property
    def baselines(self) -> dict:
        """name -> the constant baseline that registry estimator uses: a scalar fitted on
        the batch (``*_batch``), or ``[n]``, episode i's fitted on the other episodes."""
        mask, to_go, returns = self.ep.mask, self.to_go, self.whole[0]
        step_scores = self.score_table[self.pair]  # [T, n, K]; masked steps weigh 0
        rtg = dict(scores=step_scores, returns=to_go, mask=mask, weights=self.gamma_t)
        return {
            "mean_baseline": pgjax.leave_one_out_mean_baseline(to_go, mask=mask),
            "mean_baseline_batch": pgjax.mean_baseline(to_go, mask=mask),
            "optimal_baseline": pgjax.leave_one_out_optimal_baseline(self.episode_scores, returns),
            "optimal_baseline_batch": pgjax.optimal_baseline(self.episode_scores, returns),
            "rtg_optimal_baseline": pgjax.leave_one_out_reward_to_go_optimal_baseline(**rtg),
            "rtg_optimal_baseline_batch": pgjax.reward_to_go_optimal_baseline(**rtg),
        }

    def reward_to_go_baseline_gradient(self, name: str) -> jax.Array:
        """γᵗ (Gₜ − b) with the constant b (or episode i's b) of `name`."""
        return self.gradient(self.gamma_t * (self.to_go - self.baselines[name]))

    def episode_baseline_gradient(self, name: str) -> jax.Array:
        """(R(τ) − b) Σₜ ∇log πₜ averaged over the episodes, b that of `name`."""
        returns = self.whole[0]
        return jnp.mean((returns - self.baselines[name])[:, None] * self.episode_scores, axis=0)

    def compatible_gradient(self):
        """γᵗ ψₜᵀŵ ψₜ with ŵ the least-squares fit of Gₜ on ψₜ. Every visit of (s, a) has
        the same ψ, so the fit on the per-pair mean return, weighted by visits, is the
        fit on all the steps."""
        visits = _visit_sums(self.pair, self.mask, self.size)
        returns = _visit_sums(self.pair, self.to_go * self.mask, self.size)
        mean_return = jnp.where(visits > 0, returns / jnp.maximum(visits, 1.0), 0.0)
        # one least-squares fit (an SVD) per repeat: a batched LAPACK kernel under the
        # repeats' vmap can deadlock XLA:CPU (pgjax/_batching.py)
        w = unbatched_under_vmap(_fit_compatible_critic)(self.score_table, mean_return, visits)
        q_hat = (self.score_table @ w)[self.pair]
        return self.gradient(self.gamma_t * q_hat)


def _fit_compatible_critic(scores: jax.Array, targets: jax.Array, weights: jax.Array):
    return pgjax.fit_compatible_critic(scores, targets, weights=weights)


def _cross_fitted_values(problem: TabularProblem, ep: Episodes, returns):
    """``(V̂(sₜ), V̂(sₜ₊₁))``: V̂(o) is the mean return-to-go of the steps showing
    observation o in the *other* half of the batch (0 where that half never saw it), so
    that a step's baseline never depends on its own episode."""
    observations = problem.mdp.observations.reshape(problem.mdp.observations.shape[0], -1)
    _, obs_index = jnp.unique(observations, axis=0, return_inverse=True, size=observations.shape[0])
    obs_index = obs_index.reshape(-1)
    o = obs_index[ep.states]  # [T, n]
    n = ep.mask.shape[1]
    second_half = jnp.broadcast_to(jnp.arange(n) >= n // 2, ep.mask.shape)
    count = obs_index.shape[0]

    def table(in_half):
        weight = (ep.mask & in_half).astype(returns.dtype)
        total = _visit_sums(o, weight * returns, count)
        visits = _visit_sums(o, weight, count)
        return jnp.where(visits > 0, total / jnp.maximum(visits, 1.0), 0.0)

    from_first, from_second = table(~second_half), table(second_half)

    def lookup(states):
        index = obs_index[states]
        return jnp.where(second_half, from_first[index], from_second[index])

    return lookup(ep.states), lookup(ep.next_states)


def _on_policy_rules(n_steps, lambdas) -> dict[str, Callable[[_Batch], jax.Array]]:
    """name -> the gradient of that estimator from a shared :class:`_Batch`."""

    def with_v(advantage_fn, learned: bool = False):
        """The rule of `advantage_fn` on the true V, or the learned V (cross-fitted)."""

        def rule(b: _Batch):
            values, next_values = b.learned_values if learned else b.values
            return b.gradient(b.gamma_t * advantage_fn(b, values, next_values))

        return rule

    def n_step(k):
        return lambda b, v, v_next: pgjax.n_step_advantages(b.ep.rewards, v, v_next, **b.flags, n=k)

    def gae(lam):
        return lambda b, v, v_next: pgjax.gae(b.ep.rewards, v, v_next, **b.flags, lambda_=lam)

    rules = {
        "episode_return": lambda b: b.gradient(b.whole),
        "reward_to_go": lambda b: b.gradient(b.to_go),
        "reward_to_go_gamma_t": lambda b: b.gradient(b.gamma_t * b.to_go),
        **{
            name: functools.partial(_Batch.reward_to_go_baseline_gradient, name=name)
            for name in ("mean_baseline", "mean_baseline_batch")
        },
        **{
            name: functools.partial(_Batch.episode_baseline_gradient, name=name)
            for name in ("optimal_baseline", "optimal_baseline_batch")
        },
        **{
            name: functools.partial(_Batch.reward_to_go_baseline_gradient, name=name)
            for name in ("rtg_optimal_baseline", "rtg_optimal_baseline_batch")
        },
        "true_v_baseline": lambda b: b.gradient(b.gamma_t * (b.to_go - b.values[0])),
        "learned_v_baseline": lambda b: b.gradient(b.gamma_t * (b.to_go - b.learned_values[0])),
        **{f"n_step({k})": with_v(n_step(k)) for k in n_steps},
        **{f"gae({lam:g})": with_v(gae(lam)) for lam in lambdas},
        **{
            f"gae({lam:g}), learned V": with_v(gae(lam), learned=True) for lam in lambdas if lam < 1
        },
        "qac_true_q": lambda b: b.gradient(
            b.gamma_t * exact.action_values(b.problem.mdp, b.policy)[b.ep.states, b.ep.actions]
        ),
        "compatible_critic": _Batch.compatible_gradient,
    }
    return rules


def _on_policy_family(problem: TabularProblem, rules: dict) -> Family:
    def estimate(key, theta, n):
        batch = _Batch(problem, theta, sample_episodes(problem, key, problem.policy(theta), n))
        return {name: rule(batch) for name, rule in rules.items()}

    return Family(estimate, tuple(rules))


def _off_policy_rules(
    truncations: Sequence[float],
    vtrace_levels: Sequence[tuple[float, float]],
    retrace_lambdas: Sequence[float],
) -> dict[str, Callable[[_OffPolicyBatch], jax.Array]]:
    """name -> the gradient of that off-policy estimator from a shared
    :class:`_OffPolicyBatch` (the formulas: the module docstring's table)."""

    def truncated(c_bar):
        return lambda b: b.gradient(b.gamma_t * b.per_decision_returns(c_bar))

    def vtrace(rho_bar, c_bar):
        def rule(b: _OffPolicyBatch):
            values, next_values = b.values
            advantages = pgjax.vtrace_advantages(
                b.log_pi, b.log_mu, b.ep.rewards, values, next_values,
                **b.flags, rho_bar=rho_bar, c_bar=c_bar, pg_rho_bar=rho_bar,
            ).pg_advantages  # fmt: skip
            return b.gradient(b.gamma_t * advantages)

        return rule

    def retrace(lam):
        def rule(b: _OffPolicyBatch):
            q = exact.action_values(b.problem.mdp, b.policy)
            ep = b.ep
            targets = pgjax.retrace(
                b.log_pi, b.log_mu, ep.rewards, q[ep.states, ep.actions], q[ep.next_states],
                b.policy[ep.next_states], **b.flags, lambda_=lam,
            )  # fmt: skip
            ratios = jnp.exp(b.log_pi - b.log_mu)
            return b.gradient(b.gamma_t * ratios * (targets - b.values[0]))

        return rule

    return {
        "is_trajectory": lambda b: b.gradient(b.gamma_t * b.trajectory_ratios * b.to_go),
        "is_per_decision": lambda b: b.gradient(b.gamma_t * b.per_decision_returns(math.inf)),
        "weighted_is": lambda b: b.gradient(b.gamma_t * b.normalized_ratios * b.to_go),
        **{f"truncated_is({c:g})": truncated(c) for c in truncations},
        **{f"vtrace({r:g},{c:g})": vtrace(r, c) for r, c in vtrace_levels},
        **{f"retrace({lam:g})": retrace(lam) for lam in retrace_lambdas},
    }


OFF_POLICY = tuple(_off_policy_rules(TRUNCATIONS, VTRACE_LEVELS, RETRACE_LAMBDAS))


class _OffPolicyBatch(_Batch):
    """A batch of episodes of the behaviour μ, for estimators of π_θ's gradient."""

    def __init__(self, problem: TabularProblem, theta, ep: Episodes, behavior: jax.Array):
        super().__init__(problem, theta, ep)
        self.log_pi = jnp.log(self.policy)[ep.states, ep.actions]
        self.log_mu = jnp.log(behavior)[ep.states, ep.actions]

    @functools.cached_property
    def trajectory_ratios(self) -> jax.Array:
        return pgjax.trajectory_ratios(
            self.log_pi, self.log_mu, terminated=self.ep.terminated, truncated=self.ep.truncated
        )

    @functools.cached_property
    def normalized_ratios(self) -> jax.Array:
        """``[n]`` n·ρ(τᵢ)/Σⱼ ρ(τⱼ): self-normalised weights, scaled by n as
        :meth:`gradient` divides by n. Step 0 of every column is its real episode's."""
        log_rho = pgjax.trajectory_ratios(
            self.log_pi,
            self.log_mu,
            terminated=self.ep.terminated,
            truncated=self.ep.truncated,
            log=True,
        )
        return self.ep.mask.shape[1] * pgjax.self_normalized_weights(log_rho[0])

    def per_decision_returns(self, c_bar: float) -> jax.Array:
        """Ĝₜ with every ratio truncated at c̄ (∞: untruncated, Precup et al. 2000)."""
        # per-decision returns of the ratios min(c̄, π/μ): those of the table min(c̄μ, π),
        # passed as its log-probabilities
        log_truncated = (
            self.log_pi
            if c_bar == math.inf
            else self.log_mu + jnp.minimum(self.log_pi - self.log_mu, math.log(c_bar))
        )
        ep = self.ep
        return pgjax.per_decision_returns(
            log_truncated, self.log_mu, ep.rewards,
            terminated=ep.terminated, truncated=ep.truncated, gamma=self.gamma,
        )  # fmt: skip


def _off_policy_family(problem: TabularProblem, behavior, rules: dict) -> Family:
    """The estimators of `rules` on one batch of behaviour episodes per repeat.

    `behavior` is the table μ ``[S, A]``."""

    def estimate(key, theta, n):
        episodes = sample_episodes(problem, key, behavior, n)
        batch = _OffPolicyBatch(problem, theta, episodes, behavior)
        return {name: rule(batch) for name, rule in rules.items()}

    return Family(estimate, tuple(rules))


def _episode_return(problem: TabularProblem) -> Callable:
    """J(key, θ): the discounted return of one episode under π_θ."""
    gamma = problem.mdp.discount

    def objective(key, theta):
        ep = sample_episodes(problem, key, problem.policy(theta), 1)
        weights = (
            pgjax.discount_weights(terminated=ep.terminated, truncated=ep.truncated, gamma=gamma)
            * ep.mask
        )
        return jnp.sum(weights * ep.rewards)

    return objective


def estimators(
    problem: TabularProblem,
    names: Iterable[str] | None = None,
    *,
    n_steps: Sequence[int] = (1, 4, 16),
    lambdas: Sequence[float] = (0.0, 0.5, 0.9, 1.0),
    behavior: jax.Array | None = None,
    truncations: Sequence[float] = TRUNCATIONS,
    vtrace_levels: Sequence[tuple[float, float]] = VTRACE_LEVELS,
    retrace_lambdas: Sequence[float] = RETRACE_LAMBDAS,
    es_sigma: float = 0.5,
    fd_epsilon: float = 0.5,
) -> dict[str, Callable | Family]:
    """The registry for :func:`pgjax.variance.compare`: families and single estimators.

    Args:
      problem: a :class:`TabularProblem`.
      names: the estimators wanted (default: all of :func:`names`); the on-policy ones
        share one batch per repeat, the off-policy ones another, of the behaviour's.
      n_steps, lambdas: the n-step and GAE(λ) variants.
      behavior: the behavior policy table ``[S, A]`` of the off-policy estimators
        (default uniform; :func:`behaviour_policy` makes one from a :class:`Behaviour`).
      truncations: the c̄ of the ``truncated_is(c̄)`` variants.
      vtrace_levels: the (ρ̄, c̄) of the ``vtrace(ρ̄,c̄)`` variants.
      retrace_lambdas: the λ of the ``retrace(λ)`` variants.
      es_sigma, fd_epsilon: the ES perturbation scale and the finite-difference step.

    Raises:
      ValueError: an unknown name.
    """
    on_policy = _on_policy_rules(n_steps, lambdas)
    off_policy = _off_policy_rules(truncations, vtrace_levels, retrace_lambdas)
    available = [*on_policy, *off_policy, *BLACK_BOX]
    names = available if names is None else list(names)
    unknown = [name for name in names if name not in available]
    if unknown:
        raise ValueError(f"estimators: unknown {unknown}; choose from {available}")
    num_states, num_actions = problem.mdp.rewards.shape
    if behavior is None:
        behavior = jnp.full((num_states, num_actions), 1.0 / num_actions)
    objective = _episode_return(problem)
    dim = problem.num_parameters

    def es(key, theta, n):
        pairs = max(1, n // 2)
        return pgjax.es_gradient(
            key, objective, theta, sigma=es_sigma, num_samples=2 * pairs, common_random_numbers=True
        )[0]

    def finite_differences(key, theta, n):
        per_point = max(1, n // (2 * dim))

        def averaged(k, th):
            return jnp.mean(
                jax.vmap(objective, in_axes=(0, None))(jax.random.split(k, per_point), th)
            )

        return pgjax.finite_difference_gradient(key, averaged, theta, epsilon=fd_epsilon)

    out: dict[str, Callable | Family] = {}
    chosen = {name: rule for name, rule in on_policy.items() if name in names}
    if chosen:
        out["on_policy"] = _on_policy_family(problem, chosen)
    off_chosen = {name: rule for name, rule in off_policy.items() if name in names}
    if off_chosen:
        out["off_policy"] = _off_policy_family(problem, behavior, off_chosen)
    for name, fn in (("es", es), ("finite_differences", finite_differences)):
        if name in names:
            out[name] = fn
    return out


def names(
    n_steps: Sequence[int] = (1, 4, 16), lambdas: Sequence[float] = (0.0, 0.5, 0.9, 1.0)
) -> list[str]:
    """Every estimator name of the registry with these variants (and the default
    off-policy ones, :data:`OFF_POLICY`)."""
    return [*_on_policy_rules(n_steps, lambdas), *OFF_POLICY, *BLACK_BOX]


# ------------------------------------------------------------- the behaviour policy


class Behaviour(NamedTuple):
    """How the off-policy estimators' behaviour μ is made from the point θ.

    ``uniform``: μ(a|s) = 1/A (``amount`` unused); ``mixture``: μ = (1 − ε)π_θ + ε/A
    with ε = ``amount``; ``lag``: μ = π_θ and the target is the policy K = ``amount``
    exact-gradient updates later (:func:`lagged_target`), so that the data lag K updates
    behind the learner, as an actor's do.
    """

    kind: str
    amount: float = 0.0

    def __str__(self) -> str:
        if self.kind == "uniform":
            return "uniform"
        return f"{self.kind}:{self.amount:g}"


BEHAVIOUR_FORMS = "uniform, mixture:EPS (EPS in [0, 1]) or lag:K (K an int ≥ 0)"


def parse_behaviour(text: str) -> Behaviour:
    """A :class:`Behaviour` from ``uniform``, ``mixture:EPS`` or ``lag:K``.

    Raises:
      ValueError: one line naming the form expected.
    """
    kind, _, amount = text.partition(":")
    kind = kind.strip()
    try:
        value = float(amount)
    except ValueError:
        value = math.nan
    if kind == "uniform" and not amount:
        return Behaviour("uniform")
    if kind == "mixture" and 0.0 <= value <= 1.0:
        return Behaviour("mixture", value)
    if kind == "lag" and value >= 0 and value.is_integer():
        return Behaviour("lag", int(value))
    raise ValueError(f"expected {BEHAVIOUR_FORMS}, got {text!r}")


@jax.jit
def _ascend(mdp: exact.TabularMDP, features: jax.Array, theta, updates, step_size):
    def update(_, th):
        return th + step_size * exact.theorem_gradient(mdp, exact.softmax_policy(features), th)

    return jax.lax.fori_loop(0, updates, update, theta)


def lagged_target(
    problem: TabularProblem, theta: jax.Array, updates: int, *, step_length: float = LAG_STEP
) -> jax.Array:
    """θ after `updates` steps of exact gradient ascent θ ← θ + α ∇J₁(θ) from `theta`:
    the learner's parameters when an actor acting with `theta` lags `updates` behind.

    The step size is fixed along the run, α = `step_length` / ‖∇J₁(θ₀)‖ (the first
    update moves θ by `step_length`), so that a lag means the same on worlds whose
    gradients differ in scale by orders of magnitude (ShortCorridor's and
    AliasedGridworld's by about 100).
    """
    theta = jnp.asarray(theta, jnp.float32)
    start = jnp.linalg.norm(exact_gradient(problem, theta))
    step_size = step_length / jnp.maximum(start, 1e-6)
    return _ascend(problem.mdp, problem.features, theta, updates, step_size)


class BehaviourSetup(NamedTuple):
    """The target point θ, the behaviour table μ and how far apart π_θ and μ are."""

    theta: jax.Array
    behavior: jax.Array  # [S, A]
    gap: dict[str, float]


def behaviour_policy(
    problem: TabularProblem,
    theta: jax.Array,
    behaviour: Behaviour,
    *,
    step_length: float = LAG_STEP,
) -> BehaviourSetup:
    """The target θ and the behaviour μ of `behaviour` at the point `theta`.

    ``lag:K`` makes `theta` the behaviour's parameters and the target
    :func:`lagged_target`; the other forms keep `theta` as the target.

    Raises:
      ValueError: ``lag:K``'s gradient ascent diverged (ShortCorridor's return falls
        without bound as π turns deterministic, and large steps get there).
    """
    num_states, num_actions = problem.mdp.rewards.shape
    uniform = jnp.full((num_states, num_actions), 1.0 / num_actions)
    if behaviour.kind == "lag":
        target = lagged_target(problem, theta, int(behaviour.amount), step_length=step_length)
        if not bool(jnp.all(jnp.isfinite(problem.policy(target)))):
            raise ValueError(
                f"{behaviour}: exact gradient ascent with a first step of length "
                f"{step_length:g} diverged from this θ; choose a smaller lag or step length"
            )
        behavior = problem.policy(theta)
    else:
        target = theta
        epsilon = 1.0 if behaviour.kind == "uniform" else behaviour.amount
        behavior = (1.0 - epsilon) * problem.policy(theta) + epsilon * uniform
    return BehaviourSetup(target, behavior, policy_gap(problem, problem.policy(target), behavior))


def policy_gap(problem: TabularProblem, target: jax.Array, behavior: jax.Array) -> dict[str, float]:
    """How far the target π is from the behaviour μ, over the non-terminal states:

    ``mean_tv`` the mean of ½ Σₐ abs(π − μ), ``mean_kl`` the mean of KL(π ‖ μ) =
    Σₐ π log(π/μ), ``max_ratio`` the largest π/μ (the ratio truncations clip).
    """
    live = ~problem.mdp.terminal
    tv = 0.5 * jnp.sum(jnp.abs(target - behavior), axis=-1)
    kl = jnp.sum(target * (jnp.log(target) - jnp.log(behavior)), axis=-1)
    ratio = jnp.max(target / behavior, axis=-1)
    return {
        "mean_tv": float(jnp.mean(tv[live])),
        "mean_kl": float(jnp.mean(kl[live])),
        "max_ratio": float(jnp.max(ratio[live])),
    }
