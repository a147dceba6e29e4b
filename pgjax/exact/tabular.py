"""Exact values, visitation distributions, objectives and policy gradients of tabular MDPs.

The ground truth that sampled estimators are compared against. An MDP is a
:class:`TabularMDP` of arrays; a policy is a table ``policy[s, a]`` = π(a|s) (rows sum to
1; a terminal state's row is never used), or, for gradients, a differentiable function
θ ↦ π_θ[s, a] such as :func:`softmax_policy`. Everything is a linear solve, so it is
exact up to rounding, and jit-, vmap- and grad-safe (it needs jax alone).

A bad argument is a :class:`pgjax.InputError` (a ValueError and a TypeError) whose
one-line message names the function and the argument, e.g.
``pgjax.exact.state_values: `policy` must be π[s, a] shaped [S, A] = (6, 3), got (6, 2)``.
Shapes and dtypes are checked at trace time, under ``jit`` too; values (γ in [0, 1],
policy rows that are distributions) whenever they are concrete.

Notation: P_π[s, s'] = Σₐ π(a | s) P(s' | s, a), r_π[s] = Σₐ π(a | s) r(s, a), μ the start
distribution, D = diag(1 − terminal), γ the discount.

**Episodic problems.** Terminal states are absorbing and worth 0 whatever their rows of
P and r hold, so the values solve V = D(r_π + γ P_π V), i.e. (I − γ D P_π) V = D r_π. With
γ = 1 this needs the policy to terminate with probability 1 from every state (a policy
that can loop forever has no finite value; the solve then returns inf or nan).

**Continuing problems and the average-reward view.** The stationary distribution d^π,
J_avV and J_avR are those of the chain the agent actually steps through. For an MDP with
terminal states that is the auto-reset chain of gymnax: a transition into a terminal
state continues from a fresh start state s ~ μ, so d^π is the on-policy distribution of
Sutton & Barto (2018, §9.2) and J_avR the reward per step of a stream of episodes. For an
MDP without terminal states the chain is P itself. d^π is assumed unique (one recurrent
class, as in every ergodic or unichain problem). Time limits are no part of a
TabularMDP: the exact quantities are those of the problem without truncation.

Objectives (Silver, UCL RL course (2015), lecture 7 "Policy Gradient", "Policy Objective
Functions"; Sutton et al. 2000), selected by name:

- ``"start_value"``: J₁(θ) = Σ_s μ(s) V^π(s);
- ``"average_value"``: J_avV(θ) = Σ_s d^π(s) V^π(s);
- ``"average_reward"``: J_avR(θ) = Σ_s d^π(s) Σₐ π(a|s) r(s, a).

Their gradients are given two independent ways: :func:`autodiff_gradient` differentiates
the linear solves, :func:`theorem_gradient` evaluates the policy gradient theorem
Σ_s w(s) Σₐ ∇θπ(a|s) Q(s, a) from exact visitations and action values (see there for w
and Q of each objective). The two agree to rounding.

References: Sutton & Barto (2018), *Reinforcement Learning: An Introduction*, §3.5 and
§4.1 (Bellman equations, policy evaluation), §9.2 (on-policy distribution), §10.3
(average reward, differential values), §13.2 (policy gradient theorem); Sutton,
McAllester, Singh & Mansour (2000), "Policy gradient methods for reinforcement learning
with function approximation" (the theorem for J₁ and J_avR); Puterman (1994), *Markov
Decision Processes*, ch. 8 (average-reward evaluation, the Poisson equation); Kemeny &
Snell (1960), *Finite Markov Chains* (the fundamental matrix (I − P + 1dᵀ)⁻¹, which gives
d^π and the differential values).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from pgjax._typing import PyTree
from pgjax.estimators import InputError, checks

__all__ = [
    "OBJECTIVES",
    "TabularMDP",
    "action_values",
    "advantages",
    "autodiff_gradient",
    "average_reward",
    "average_value",
    "differential_action_values",
    "discounted_visitation",
    "objective",
    "observation_action_features",
    "softmax_policy",
    "start_value",
    "state_values",
    "stationary_distribution",
    "theorem_gradient",
]

OBJECTIVES = ("start_value", "average_value", "average_reward")


class TabularMDP(NamedTuple):
    """A finite MDP with S states and A actions, as arrays (a pytree: jit and vmap take it).

    Attributes:
      transitions: ``[S, A, S]`` P(s' | s, a); each ``transitions[s, a]`` sums to 1.
      rewards: ``[S, A]`` expected reward r(s, a) of taking a in s.
      start: ``[S]`` start (reset) distribution μ, on non-terminal states.
      terminal: ``[S]`` bool: terminal states (absorbing, worth 0).
      discount: scalar γ in [0, 1].
      observations: ``[S, *obs_shape]`` what the policy sees in each state; aliased
        states share a row, so a policy of observations is a policy table whose rows
        agree on them.
    """

    transitions: jax.Array
    rewards: jax.Array
    start: jax.Array
    terminal: jax.Array
    discount: jax.Array
    observations: jax.Array


# ----------------------------------------------------------------------------- checks
#
# The estimator layer's contract (pgjax.estimators.checks): one InputError naming the
# function and the argument.

# How far a concrete policy row may sum from 1: loose enough for float32 rounding, tight
# enough to catch a table that is not a distribution.
_ROW_SUM_TOLERANCE = 1e-4


def _error(fn: str, arg: str | None, problem: str) -> InputError:
    """The :class:`pgjax.InputError` for `arg` of ``pgjax.exact.<fn>``."""
    return InputError(f"pgjax.exact.{fn}", arg, problem)


def _describe(x: object) -> str:
    text = repr(x)
    return text if len(text) <= 40 else f"an object of type {type(x).__name__}"


def _any_array(x: Any, fn: str, arg: str) -> jax.Array:
    """`x` as an array (the estimator layer's check)."""
    return checks.as_array(x, f"pgjax.exact.{fn}", arg)


def _float_array(x: Any, fn: str, arg: str) -> jax.Array:
    """`x` as an array of a floating dtype (the estimator layer's check)."""
    return checks.float_array(x, f"pgjax.exact.{fn}", arg)


def _shape(x: jax.Array, shape: tuple[int, ...], fn: str, arg: str, meaning: str) -> None:
    if tuple(jnp.shape(x)) != tuple(shape):
        raise _error(fn, arg, f"must be {meaning} {tuple(shape)}, got {tuple(jnp.shape(x))}")


def _checked_mdp(mdp: TabularMDP, fn: str) -> TabularMDP:
    if not isinstance(mdp, TabularMDP):
        raise _error(fn, "mdp", f"must be a TabularMDP, got {type(mdp).__name__}")
    transitions = _float_array(mdp.transitions, fn, "mdp.transitions")
    if transitions.ndim != 3 or transitions.shape[0] != transitions.shape[2]:
        raise _error(
            fn,
            "mdp.transitions",
            f"must be P[s, a, s'] shaped [S, A, S], got {tuple(transitions.shape)}",
        )
    num_states, num_actions, _ = transitions.shape
    rewards = _float_array(mdp.rewards, fn, "mdp.rewards")
    _shape(rewards, (num_states, num_actions), fn, "mdp.rewards", "r[s, a] shaped [S, A] =")
    start = _float_array(mdp.start, fn, "mdp.start")
    _shape(start, (num_states,), fn, "mdp.start", "μ[s] shaped [S] =")
    terminal = _any_array(mdp.terminal, fn, "mdp.terminal")
    _shape(terminal, (num_states,), fn, "mdp.terminal", "a mask shaped [S] =")
    discount = _float_array(mdp.discount, fn, "mdp.discount")
    _shape(discount, (), fn, "mdp.discount", "a scalar, shape")
    gamma = checks.concrete_values(discount)
    if gamma is not None and not 0.0 <= float(gamma) <= 1.0:
        raise _error(fn, "mdp.discount", f"must lie in [0, 1], got {float(gamma):g}")
    observations = _any_array(mdp.observations, fn, "mdp.observations")
    if observations.ndim < 1 or observations.shape[0] != num_states:
        raise _error(
            fn,
            "mdp.observations",
            f"must have one row per state, [S = {num_states}, *obs_shape], got "
            f"{tuple(observations.shape)}",
        )
    return TabularMDP(
        transitions=transitions,
        rewards=rewards,
        start=start,
        terminal=terminal if terminal.dtype == jnp.bool_ else terminal != 0,
        discount=discount,
        observations=observations,
    )


def _check_rows(policy: jax.Array, terminal: jax.Array, fn: str, arg: str) -> None:
    """Where `policy` is concrete, every non-terminal row is a distribution over actions.

    Terminal rows are never used (a terminal state is worth 0 whatever the policy does
    there), so they may hold anything, zeros included.
    """
    table = checks.concrete_values(policy)
    if table is None or table.size == 0:
        return
    done = checks.concrete_values(terminal)
    live = np.ones(table.shape[0], bool) if done is None else ~done.astype(bool)
    rows = table[live].astype(np.float64)
    if rows.size == 0:
        return
    if not np.all(np.isfinite(rows)) or rows.min() < -_ROW_SUM_TOLERANCE:
        raise _error(
            fn,
            arg,
            f"must hold probabilities π(a|s) ≥ 0, got values in [{rows.min():g}, {rows.max():g}]",
        )
    sums = rows.sum(axis=-1)
    worst = int(np.argmax(np.abs(sums - 1.0)))
    if abs(sums[worst] - 1.0) > _ROW_SUM_TOLERANCE:
        state = int(np.flatnonzero(live)[worst])
        raise _error(
            fn,
            arg,
            f"must have rows that sum to 1 on non-terminal states, got a sum of "
            f"{sums[worst]:.6g} for row {state}",
        )


def _checked(
    fn: str, mdp: TabularMDP, policy: Any, arg: str = "policy"
) -> tuple[TabularMDP, jax.Array]:
    """The MDP and policy table checked and cast to one floating dtype."""
    mdp = _checked_mdp(mdp, fn)
    policy = _float_array(policy, fn, arg)
    _shape(policy, mdp.rewards.shape, fn, arg, "π[s, a] shaped [S, A] =")
    _check_rows(policy, mdp.terminal, fn, arg)
    dtype = jnp.result_type(mdp.transitions, mdp.rewards, mdp.start, mdp.discount, policy)
    mdp = mdp._replace(
        transitions=mdp.transitions.astype(dtype),
        rewards=mdp.rewards.astype(dtype),
        start=mdp.start.astype(dtype),
        discount=mdp.discount.astype(dtype),
    )
    return mdp, policy.astype(dtype)


def _objective_name(name: object, fn: str, arg: str) -> str:
    if not isinstance(name, str) or name not in OBJECTIVES:
        raise _error(fn, arg, f"must be one of {OBJECTIVES}, got {name!r}")
    return name


def _policy_function(policy_fn: object, fn: str) -> Callable[[PyTree], jax.Array]:
    if not callable(policy_fn):
        raise _error(
            fn, "policy_fn", f"must be a function θ ↦ π_θ [S, A], got {_describe(policy_fn)}"
        )
    return policy_fn


# --------------------------------------------------------------------- linear algebra


def _live(mdp: TabularMDP) -> jax.Array:
    """1 − terminal, in the MDP's float dtype."""
    return (~mdp.terminal).astype(mdp.rewards.dtype)


def _chain(transitions: jax.Array, policy: jax.Array) -> jax.Array:
    """P_π[s, s'] = Σₐ π(a | s) P(s' | s, a)."""
    return jnp.einsum("sa,sat->st", policy, transitions)


def _evaluation_matrix(mdp: TabularMDP, policy: jax.Array) -> jax.Array:
    """I − γ D P_π: the matrix of the episodic Bellman equation."""
    num_states = mdp.start.shape[0]
    running = _live(mdp)[:, None] * _chain(mdp.transitions, policy)  # D P_π
    return jnp.eye(num_states, dtype=running.dtype) - mdp.discount * running


# The computations below are jitted (the `name`s static): an eager call of a public
# function compiles one program per shape instead of one per operation.
@jax.jit
def _values(mdp: TabularMDP, policy: jax.Array) -> jax.Array:
    rewards = jnp.sum(policy * mdp.rewards, axis=-1)
    return jnp.linalg.solve(_evaluation_matrix(mdp, policy), _live(mdp) * rewards)


@jax.jit
def _action_values(mdp: TabularMDP, values: jax.Array) -> jax.Array:
    backup = mdp.rewards + mdp.discount * jnp.einsum("sat,t->sa", mdp.transitions, values)
    return _live(mdp)[:, None] * backup


@jax.jit
def _visitation(mdp: TabularMDP, policy: jax.Array, initial: jax.Array) -> jax.Array:
    """η(s) = Σₜ γᵗ Pr(sₜ = s, not yet terminated | s₀ ~ initial) = [D (I − γDP_π)⁻ᵀ initial](s)."""
    return _live(mdp) * jnp.linalg.solve(_evaluation_matrix(mdp, policy).T, initial)


@jax.jit
def _restarting_transitions(mdp: TabularMDP) -> jax.Array:
    """P with every transition into a terminal state continuing from s ~ μ (auto-reset)."""
    live = _live(mdp)
    into_terminal = jnp.einsum("sat,t->sa", mdp.transitions, 1.0 - live)
    return mdp.transitions * live + into_terminal[..., None] * mdp.start


@jax.jit
def _stationary(chain: jax.Array) -> jax.Array:
    """d with dᵀP = dᵀ and Σd = 1, from dᵀ(I − P + 11ᵀ) = 1ᵀ."""
    num_states = chain.shape[0]
    ones = jnp.ones(num_states, chain.dtype)
    return jnp.linalg.solve((jnp.eye(num_states, dtype=chain.dtype) - chain + 1.0).T, ones)


@jax.jit
def _differential(
    transitions: jax.Array, policy: jax.Array, rewards: jax.Array, distribution: jax.Array
) -> jax.Array:
    """Q̃(s, a) = r(s, a) − ρ + Σ_s' P(s' | s, a) h(s') on a continuing chain.

    h solves the Poisson equation (I − P_π) h = r_π − ρ1 with dᵀh = 0, i.e.
    (I − P_π + 1dᵀ) h = r_π − ρ1, where ρ = dᵀr_π and d = `distribution` is stationary.
    """
    chain = _chain(transitions, policy)
    policy_rewards = jnp.sum(policy * rewards, axis=-1)
    rate = distribution @ policy_rewards
    num_states = chain.shape[0]
    fundamental = jnp.eye(num_states, dtype=chain.dtype) - chain + distribution[None, :]
    relative = jnp.linalg.solve(fundamental, policy_rewards - rate)
    return rewards - rate + jnp.einsum("sat,t->sa", transitions, relative)


@functools.partial(jax.jit, static_argnames="name")
def _objective(mdp: TabularMDP, policy: jax.Array, name: str) -> jax.Array:
    if name == "start_value":
        return mdp.start @ _values(mdp, policy)
    distribution = _stationary(_chain(_restarting_transitions(mdp), policy))
    if name == "average_value":
        return distribution @ _values(mdp, policy)
    return distribution @ jnp.sum(policy * mdp.rewards, axis=-1)


# ------------------------------------------------------------------------ public API


def state_values(mdp: TabularMDP, policy: ArrayLike) -> jax.Array:
    """V^π(s) = E_π[Σₜ γᵗ rₜ | s₀ = s], from (I − γ D P_π) V = D r_π.

    Args:
      mdp: a :class:`TabularMDP`.
      policy: ``[S, A]`` π(a|s).

    Returns:
      V, ``[S]``; 0 on terminal states.
    """
    mdp, policy = _checked("state_values", mdp, policy)
    return _values(mdp, policy)


def action_values(mdp: TabularMDP, policy: ArrayLike) -> jax.Array:
    """Q^π(s, a) = r(s, a) + γ Σ_s' P(s' | s, a) V^π(s'); 0 on terminal states.

    Args:
      mdp: a :class:`TabularMDP`.
      policy: ``[S, A]`` π(a|s).

    Returns:
      Q, ``[S, A]``.
    """
    mdp, policy = _checked("action_values", mdp, policy)
    return _action_values(mdp, _values(mdp, policy))


def advantages(mdp: TabularMDP, policy: ArrayLike) -> jax.Array:
    """A^π(s, a) = Q^π(s, a) − V^π(s); Σₐ π(a|s) A^π(s, a) = 0.

    Args:
      mdp: a :class:`TabularMDP`.
      policy: ``[S, A]`` π(a|s).

    Returns:
      A, ``[S, A]``.
    """
    mdp, policy = _checked("advantages", mdp, policy)
    values = _values(mdp, policy)
    return _action_values(mdp, values) - values[:, None]


def discounted_visitation(
    mdp: TabularMDP, policy: ArrayLike, *, normalize: bool = False
) -> jax.Array:
    """η^π(s) = Σₜ γᵗ Pr(sₜ = s, the episode still running | s₀ ~ μ).

    ηᵀ = μᵀ D (I − γ P_π D)⁻¹, so that Σ_s η(s) r_π(s) = J₁. With γ = 1 it is the expected
    number of visits per episode (Σ_s η(s) is the expected episode length). Terminal
    states get 0.

    Args:
      mdp: a :class:`TabularMDP`.
      policy: ``[S, A]`` π(a|s).
      normalize: divide by Σ_s η(s), giving the normalised discounted state
        distribution d_γ(s) = η(s) / Σ η ((1 − γ)η(s) when nothing terminates).

    Returns:
      η or d_γ, ``[S]``.
    """
    mdp, policy = _checked("discounted_visitation", mdp, policy)
    visits = _visitation(mdp, policy, mdp.start)
    return visits / jnp.sum(visits) if normalize else visits


def stationary_distribution(mdp: TabularMDP, policy: ArrayLike) -> jax.Array:
    """d^π with d^πᵀ P̄_π = d^πᵀ and Σ d^π = 1, where P̄ is the chain the agent steps through.

    P̄ = P for a continuing MDP; with terminal states P̄ sends every transition into a
    terminal state on to s ~ μ (gymnax's auto-reset), so terminal states get 0 and d^π
    is the on-policy distribution (visits per episode, normalised). Solved as
    (I − P̄_π + 11ᵀ)ᵀ d = 1, which needs d^π to be unique.

    Args:
      mdp: a :class:`TabularMDP`.
      policy: ``[S, A]`` π(a|s).

    Returns:
      d^π, ``[S]``.
    """
    mdp, policy = _checked("stationary_distribution", mdp, policy)
    return _stationary(_chain(_restarting_transitions(mdp), policy))


def differential_action_values(mdp: TabularMDP, policy: ArrayLike) -> jax.Array:
    """The average-reward (differential) action values Q̃^π(s, a).

    Q̃(s, a) = r(s, a) − J_avR + Σ_s' P̄(s' | s, a) h(s'), where h = Ṽ^π solves
    h = r_π − J_avR + P̄_π h with Σ_s d^π(s) h(s) = 0 (Sutton & Barto 2018, §10.3), on
    the chain P̄ of :func:`stationary_distribution`. No discount enters.

    Args:
      mdp: a :class:`TabularMDP`.
      policy: ``[S, A]`` π(a|s).

    Returns:
      Q̃, ``[S, A]``.
    """
    mdp, policy = _checked("differential_action_values", mdp, policy)
    restarting = _restarting_transitions(mdp)
    distribution = _stationary(_chain(restarting, policy))
    return _differential(restarting, policy, mdp.rewards, distribution)


def start_value(mdp: TabularMDP, policy: ArrayLike) -> jax.Array:
    """J₁ = Σ_s μ(s) V^π(s), the expected return from the start distribution (scalar)."""
    mdp, policy = _checked("start_value", mdp, policy)
    return _objective(mdp, policy, "start_value")


def average_value(mdp: TabularMDP, policy: ArrayLike) -> jax.Array:
    """J_avV = Σ_s d^π(s) V^π(s) (scalar); J_avR / (1 − γ) for a continuing MDP."""
    mdp, policy = _checked("average_value", mdp, policy)
    return _objective(mdp, policy, "average_value")


def average_reward(mdp: TabularMDP, policy: ArrayLike) -> jax.Array:
    """J_avR = Σ_s d^π(s) Σₐ π(a|s) r(s, a), the reward per step (scalar)."""
    mdp, policy = _checked("average_reward", mdp, policy)
    return _objective(mdp, policy, "average_reward")


def objective(mdp: TabularMDP, policy: ArrayLike, name: str = "start_value") -> jax.Array:
    """The objective `name` (one of :data:`OBJECTIVES`) of the policy table `policy`."""
    name = _objective_name(name, "objective", "name")
    mdp, policy = _checked("objective", mdp, policy)
    return _objective(mdp, policy, name)


def autodiff_gradient(
    mdp: TabularMDP,
    policy_fn: Callable[[PyTree], jax.Array],
    theta: PyTree,
    objective: str = "start_value",
) -> PyTree:
    """∇θJ(θ) by differentiating the exact objective through its linear solves.

    Args:
      mdp: a :class:`TabularMDP`.
      policy_fn: θ ↦ π_θ, a differentiable function returning ``[S, A]``.
      theta: the parameters (any pytree `policy_fn` takes).
      objective: one of :data:`OBJECTIVES`.

    Returns:
      ∇θJ, shaped like `theta`.
    """
    fn = "autodiff_gradient"
    name = _objective_name(objective, fn, "objective")
    policy_fn = _policy_function(policy_fn, fn)

    def value(parameters: PyTree) -> jax.Array:
        checked_mdp, policy = _checked(fn, mdp, policy_fn(parameters), "policy_fn(theta)")
        return _objective(checked_mdp, policy, name)

    return jax.grad(value)(theta)


def theorem_gradient(
    mdp: TabularMDP,
    policy_fn: Callable[[PyTree], jax.Array],
    theta: PyTree,
    objective: str = "start_value",
) -> PyTree:
    """∇θJ(θ) = Σ_s Σₐ ∇θπ(a|s) G(s, a), the policy gradient theorem, exactly.

    G = w(s) Q(s, a) with exact visitations and action values held fixed, then
    contracted with the policy's Jacobian (one vector–Jacobian product):

    - J₁: G = η^π(s) Q^π(s, a), η the discounted visitation from μ
      (:func:`discounted_visitation`; Sutton & Barto 2018, §13.2);
    - J_avR: G = d^π(s) Q̃^π(s, a), the differential action values
      (:func:`differential_action_values`; Sutton et al. 2000);
    - J_avV = Σ d^π V^π: both of its dependencies, G = η_d(s) Q^π(s, a) + d^π(s) Q̃_V(s, a),
      where η_d is the discounted visitation from s₀ ~ d^π (the theorem for V^π with d^π
      held) and Q̃_V the differential action values for the per-step reward V^π(s) (the
      theorem for d^π with V^π held). For a continuing MDP this equals ∇J_avR / (1 − γ).

    Args:
      mdp: a :class:`TabularMDP`.
      policy_fn: θ ↦ π_θ, a differentiable function returning ``[S, A]``.
      theta: the parameters (any pytree `policy_fn` takes).
      objective: one of :data:`OBJECTIVES`.

    Returns:
      ∇θJ, shaped like `theta`.
    """
    fn = "theorem_gradient"
    name = _objective_name(objective, fn, "objective")
    policy_fn = _policy_function(policy_fn, fn)
    checked_mdp = _checked_mdp(mdp, fn)  # before policy_fn runs on a malformed MDP
    policy_out, pullback = jax.vjp(policy_fn, theta)
    checked_mdp, policy = _checked(
        fn, checked_mdp, jax.lax.stop_gradient(policy_out), "policy_fn(theta)"
    )
    weights = jax.lax.stop_gradient(_theorem_weights(checked_mdp, policy, name))
    (gradient,) = pullback(weights.astype(policy_out.dtype))
    return gradient


@functools.partial(jax.jit, static_argnames="name")
def _theorem_weights(mdp: TabularMDP, policy: jax.Array, name: str) -> jax.Array:
    """G[s, a] of :func:`theorem_gradient`."""
    values = _values(mdp, policy)
    if name == "start_value":
        return _visitation(mdp, policy, mdp.start)[:, None] * _action_values(mdp, values)
    restarting = _restarting_transitions(mdp)
    distribution = _stationary(_chain(restarting, policy))
    if name == "average_reward":
        return distribution[:, None] * _differential(restarting, policy, mdp.rewards, distribution)
    held_distribution = _visitation(mdp, policy, distribution)[:, None] * _action_values(
        mdp, values
    )
    value_rewards = jnp.broadcast_to(values[:, None], mdp.rewards.shape)
    held_values = distribution[:, None] * _differential(
        restarting, policy, value_rewards, distribution
    )
    return held_distribution + held_values


def observation_action_features(mdp: TabularMDP) -> jax.Array:
    """φ(s, a) = e_a ⊗ o(s): the observation o(s) = ``mdp.observations[s]`` (flattened)
    placed in action a's block, so that φ(s, a)ᵀθ = θ_aᵀ o(s).

    For the aliased gridworld these are the indicator features 1(wall to X, a = move Y)
    of Silver, UCL RL course (2015), lecture 7 "Policy Gradient", and of the UCLA course
    notes, Week 5 "Policy Optimization I: Policy Gradient and Actor-Critic" ("Alleyways
    in the Gridworld"): ψ(s, a) = [1(wall to N, a = N), …, 1(wall to W, a = W)]. For the
    short corridor they are Sutton & Barto (2018), Example 13.1's x(s, right) = [0, 1]ᵀ
    and x(s, left) = [1, 0]ᵀ (its observation is the constant 1). A parameter vector θ
    of length A·K reshapes to ``[A, K]`` (row a: action a's weights).

    Args:
      mdp: a :class:`TabularMDP` with observations ``[S, *obs_shape]``, K = Π obs_shape.

    Returns:
      φ, ``[S, A, A·K]``.
    """
    mdp = _checked_mdp(mdp, "observation_action_features")
    num_states, num_actions = mdp.rewards.shape
    observations = mdp.observations.reshape(num_states, -1)
    if not jnp.issubdtype(observations.dtype, jnp.floating):
        observations = observations.astype(jnp.result_type(float))
    blocks = jnp.einsum("ab,sk->sabk", jnp.eye(num_actions, dtype=observations.dtype), observations)
    return blocks.reshape(num_states, num_actions, -1)


def softmax_policy(features: ArrayLike) -> Callable[[ArrayLike], jax.Array]:
    """θ ↦ π_θ(a|s) = exp(φ(s, a)ᵀθ) / Σ_b exp(φ(s, b)ᵀθ), the linear softmax policy.

    Its score is ∇θ log π_θ(a|s) = φ(s, a) − Σ_b π_θ(b|s) φ(s, b) (Silver, UCL RL course
    (2015), lecture 7 "Policy Gradient", "Softmax Policy"; Sutton & Barto 2018, §13.1).
    With :func:`observation_action_features` an exact gradient is one line::

        policy_fn = exact.softmax_policy(exact.observation_action_features(mdp))
        exact.theorem_gradient(mdp, policy_fn, theta)  # or exact.autodiff_gradient

    Args:
      features: ``[S, A, K]`` φ(s, a).

    Returns:
      A function from θ, ``[K]``, to π_θ, ``[S, A]``.
    """
    features = _float_array(features, "softmax_policy", "features")
    if features.ndim != 3:
        raise _error(
            "softmax_policy",
            "features",
            f"must be φ[s, a, k] shaped [S, A, K], got {tuple(features.shape)}",
        )
    num_features = features.shape[-1]

    def policy(theta: ArrayLike) -> jax.Array:
        theta = _float_array(theta, "softmax_policy", "theta")
        _shape(theta, (num_features,), "softmax_policy", "theta", "a vector of length K =")
        return _softmax_of_linear(features, theta)

    return policy


@jax.jit
def _softmax_of_linear(features: jax.Array, theta: jax.Array) -> jax.Array:
    return jax.nn.softmax(jnp.einsum("sak,k->sa", features, theta), axis=-1)
