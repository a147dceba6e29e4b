"""Exact expectations of V-trace and Retrace targets on tabular MDPs.

The ground truth for the sampled off-policy corrections (:func:`pgjax.vtrace`,
:func:`pgjax.vtrace_advantages`, :func:`pgjax.retrace`): for a :class:`TabularMDP`, a
target policy ``target[s, a]`` = π(a|s) and a behaviour policy ``behavior[s, a]`` = μ(a|s)
that generates the data, the expectation under μ of what the estimator returns at a
state (or state-action pair), for ANY value vector V (or action-value table Q), not only
at the fixed point. This module is independent of the estimators: it is linear algebra
on the tables and imports nothing of the estimator layer's arithmetic (its argument
checks and :class:`pgjax.InputError` are those of :mod:`pgjax.exact.tabular`).

Notation: P(s' | s, a), r(s, a), γ, D = diag(1 − terminal) as in :mod:`pgjax.exact.tabular`;
r(a|s) = π(a|s)/μ(a|s) the importance ratio, ρ̄, c̄, ρ̄_pg the clipping thresholds,
λ ∈ [0, 1] the trace parameter and α ∈ [0, 1] the leaky mixing coefficient. The clipped
ratios of leaky V-trace (Zahavy et al. 2020; rlax's ``leaky_vtrace``, which fixes c̄ = 1)
are ::

    ρ(s, a) = α·min(ρ̄, r) + (1 − α)·r,      c(s, a) = λ·(α·min(c̄, r) + (1 − α)·r),

and α = 1 (the default) is V-trace itself (Espeholt et al. 2018, eq. 1). An action μ
never takes is never in the data: the expectations weight it by μ(a|s) = 0, so the
products μ·ρ = α·min(ρ̄μ, π) + (1 − α)·π and μ·c are formed directly (finite for ρ̄ = ∞
too) and are 0 where μ(a|s) = 0.

**Horizons and cuts.** A sampled trace at step s stops at the first of: a termination
(xₜ₊₁ terminal, value 0), a cut (a time limit, or the batch's end), where it bootstraps
from V of the true successor. ``horizon=n`` is the number of transitions from xₛ to the
cut, xₛ₊ₙ: at position s of a batch of T steps with no episode boundary before, n = T − s;
with a time limit at step L of the episode, n = L − (the episode's step at s).
``horizon=None`` means no cut at all (an infinite trace, as Theorem 1 of Espeholt et al.
assumes). ``cut_as_termination=True`` gives the expectation of the naive treatment that
passes the cut as a termination (bootstrap 0 at xₛ₊ₙ): a biased target, kept here so
that the bias can be measured. Terminations come from the MDP and need no horizon.

**V-trace** (Espeholt et al. 2018, eq. 1 and §4.1), for a value vector V::

    vₛ = V(xₛ) + Σ_{t=s}^{s+n−1} γ^{t−s} (Π_{i=s}^{t−1} cᵢ) δₜ,
    δₜ = ρₜ (rₜ + γ (1 − terminal(xₜ₊₁)) V(xₜ₊₁) − V(xₜ)),

whose expectation given xₛ = s is V(s) + Σ_{k<n} (Cᵏ e)(s) (the last term's e replaced by
e₀, without the bootstrap, when the cut is a termination), with ::

    e[s]     = Σₐ μ(a|s) ρ(s, a) (r(s, a) + γ Σ_s' P(s' | s, a)(1 − terminal(s')) V(s') − V(s)),
    C[s, s'] = γ Σₐ μ(a|s) c(s, a) P(s' | s, a) (1 − terminal(s')),

and with no cut E[vₛ] = V + (I − C)⁻¹ e (row sums of C are at most γλ, so I − C is
invertible whenever γλ < 1 or every trace terminates). Its fixed point (e = 0) is
V^{π_ρ̄}, the value of π_ρ̄(a|s) ∝ μ(a|s) ρ(s, a) = min(ρ̄ μ(a|s), π(a|s)) for α = 1
(Theorem 1), whatever c̄ and λ; ρ̄ ≥ max π/μ gives V^π.

**V-trace's policy-gradient advantages** (Espeholt et al. 2018, §4.2; rlax's
``vtrace_td_error_and_advantage``)::

    Âₛ = ρ^pgₛ (rₛ + γ (1 − terminal(xₛ₊₁)) v̂ₛ₊₁ − V(xₛ)),  ρ^pg = α·min(ρ̄_pg, r) + (1 − α)·r,

v̂ₛ₊₁ = λ vₛ₊₁ + (1 − λ) V(xₛ₊₁) inside the episode (vₛ₊₁ the successor's target, one
step shorter; at λ = 1 the paper's vₛ₊₁, λ < 1 mixing in V as rlax does, as
pgjax.vtrace_advantages does), V(xₛ₊₁) when the cut comes at s + 1. Its expectation
given (xₛ, aₛ) = (s, a) is ρ^pg(s, a)(r(s, a) + γ Σ_s' P(s' | s, a)(1 − terminal(s'))
E[v̂ | s'] − V(s)).

**Retrace** (Munos, Stepleton, Harutyunyan & Bellemare 2016, §3; the recursive form of
pgjax.retrace), for an action-value table Q, with cₜ = λ·min(c̄, π(aₜ|xₜ)/μ(aₜ|xₜ)) and
E_π Q(x) = Σ_b π(b|x) Q(x, b)::

    Gₜ = rₜ + γ (1 − terminal(xₜ₊₁)) [E_π Q(xₜ₊₁) + c_{t+1} (G_{t+1} − Q(xₜ₊₁, aₜ₊₁))],

with no trace term at the cut's step. Its expectation given (xₜ, aₜ) = (s, a) is, over
S·A pairs, G = b + B(G − Q) with b = r + γ P D E_π Q and
B[(s, a), (s', b)] = γ P(s' | s, a)(1 − terminal(s')) μ(b|s') c(s', b); iterated n times for a
horizon n, solved as (I − B) G = b − B Q with none. Its fixed point is Q^π for any μ
and any c̄ (Munos et al. 2016, Theorem 1 for the contraction when c ≤ π/μ).

Everything is jit-, vmap- and grad-safe (``horizon`` and ``cut_as_termination`` are
static; ρ̄, c̄, ρ̄_pg, λ and α may be traced, and a traced one outside its range makes the
result NaN). Terminal states get 0 (their targets are never used). A bad argument is a
:class:`pgjax.InputError` naming the function and the argument, as in
:mod:`pgjax.exact.tabular`.

References: Espeholt, Soyer, Munos, Simonyan, Mnih, Ward, Doron, Firoiu, Harley, Dunning,
Legg & Kavukcuoglu (2018), "IMPALA: Scalable distributed deep-RL with importance weighted
actor-learner architectures", eq. 1, Theorem 1, §4.2; Munos, Stepleton, Harutyunyan &
Bellemare (2016), "Safe and efficient off-policy reinforcement learning" (Retrace(λ));
Zahavy, Xu, Veeriah, Hessel, Oh, van Hasselt, Silver & Singh (2020), "A self-tuning
actor-critic algorithm" (arXiv:2002.12928, first titled "Self-tuning deep reinforcement
learning"; leaky V-trace).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from pgjax._typing import PyTree
from pgjax.exact import tabular
from pgjax.exact.tabular import TabularMDP

__all__ = [
    "retrace_expected_targets",
    "vtrace_expected_gradient",
    "vtrace_expected_pg_advantages",
    "vtrace_expected_targets",
    "vtrace_fixed_point",
    "vtrace_policy",
]


# ----------------------------------------------------------------------------- checks


def _concrete(x: Any) -> np.ndarray | None:
    """`x` as a numpy array, or None when it is traced."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x)
    except Exception:  # an abstract value that is not a Tracer subclass
        return None


def _scalar(
    x: Any, fn: str, arg: str, dtype: Any, *, positive: bool = False, unit: bool = False
) -> jax.Array:
    """A real scalar: > 0 (∞ allowed) with `positive`, in [0, 1] with `unit`.

    Checked when concrete; a traced value outside its range becomes NaN, as γ and λ of
    the estimator layer do.
    """
    array = tabular._any_array(x, fn, arg)
    if array.ndim != 0:
        raise tabular._error(fn, arg, f"must be a scalar, got shape {tuple(array.shape)}")
    if not (jnp.issubdtype(array.dtype, jnp.floating) or jnp.issubdtype(array.dtype, jnp.integer)):
        raise tabular._error(fn, arg, f"must be a real number, got dtype {array.dtype}")
    concrete = _concrete(x)
    if concrete is not None:
        value = float(concrete)
        if positive and not value > 0:
            raise tabular._error(fn, arg, f"must be greater than 0 (∞ allowed), got {value:g}")
        if unit and not 0.0 <= value <= 1.0:
            raise tabular._error(fn, arg, f"must lie in [0, 1], got {value:g}")
    array = array.astype(dtype)
    if concrete is None:
        inside = array > 0 if positive else (array >= 0) & (array <= 1)
        array = jnp.where(inside, array, jnp.array(jnp.nan, dtype))
    return array


def _horizon(horizon: Any, cut_as_termination: Any, fn: str) -> int | None:
    if not isinstance(cut_as_termination, (bool, np.bool_)):
        raise tabular._error(
            fn,
            "cut_as_termination",
            f"must be a Python bool (static), got {tabular._describe(cut_as_termination)}",
        )
    if horizon is None:
        if cut_as_termination:
            raise tabular._error(
                fn,
                "cut_as_termination",
                "needs a `horizon` (with horizon=None there is no cut to treat as a termination)",
            )
        return None
    if isinstance(horizon, (bool, np.bool_)) or not isinstance(horizon, (int, np.integer)):
        raise tabular._error(
            fn,
            "horizon",
            f"must be None or a Python int (static), got {tabular._describe(horizon)}",
        )
    if horizon < 1:
        raise tabular._error(fn, "horizon", f"must be at least 1 (or None), got {horizon}")
    return int(horizon)


def _tables(target: Any, behavior: Any, fn: str) -> tuple[jax.Array, jax.Array]:
    """π and μ as float tables [S, A] of one shape (no MDP to check their rows against)."""
    target = tabular._float_array(target, fn, "target")
    if target.ndim != 2:
        raise tabular._error(
            fn, "target", f"must be π[s, a] shaped [S, A], got {tuple(target.shape)}"
        )
    behavior = tabular._float_array(behavior, fn, "behavior")
    tabular._shape(behavior, target.shape, fn, "behavior", "μ[s, a] shaped like `target`")
    for arg, table in (("target", target), ("behavior", behavior)):
        values = _concrete(table)
        if values is not None and values.size and not np.all(values >= 0):
            raise tabular._error(
                fn,
                arg,
                f"must hold probabilities ≥ 0, got values in [{values.min():g}, {values.max():g}]",
            )
    dtype = jnp.result_type(target, behavior)
    return target.astype(dtype), behavior.astype(dtype)


def _checked(
    fn: str,
    mdp: TabularMDP,
    target: Any,
    behavior: Any,
    values: Any,
    values_arg: str,
    values_shape: str,
) -> tuple[TabularMDP, jax.Array, jax.Array, jax.Array]:
    """The MDP, π, μ and V (``values_shape="S"``) or Q (``"SA"``), checked, in one dtype.

    `values` None stands for zeros (a function that takes no V).
    """
    mdp, target = tabular._checked(fn, mdp, target, "target")
    behavior = tabular._float_array(behavior, fn, "behavior")
    tabular._shape(behavior, mdp.rewards.shape, fn, "behavior", "μ[s, a] shaped [S, A] =")
    tabular._check_rows(behavior, mdp.terminal, fn, "behavior")
    if values is None:
        values = jnp.zeros(mdp.start.shape, mdp.start.dtype)
    values = tabular._float_array(values, fn, values_arg)
    if values_shape == "S":
        tabular._shape(values, mdp.start.shape, fn, values_arg, "V[s] shaped [S] =")
    else:
        tabular._shape(values, mdp.rewards.shape, fn, values_arg, "Q[s, a] shaped [S, A] =")
    dtype = jnp.result_type(mdp.rewards, target, behavior, values)
    mdp = mdp._replace(
        transitions=mdp.transitions.astype(dtype),
        rewards=mdp.rewards.astype(dtype),
        start=mdp.start.astype(dtype),
        discount=mdp.discount.astype(dtype),
    )
    return mdp, target.astype(dtype), behavior.astype(dtype), values.astype(dtype)


def _vtrace_settings(
    fn: str, dtype: Any, rho_bar: Any, c_bar: Any, lambda_: Any, alpha: Any
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    return (
        _scalar(rho_bar, fn, "rho_bar", dtype, positive=True),
        _scalar(c_bar, fn, "c_bar", dtype, positive=True),
        _scalar(lambda_, fn, "lambda_", dtype, unit=True),
        _scalar(alpha, fn, "alpha", dtype, unit=True),
    )


# --------------------------------------------------------------------- linear algebra


def _clipped_mass(
    target: jax.Array, behavior: jax.Array, bar: jax.Array, alpha: jax.Array
) -> jax.Array:
    """μ·(α min(bar, π/μ) + (1 − α) π/μ) = α min(bar·μ, π) + (1 − α) π; 0 where μ = 0.

    Formed without the ratio, so that bar = ∞ and μ = 0 give no ∞·0 (and no NaN
    gradient through the branch `where` discards).
    """
    taken = behavior > 0
    safe = jnp.where(taken, behavior, jnp.ones_like(behavior))
    clipped = jnp.minimum(bar * safe, target)
    return jnp.where(taken, alpha * clipped + (1 - alpha) * target, jnp.zeros_like(target))


def _per_action(mass: jax.Array, behavior: jax.Array) -> jax.Array:
    """mass / μ where μ > 0, 0 where μ = 0 (an action the data never hold)."""
    taken = behavior > 0
    return jnp.where(taken, mass / jnp.where(taken, behavior, jnp.ones_like(behavior)), 0.0)


def _live_transitions(mdp: TabularMDP) -> jax.Array:
    """P(s' | s, a)(1 − terminal(s')), [S, A, S]."""
    return mdp.transitions * tabular._live(mdp)


# Up to this many steps a trace is unrolled (straight-line code compiles faster than a
# loop on XLA:CPU); longer ones are a fori_loop, one program for any length.
_UNROLLED = 8


def _iterate(first: jax.Array, step: Callable[[jax.Array], jax.Array], horizon: int) -> jax.Array:
    """step applied horizon − 1 times to `first`."""
    if horizon <= _UNROLLED:
        for _ in range(horizon - 1):
            first = step(first)
        return first
    return jax.lax.fori_loop(0, horizon - 1, lambda _, x: step(x), first)


def _vtrace_targets(
    mdp: TabularMDP,
    target: jax.Array,
    behavior: jax.Array,
    values: jax.Array,
    rho_bar: jax.Array,
    c_bar: jax.Array,
    lambda_: jax.Array,
    alpha: jax.Array,
    horizon: int | None,
    cut_as_termination: bool,
) -> jax.Array:
    """E[vₛ | xₛ = s] for a trace `horizon` steps long (None: no cut), [S]; 0 on terminals."""
    live = tabular._live(mdp)
    gamma = mdp.discount
    flows = _live_transitions(mdp)
    rho_mass = _clipped_mass(target, behavior, rho_bar, alpha)  # μ·ρ
    c_mass = lambda_ * _clipped_mass(target, behavior, c_bar, alpha)  # μ·c
    backup = mdp.rewards + gamma * jnp.einsum("sat,t->sa", flows, values)
    errors = live * jnp.sum(rho_mass * (backup - values[:, None]), axis=-1)  # e
    traces = gamma * live[:, None] * jnp.einsum("sa,sat->st", c_mass, flows)  # C
    if horizon is None:
        eye = jnp.eye(values.shape[0], dtype=values.dtype)
        correction = jnp.linalg.solve(eye - traces, errors)
    else:
        if cut_as_termination:  # the last δ bootstraps 0 at the cut
            last = live * jnp.sum(rho_mass * (mdp.rewards - values[:, None]), axis=-1)
        else:
            last = errors
        correction = _iterate(last, lambda w: errors + traces @ w, horizon)
    return live * (values + correction)


def _vtrace_pg_advantages(
    mdp: TabularMDP,
    target: jax.Array,
    behavior: jax.Array,
    values: jax.Array,
    rho_bar: jax.Array,
    c_bar: jax.Array,
    pg_rho_bar: jax.Array,
    lambda_: jax.Array,
    alpha: jax.Array,
    horizon: int | None,
    cut_as_termination: bool,
) -> tuple[jax.Array, jax.Array]:
    """(E[Âₛ | xₛ = s, aₛ = a], μ·E[Â]), both [S, A]."""
    if horizon is None:
        successor = _vtrace_targets(
            mdp, target, behavior, values, rho_bar, c_bar, lambda_, alpha, None, False
        )
    elif horizon == 1:  # the cut is at s + 1: bootstrap V there (or 0 if taken for an end)
        successor = jnp.zeros_like(values) if cut_as_termination else values
    else:
        successor = _vtrace_targets(
            mdp,
            target,
            behavior,
            values,
            rho_bar,
            c_bar,
            lambda_,
            alpha,
            horizon - 1,
            cut_as_termination,
        )
    if horizon is None or horizon > 1:  # inside the episode: λ v + (1 − λ) V, as rlax
        successor = lambda_ * successor + (1 - lambda_) * values
    flows = _live_transitions(mdp)
    q_estimate = mdp.rewards + mdp.discount * jnp.einsum("sat,t->sa", flows, successor)
    live = tabular._live(mdp)[:, None]
    pg_mass = live * _clipped_mass(target, behavior, pg_rho_bar, alpha)  # μ·ρ^pg
    weighted = pg_mass * (q_estimate - values[:, None])
    return _per_action(weighted, behavior), weighted


def _retrace_targets(
    mdp: TabularMDP,
    target: jax.Array,
    behavior: jax.Array,
    q: jax.Array,
    lambda_: jax.Array,
    c_bar: jax.Array,
    horizon: int | None,
    cut_as_termination: bool,
) -> jax.Array:
    """E[Gₜ | xₜ = s, aₜ = a], [S, A]; 0 on terminal states."""
    num_states, num_actions = q.shape
    gamma = mdp.discount
    flows = _live_transitions(mdp)
    c_mass = lambda_ * _clipped_mass(target, behavior, c_bar, jnp.ones((), q.dtype))  # μ·c
    expected_next = jnp.sum(target * q, axis=-1)  # E_π Q(s')
    live = tabular._live(mdp)[:, None]

    def through(g: jax.Array) -> jax.Array:  # γ Σ_s' P D [E_π Q + Σ_b μ c (G − Q)](s')
        return gamma * jnp.einsum("sat,t->sa", flows, expected_next + jnp.sum(c_mass * g, -1))

    if horizon is None:
        size = num_states * num_actions
        traces = gamma * jnp.einsum("sat,tb->satb", flows, c_mass).reshape(size, size)  # B
        right = mdp.rewards + through(-q)  # b − B Q
        eye = jnp.eye(size, dtype=q.dtype)
        result = jnp.linalg.solve(eye - traces, right.reshape(size)).reshape(q.shape)
    else:
        if cut_as_termination:
            first = mdp.rewards
        else:
            first = mdp.rewards + gamma * jnp.einsum("sat,t->sa", flows, expected_next)
        result = _iterate(first, lambda g: mdp.rewards + through(g - q), horizon)
    return live * result


# ------------------------------------------------------------------------ public API


def vtrace_policy(
    target: ArrayLike, behavior: ArrayLike, *, rho_bar: ArrayLike, alpha: ArrayLike = 1.0
) -> jax.Array:
    """π_ρ̄, the policy whose value V-trace converges to (Espeholt et al. 2018, Theorem 1).

    π_ρ̄(a|s) = min(ρ̄ μ(a|s), π(a|s)) / Σ_b min(ρ̄ μ(b|s), π(b|s)); for leaky V-trace
    (α < 1) it is ∝ μ(a|s)·ρ(s, a) = α min(ρ̄ μ, π) + (1 − α) π (the same argument: the
    expected TD error Σₐ μ ρ (Q − V) vanishes at its value). ρ̄ = ∞ or ρ̄ ≥ max π/μ
    gives π; ρ̄ → 0 gives μ restricted to π's support. An action μ never takes gets 0.

    Args:
      target: ``[S, A]`` π(a|s).
      behavior: ``[S, A]`` μ(a|s).
      rho_bar: ρ̄ > 0 (∞ allowed).
      alpha: the leaky coefficient α in [0, 1]; 1 is V-trace.

    Returns:
      π_ρ̄, ``[S, A]``. A row where π and μ share no action (e.g. a terminal state's
      unused row) is 0: no policy is evaluated there.
    """
    fn = "vtrace_policy"
    target, behavior = _tables(target, behavior, fn)
    rho_bar = _scalar(rho_bar, fn, "rho_bar", target.dtype, positive=True)
    alpha = _scalar(alpha, fn, "alpha", target.dtype, unit=True)
    return _normalised(_clipped_mass(target, behavior, rho_bar, alpha))


def _normalised(mass: jax.Array) -> jax.Array:
    total = jnp.sum(mass, axis=-1, keepdims=True)
    positive = total > 0
    return jnp.where(positive, mass / jnp.where(positive, total, 1.0), 0.0)


def vtrace_fixed_point(
    mdp: TabularMDP,
    target: ArrayLike,
    behavior: ArrayLike,
    *,
    rho_bar: ArrayLike = 1.0,
    alpha: ArrayLike = 1.0,
) -> jax.Array:
    """V^{π_ρ̄}: the value vector V at which V-trace's expected target is V itself.

    The fixed point of V ↦ E_μ[vₛ] (Espeholt et al. 2018, Theorem 1: a contraction for
    any c̄ and λ, whose fixed point depends on ρ̄ alone), i.e. :func:`state_values` of
    :func:`vtrace_policy`.

    Args:
      mdp: a :class:`TabularMDP`.
      target: ``[S, A]`` π(a|s).
      behavior: ``[S, A]`` μ(a|s); in every non-terminal state it must take some action
        that π takes (else π_ρ̄ is undefined there).
      rho_bar: ρ̄ > 0 (∞ allowed).
      alpha: the leaky coefficient α in [0, 1].

    Returns:
      V^{π_ρ̄}, ``[S]``; 0 on terminal states.
    """
    fn = "vtrace_fixed_point"
    mdp, target, behavior, _ = _checked(fn, mdp, target, behavior, None, "values", "S")
    rho_bar = _scalar(rho_bar, fn, "rho_bar", target.dtype, positive=True)
    alpha = _scalar(alpha, fn, "alpha", target.dtype, unit=True)
    _check_shared_support(target, behavior, mdp.terminal, fn)
    policy = _normalised(_clipped_mass(target, behavior, rho_bar, alpha))
    return tabular._values(mdp, policy)


def _check_shared_support(target: Any, behavior: Any, terminal: Any, fn: str) -> None:
    """Where concrete: in each non-terminal state μ takes some action that π takes.

    (Then π_ρ̄'s row has mass for every ρ̄ > 0 and α.)
    """
    pi, mu, done = _concrete(target), _concrete(behavior), _concrete(terminal)
    if pi is None or mu is None or done is None:
        return
    empty = np.flatnonzero(~np.any((pi > 0) & (mu > 0), axis=-1) & ~done.astype(bool))
    if empty.size:
        raise tabular._error(
            fn,
            "behavior",
            f"must take an action that `target` takes in every non-terminal state, got none "
            f"in state {int(empty[0])}",
        )


def vtrace_expected_targets(
    mdp: TabularMDP,
    target: ArrayLike,
    behavior: ArrayLike,
    values: ArrayLike,
    *,
    rho_bar: ArrayLike = 1.0,
    c_bar: ArrayLike = 1.0,
    lambda_: ArrayLike = 1.0,
    alpha: ArrayLike = 1.0,
    horizon: int | None = None,
    cut_as_termination: bool = False,
) -> jax.Array:
    """E_μ[vₛ | xₛ = s], the expected V-trace target, for any value vector V.

    V + Σ_{k<n} Cᵏ e for a trace of n = `horizon` steps, V + (I − C)⁻¹ e with no cut
    (e and C in the module docstring; Espeholt et al. 2018, eq. 1). At V =
    :func:`vtrace_fixed_point` it returns V for every horizon.

    Args:
      mdp: a :class:`TabularMDP`.
      target: ``[S, A]`` π(a|s), the policy evaluated.
      behavior: ``[S, A]`` μ(a|s), the policy that acted.
      values: ``[S]`` V(s), the critic the trace bootstraps from (entries of terminal
        states are never used).
      rho_bar: ρ̄ > 0 (∞ allowed), clips ρ in the TD errors.
      c_bar: c̄ > 0 (∞ allowed), clips the traces c.
      lambda_: λ in [0, 1], inside c (as in rlax and Espeholt et al. 2018, §4.1).
      alpha: the leaky coefficient α in [0, 1]; 1 is V-trace.
      horizon: the number of steps n from xₛ to the cut (a time limit or the batch end),
        where the trace bootstraps from V(xₛ₊ₙ); None: no cut (a linear solve).
      cut_as_termination: bootstrap 0 at the cut instead (the naive time-limit
        treatment; needs a horizon).

    Returns:
      ``[S]``; 0 on terminal states.
    """
    fn = "vtrace_expected_targets"
    horizon = _horizon(horizon, cut_as_termination, fn)
    mdp, target, behavior, values = _checked(fn, mdp, target, behavior, values, "values", "S")
    settings = _vtrace_settings(fn, values.dtype, rho_bar, c_bar, lambda_, alpha)
    return _vtrace_targets(
        mdp, target, behavior, values, *settings, horizon, bool(cut_as_termination)
    )


def vtrace_expected_pg_advantages(
    mdp: TabularMDP,
    target: ArrayLike,
    behavior: ArrayLike,
    values: ArrayLike,
    *,
    rho_bar: ArrayLike = 1.0,
    c_bar: ArrayLike = 1.0,
    pg_rho_bar: ArrayLike = 1.0,
    lambda_: ArrayLike = 1.0,
    alpha: ArrayLike = 1.0,
    horizon: int | None = None,
    cut_as_termination: bool = False,
) -> jax.Array:
    """E_μ[ρ^pgₛ (rₛ + γ v̂ₛ₊₁ − V(xₛ)) | xₛ = s, aₛ = a], V-trace's expected PG advantage.

    = ρ^pg(s, a)·(r(s, a) + γ Σ_s' P(s' | s, a)(1 − terminal(s')) v̂(s') − V(s)), where
    v̂ = λ v + (1 − λ) V with v :func:`vtrace_expected_targets` one step shorter
    (`horizon` − 1); v̂ = V for horizon 1 (0 then with `cut_as_termination`); and
    ρ^pg = α min(ρ̄_pg, π/μ) + (1 − α) π/μ (Espeholt et al. 2018, §4.2; Zahavy et al. 2020
    for α). λ < 1 mixes V into the bootstrap as rlax's ``vtrace_td_error_and_advantage``
    and pgjax.vtrace_advantages do (the paper has λ = 1). At V = V^{π_ρ̄} with no cut,
    Σₐ μ Â ∇log π is the gradient IMPALA's actor follows.

    Args:
      mdp, target, behavior, values: as :func:`vtrace_expected_targets`.
      rho_bar, c_bar, lambda_, alpha: as there; they shape the successor's target v̂.
      pg_rho_bar: ρ̄_pg > 0 (∞ allowed), clips the ratio that weights the advantage.
      horizon, cut_as_termination: as :func:`vtrace_expected_targets`.

    Returns:
      ``[S, A]``; 0 on terminal states and at actions μ never takes (μ(a|s) = 0: the
      data hold no such step, and every expectation over μ weights it by 0).
    """
    fn = "vtrace_expected_pg_advantages"
    horizon = _horizon(horizon, cut_as_termination, fn)
    mdp, target, behavior, values = _checked(fn, mdp, target, behavior, values, "values", "S")
    settings = _vtrace_settings(fn, values.dtype, rho_bar, c_bar, lambda_, alpha)
    pg_rho_bar = _scalar(pg_rho_bar, fn, "pg_rho_bar", values.dtype, positive=True)
    rho, c, lam, leak = settings
    advantages, _ = _vtrace_pg_advantages(
        mdp,
        target,
        behavior,
        values,
        rho,
        c,
        pg_rho_bar,
        lam,
        leak,
        horizon,
        bool(cut_as_termination),
    )
    return advantages


def vtrace_expected_gradient(
    mdp: TabularMDP,
    policy_fn: Callable[[PyTree], jax.Array],
    theta: PyTree,
    behavior: ArrayLike,
    values: ArrayLike,
    state_weights: ArrayLike,
    *,
    rho_bar: ArrayLike = 1.0,
    c_bar: ArrayLike = 1.0,
    pg_rho_bar: ArrayLike = 1.0,
    lambda_: ArrayLike = 1.0,
    alpha: ArrayLike = 1.0,
    horizon: int | None = None,
    cut_as_termination: bool = False,
) -> PyTree:
    """Σ_s w(s) Σₐ μ(a|s)·Â(s, a)·∇θ log π_θ(a|s), V-trace's expected policy gradient.

    Â = :func:`vtrace_expected_pg_advantages` at π = π_θ, held fixed (it weights the
    score only, as the sampled advantages are under stop_gradient), contracted with the
    policy's Jacobian in one vector–Jacobian product (μ Â ∇log π = (μ Â / π) ∇π). With
    w(s) the expected number of visits to s per batch (e.g. the behaviour's discounted
    or undiscounted visitation), it is the expectation of Σₜ Âₜ ∇θ log π_θ(aₜ|xₜ) over
    data from μ.

    Args:
      mdp: a :class:`TabularMDP`.
      policy_fn: θ ↦ π_θ, a differentiable function returning ``[S, A]`` (the target).
      theta: the parameters (any pytree `policy_fn` takes).
      behavior: ``[S, A]`` μ(a|s).
      values: ``[S]`` V(s).
      state_weights: ``[S]`` w(s).
      rho_bar, c_bar, pg_rho_bar, lambda_, alpha: as :func:`vtrace_expected_pg_advantages`.
      horizon, cut_as_termination: as :func:`vtrace_expected_pg_advantages`.

    Returns:
      The gradient, shaped like `theta`.
    """
    fn = "vtrace_expected_gradient"
    horizon = _horizon(horizon, cut_as_termination, fn)
    policy_fn = tabular._policy_function(policy_fn, fn)
    checked_mdp = tabular._checked_mdp(mdp, fn)  # before policy_fn runs on a malformed MDP
    weights = tabular._float_array(state_weights, fn, "state_weights")
    tabular._shape(weights, checked_mdp.start.shape, fn, "state_weights", "w[s] shaped [S] =")
    policy_out, pullback = jax.vjp(policy_fn, theta)
    checked_mdp, target, behavior, values = _checked(
        fn, checked_mdp, jax.lax.stop_gradient(policy_out), behavior, values, "values", "S"
    )
    settings = _vtrace_settings(fn, values.dtype, rho_bar, c_bar, lambda_, alpha)
    pg_rho_bar = _scalar(pg_rho_bar, fn, "pg_rho_bar", values.dtype, positive=True)
    rho, c, lam, leak = settings
    _, weighted = _vtrace_pg_advantages(
        checked_mdp,
        target,
        behavior,
        values,
        rho,
        c,
        pg_rho_bar,
        lam,
        leak,
        horizon,
        bool(cut_as_termination),
    )
    # μ Â ∇log π = (μ Â / π) ∇π; where π = 0, ρ^pg = 0 and so μ Â = 0
    on = target > 0
    cotangent = jnp.where(on, weighted / jnp.where(on, target, 1.0), 0.0)
    cotangent = jax.lax.stop_gradient(weights.astype(values.dtype)[:, None] * cotangent)
    (gradient,) = pullback(cotangent.astype(policy_out.dtype))
    return gradient


def retrace_expected_targets(
    mdp: TabularMDP,
    target: ArrayLike,
    behavior: ArrayLike,
    q: ArrayLike,
    *,
    lambda_: ArrayLike,
    c_bar: ArrayLike = 1.0,
    horizon: int | None = None,
    cut_as_termination: bool = False,
) -> jax.Array:
    """E_μ[Gₜ | xₜ = s, aₜ = a], the expected Retrace target, for any action values Q.

    G = b + B(G − Q) over the S·A pairs (module docstring; Munos et al. 2016), iterated
    for a trace of n = `horizon` steps (G⁽¹⁾ = r + γ P D E_π Q, the one-step expected
    SARSA target) or solved with no cut. At Q = :func:`action_values` of π it returns Q
    for every horizon, c̄ and λ.

    Args:
      mdp: a :class:`TabularMDP`.
      target: ``[S, A]`` π(a|s).
      behavior: ``[S, A]`` μ(a|s).
      q: ``[S, A]`` Q(s, a) (rows of terminal states are never used).
      lambda_: λ in [0, 1]; c = λ min(c̄, π/μ).
      c_bar: c̄ > 0 (∞ allowed); Retrace proper is c̄ = 1.
      horizon: the number of steps n from (xₜ, aₜ) to the cut, where the target
        bootstraps from E_π Q(xₜ₊ₙ); None: no cut (a linear solve of size S·A).
      cut_as_termination: bootstrap 0 at the cut instead (needs a horizon).

    Returns:
      ``[S, A]``; 0 on terminal states.
    """
    fn = "retrace_expected_targets"
    horizon = _horizon(horizon, cut_as_termination, fn)
    mdp, target, behavior, q = _checked(fn, mdp, target, behavior, q, "q", "SA")
    lambda_ = _scalar(lambda_, fn, "lambda_", q.dtype, unit=True)
    c_bar = _scalar(c_bar, fn, "c_bar", q.dtype, positive=True)
    return _retrace_targets(
        mdp, target, behavior, q, lambda_, c_bar, horizon, bool(cut_as_termination)
    )
