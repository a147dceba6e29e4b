"""Plain-numpy reference implementations, written from the definitions.

Nothing here shares code or recursions with pgjax: each quantity is an explicit sum
over one episode at a time (episodes found by scanning the flags), in float64. Every
array is ``[T, *batch]``; each batch column is processed on its own. Signatures follow
pgjax's calling convention (arrays positional, flags, γ, λ and n keyword-only), so a test
can pass one set of arguments to both.
"""

from __future__ import annotations

import numpy as np


def _columns(*arrays):
    """Yields (index, 1-D column of each array) over all trailing batch positions."""
    shape = arrays[0].shape
    for index in np.ndindex(*shape[1:]):
        yield index, [None if a is None else a[(slice(None),) + index] for a in arrays]


def _segments(done):
    """Inclusive (start, end) of each episode in a 1-D done column; the last may be cut."""
    segments, start = [], 0
    for t, d in enumerate(done):
        if d or t == len(done) - 1:
            segments.append((start, t))
            start = t + 1
    return segments


def _full(x, shape):
    return np.broadcast_to(np.asarray(x, np.float64), shape).astype(np.float64)


def _discount(gamma, t, k):
    """Π_{i=t}^{k-1} γᵢ (1 for k = t)."""
    return float(np.prod(gamma[t:k]))


def _flags(flags, shape):
    """A flag array as numpy booleans; None (no step flagged) as all False."""
    return np.zeros(shape, bool) if flags is None else np.asarray(flags).astype(bool)


def _prepare(rewards, terminated, truncated, gamma, *others):
    rewards = np.asarray(rewards, np.float64)
    term = _flags(terminated, rewards.shape)
    trunc = _flags(truncated, rewards.shape)
    gamma = _full(gamma, rewards.shape)
    others = [None if o is None else np.asarray(o, np.float64) for o in others]
    return rewards, term, trunc, gamma, others


def _return_from(t, end, r, term, gamma, next_values, last):
    """Σ_{k=t}^{last} γ-discounted rewards plus the bootstrap after `last` (≤ end)."""
    total = sum(_discount(gamma, t, k) * r[k] for k in range(t, last + 1))
    if (last == end and term[end]) or next_values is None:
        return total
    return total + _discount(gamma, t, last + 1) * next_values[last]


def discounted_returns(rewards, next_values=None, *, terminated, truncated, gamma):
    r, term, trunc, gamma, (nv,) = _prepare(rewards, terminated, truncated, gamma, next_values)
    out = np.zeros_like(r)
    for index, (rc, tc, uc, gc, vc) in _columns(r, term, trunc, gamma, nv):
        for start, end in _segments(tc | uc):
            for t in range(start, end + 1):
                out[(t,) + index] = _return_from(t, end, rc, tc, gc, vc, end)
    return out


def episode_returns(rewards, next_values=None, *, terminated, truncated, gamma):
    r, term, trunc, gamma, (nv,) = _prepare(rewards, terminated, truncated, gamma, next_values)
    out = np.zeros_like(r)
    for index, (rc, tc, uc, gc, vc) in _columns(r, term, trunc, gamma, nv):
        for start, end in _segments(tc | uc):
            total = _return_from(start, end, rc, tc, gc, vc, end)
            out[(slice(start, end + 1),) + index] = total
    return out


def discount_weights(*, terminated, truncated, gamma):
    shape = np.shape(truncated if terminated is None else terminated)
    term = _flags(terminated, shape)
    trunc = _flags(truncated, shape)
    gamma = _full(gamma, term.shape)
    out = np.zeros(term.shape)
    for index, (tc, uc, gc) in _columns(term, trunc, gamma):
        for start, end in _segments(tc | uc):
            for t in range(start, end + 1):
                out[(t,) + index] = _discount(gc, start, t)
    return out


def n_step_returns(rewards, next_values, *, terminated, truncated, gamma, n):
    r, term, trunc, gamma, (nv,) = _prepare(rewards, terminated, truncated, gamma, next_values)
    out = np.zeros_like(r)
    for index, (rc, tc, uc, gc, vc) in _columns(r, term, trunc, gamma, nv):
        for start, end in _segments(tc | uc):
            for t in range(start, end + 1):
                last = min(t + n - 1, end)
                out[(t,) + index] = _return_from(t, end, rc, tc, gc, vc, last)
    return out


def td_errors(rewards, values, next_values, *, terminated, truncated, gamma):
    """δₜ; truncation does not enter it (`next_values` is the true successor's value)."""
    r, term, _, gamma, (v, nv) = _prepare(
        rewards, terminated, truncated, gamma, values, next_values
    )
    return r + gamma * np.where(term, 0.0, nv) - v


def lambda_returns(rewards, next_values, *, terminated, truncated, gamma, lambda_):
    """The λ-return as its mixture of n-step returns (Sutton & Barto, eq. 12.3)."""
    r, term, trunc, gamma, (nv, lam) = _prepare(
        rewards, terminated, truncated, gamma, next_values, _full(lambda_, np.shape(rewards))
    )
    out = np.zeros_like(r)
    for index, (rc, tc, uc, gc, vc, lc) in _columns(r, term, trunc, gamma, nv, lam):
        for start, end in _segments(tc | uc):
            for t in range(start, end + 1):
                horizon = end - t + 1
                total = 0.0
                for n in range(1, horizon + 1):
                    weight = float(np.prod(lc[t : t + n - 1]))
                    if n < horizon:
                        weight *= 1.0 - lc[t + n - 1]
                    total += weight * _return_from(t, end, rc, tc, gc, vc, t + n - 1)
                out[(t,) + index] = total
    return out


def gae(rewards, values, next_values, *, terminated, truncated, gamma, lambda_):
    """Âₜ = Σ_{k=t}^{end} (Π_{i=t}^{k-1} γᵢλᵢ) δₖ within step t's episode."""
    deltas = td_errors(
        rewards, values, next_values, terminated=terminated, truncated=truncated, gamma=gamma
    )
    gamma = _full(gamma, deltas.shape)
    decay = gamma * _full(lambda_, deltas.shape)
    term = _flags(terminated, deltas.shape)
    trunc = _flags(truncated, deltas.shape)
    out = np.zeros_like(deltas)
    for index, (dc, kc, tc, uc) in _columns(deltas, decay, term, trunc):
        for start, end in _segments(tc | uc):
            for t in range(start, end + 1):
                out[(t,) + index] = sum(_discount(kc, t, k) * dc[k] for k in range(t, end + 1))
    return out


def _log_ratios(log_probs, behavior_log_probs):
    return np.asarray(log_probs, np.float64) - np.asarray(behavior_log_probs, np.float64)


def per_decision_ratios(log_probs, behavior_log_probs, *, terminated, truncated):
    """ρ_{t₀:t} = Π_{k=t₀}^{t} exp(log πₖ − log μₖ) from step t's episode start t₀."""
    log_rho = _log_ratios(log_probs, behavior_log_probs)
    term = _flags(terminated, log_rho.shape)
    trunc = _flags(truncated, log_rho.shape)
    out = np.zeros_like(log_rho)
    for index, (lc, tc, uc) in _columns(log_rho, term, trunc):
        for start, end in _segments(tc | uc):
            for t in range(start, end + 1):
                out[(t,) + index] = float(np.prod(np.exp(lc[start : t + 1])))
    return out


def trajectory_ratios(log_probs, behavior_log_probs, *, terminated, truncated):
    """Π_{k∈τ} exp(log πₖ − log μₖ) over step t's whole episode τ."""
    log_rho = _log_ratios(log_probs, behavior_log_probs)
    term = _flags(terminated, log_rho.shape)
    trunc = _flags(truncated, log_rho.shape)
    out = np.zeros_like(log_rho)
    for index, (lc, tc, uc) in _columns(log_rho, term, trunc):
        for start, end in _segments(tc | uc):
            out[(slice(start, end + 1),) + index] = float(np.prod(np.exp(lc[start : end + 1])))
    return out


def per_decision_returns(
    log_probs, behavior_log_probs, rewards, next_values=None, *, terminated, truncated, gamma
):
    """Ĝₜ = Σ_{k=t}^{end} (Π_{i=t}^{k−1} γᵢ) ρ_{t₀:k} rₖ, plus (Π_{i=t}^{end} γᵢ) ρ_{t₀:end}
    V(s_{end+1}) where the episode is cut (not terminated) and `next_values` is given."""
    ratios = per_decision_ratios(
        log_probs, behavior_log_probs, terminated=terminated, truncated=truncated
    )
    r, term, trunc, gamma, (nv,) = _prepare(rewards, terminated, truncated, gamma, next_values)
    out = np.zeros_like(r)
    for index, (rc, tc, uc, gc, wc, vc) in _columns(r, term, trunc, gamma, ratios, nv):
        for start, end in _segments(tc | uc):
            for t in range(start, end + 1):
                total = sum(_discount(gc, t, k) * wc[k] * rc[k] for k in range(t, end + 1))
                if vc is not None and not tc[end]:
                    total += _discount(gc, t, end + 1) * wc[end] * vc[end]
                out[(t,) + index] = total
    return out


def random_batch(seed, shape, *, p_terminated=0.1, p_truncated=0.1, consistent=True):
    """Random rollout-like data with episode ends mid-batch.

    With `consistent`, values come from one per-state value sequence as in a real
    auto-resetting rollout: next_values[t] == values[t+1] except where step t ended an
    episode, where next_values[t] is the value of the true final state.
    """
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=shape)
    terminated = rng.random(shape) < p_terminated
    truncated = (rng.random(shape) < p_truncated) & ~terminated
    states = rng.normal(size=(shape[0] + 1,) + tuple(shape[1:]))
    values = states[:-1]
    if consistent:
        final = rng.normal(size=shape)
        next_values = np.where(terminated | truncated, final, states[1:])
    else:
        next_values = rng.normal(size=shape)
    return dict(
        rewards=rewards,
        values=values,
        next_values=next_values,
        terminated=terminated,
        truncated=truncated,
    )


# ------------------------------------------------ off-policy multi-step corrections
# Written from the papers' sum forms (Espeholt et al. 2018, eq. 1; Munos et al. 2016,
# eq. 3-4), one episode segment at a time, with products of traces taken explicitly.


def _trace_inputs(log_probs, behavior_log_probs, rewards, terminated, truncated, gamma, lambda_):
    r, term, trunc, gamma, _ = _prepare(rewards, terminated, truncated, gamma)
    lam = _full(lambda_, r.shape)
    ratio = None
    if behavior_log_probs is not None:
        ratio = np.exp(_log_ratios(log_probs, behavior_log_probs))
    return r, term, trunc, gamma, lam, ratio


def _leaky(ratio, bar, alpha):
    """α·min(bar, ρ) + (1 − α)·ρ (Zahavy et al. 2020; α = 1 is V-trace's min(bar, ρ))."""
    return alpha * np.minimum(bar, ratio) + (1.0 - alpha) * ratio


def vtrace_advantages(
    log_probs,
    behavior_log_probs,
    rewards,
    values,
    next_values,
    *,
    terminated,
    truncated,
    gamma,
    lambda_=1.0,
    rho_bar=1.0,
    c_bar=1.0,
    alpha=1.0,
    pg_rho_bar=1.0,
):
    """(vₛ, vₛ − V(xₛ), ρ^pg_s(rₛ + γ(1−termₛ)v̂ₛ₊₁ − V(xₛ))) with
    vₛ = V(xₛ) + Σ_{t=s}^{end} (Π_{i=s}^{t−1} γᵢcᵢ) ρₜδₜ, cᵢ = λᵢ·(leaky) min(c̄, ρᵢ), and
    v̂ₛ₊₁ = λₛvₛ₊₁ + (1 − λₛ)V(xₛ₊₁) inside the episode, V'ₛ at its end."""
    r, term, trunc, gamma, lam, ratio = _trace_inputs(
        log_probs, behavior_log_probs, rewards, terminated, truncated, gamma, lambda_
    )
    v, nv = np.asarray(values, np.float64), np.asarray(next_values, np.float64)
    rho = _leaky(ratio, rho_bar, alpha)
    c = lam * _leaky(ratio, c_bar, alpha)
    pg_rho = _leaky(ratio, pg_rho_bar, alpha)
    delta = rho * (r + gamma * np.where(term, 0.0, nv) - v)
    targets, pg = np.zeros_like(r), np.zeros_like(r)
    columns = _columns(term, trunc, gamma, c, delta, v, nv, r, lam, pg_rho)
    for index, (tc, uc, gc, cc, dc, vc, nvc, rc, lc, pc) in columns:
        for start, end in _segments(tc | uc):
            for s in range(start, end + 1):
                total = 0.0
                for t in range(s, end + 1):
                    total += float(np.prod(gc[s:t] * cc[s:t])) * dc[t]
                targets[(s,) + index] = vc[s] + total
            for s in range(start, end + 1):
                if s < end:
                    following = targets[(s + 1,) + index]
                    v_hat = lc[s] * following + (1.0 - lc[s]) * vc[s + 1]
                else:
                    v_hat = nvc[s]
                bootstrap = 0.0 if tc[s] else gc[s] * v_hat
                pg[(s,) + index] = pc[s] * (rc[s] + bootstrap - vc[s])
    return targets, targets - v, pg


def vtrace(log_probs, behavior_log_probs, rewards, values, next_values, **kwargs):
    return vtrace_advantages(log_probs, behavior_log_probs, rewards, values, next_values, **kwargs)[
        0
    ]


def importance_corrected_td_errors(
    log_probs, behavior_log_probs, rewards, values, next_values, **kwargs
):
    """Σ_{t=s}^{end} (Π_{i=s}^{t−1} γᵢλᵢρᵢ) ρₜδₜ with untruncated ratios (Precup et al. 2000)."""
    unbounded = dict(rho_bar=np.inf, c_bar=np.inf)
    out = vtrace_advantages(
        log_probs, behavior_log_probs, rewards, values, next_values, **kwargs, **unbounded
    )
    return out[1]


def _off_policy_returns(r, term, trunc, gamma, lam, q_values, expected, kappa):
    """Gₛ = Q(xₛ, aₛ) + Σ_{t=s}^{end} (Π_{i=s}^{t−1} γᵢλᵢκᵢ₊₁)(rₜ + γₜEₜ − Q(xₜ, aₜ)),
    with γₜEₜ = 0 where xₜ₊₁ is terminal (Munos et al. 2016, eq. 3)."""
    q = np.asarray(q_values, np.float64)
    error = r + gamma * np.where(term, 0.0, expected) - q
    out = np.zeros_like(r)
    for index, (tc, uc, gc, lc, kc, ec, qc) in _columns(term, trunc, gamma, lam, kappa, error, q):
        for start, end in _segments(tc | uc):
            for s in range(start, end + 1):
                total = qc[s]
                for t in range(s, end + 1):
                    total += float(np.prod(gc[s:t] * lc[s:t] * kc[s + 1 : t + 1])) * ec[t]
                out[(s,) + index] = total
    return out


def _expected(next_action_values, next_policy_probs):
    q = np.asarray(next_action_values, np.float64)
    return np.einsum("...a,...a->...", np.asarray(next_policy_probs, np.float64), q)


def retrace(
    log_probs,
    behavior_log_probs,
    rewards,
    q_values,
    next_action_values,
    next_policy_probs,
    *,
    terminated,
    truncated,
    gamma,
    lambda_,
    c_bar=1.0,
):
    r, term, trunc, gamma, lam, ratio = _trace_inputs(
        log_probs, behavior_log_probs, rewards, terminated, truncated, gamma, lambda_
    )
    expected = _expected(next_action_values, next_policy_probs)
    kappa = np.minimum(c_bar, ratio)
    return _off_policy_returns(r, term, trunc, gamma, lam, q_values, expected, kappa)


def retrace_continuous(
    log_probs,
    behavior_log_probs,
    rewards,
    q_values,
    next_values,
    *,
    terminated,
    truncated,
    gamma,
    lambda_,
    c_bar=1.0,
):
    r, term, trunc, gamma, lam, ratio = _trace_inputs(
        log_probs, behavior_log_probs, rewards, terminated, truncated, gamma, lambda_
    )
    kappa = np.minimum(c_bar, ratio)
    nv = np.asarray(next_values, np.float64)
    return _off_policy_returns(r, term, trunc, gamma, lam, q_values, nv, kappa)


def tree_backup(
    log_probs,
    rewards,
    q_values,
    next_action_values,
    next_policy_probs,
    *,
    terminated,
    truncated,
    gamma,
    lambda_,
):
    r, term, trunc, gamma, lam, _ = _trace_inputs(
        log_probs, None, rewards, terminated, truncated, gamma, lambda_
    )
    expected = _expected(next_action_values, next_policy_probs)
    kappa = np.exp(np.asarray(log_probs, np.float64))
    return _off_policy_returns(r, term, trunc, gamma, lam, q_values, expected, kappa)


def q_lambda(
    rewards,
    q_values,
    next_action_values,
    next_policy_probs,
    *,
    terminated,
    truncated,
    gamma,
    lambda_,
):
    r, term, trunc, gamma, lam, _ = _trace_inputs(
        None, None, rewards, terminated, truncated, gamma, lambda_
    )
    expected = _expected(next_action_values, next_policy_probs)
    return _off_policy_returns(r, term, trunc, gamma, lam, q_values, expected, np.ones_like(r))
