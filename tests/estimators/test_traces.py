"""traces.py against numpy loops (tests/reference.py), against rlax, and its gradients.

Compilation is what costs here, so each test is one jitted program over one small
shape, with the parameter settings (γ, λ, ρ̄, c̄, α, ρ̄_pg) stacked and vmapped: a setting
is a traced argument, not a new compilation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import rlax

import pgjax
from tests import reference
from tests.conftest import tolerance
from tests.estimators import assert_input_error

T, A = 5, 3
INF = np.inf

# (γ, λ, ρ̄, c̄, α, ρ̄_pg): the defaults; ρ̄ > c̄ with a per-step γ; leaky with c̄ > ρ̄ and
# a per-step λ; untruncated with λ = 0; pure importance sampling (α = 0). A per-step
# entry is drawn per step (None here).
SETTINGS = [
    (0.9, 1.0, 1.0, 1.0, 1.0, 1.0),
    (None, 0.8, 2.0, 0.5, 1.0, 1.5),
    (0.7, None, 0.7, 1.3, 0.6, 0.9),
    (1.0, 0.0, INF, INF, 1.0, INF),
    (0.95, 0.9, 1.5, 1.0, 0.0, 2.0),
]
BAD_LAMBDA = 1.2  # a last, traced setting: λ outside [0, 1] must give NaN


def _rollout(seed, batch, dtype, consistent=True, p_truncated=0.2):
    """A random batch with terminations and truncations, and a discrete rollout's
    log-probabilities and action values (consistent: Q(xₜ₊₁, aₜ₊₁) is ``q_values[t+1]``)."""
    shape = (T, *batch)
    d = reference.random_batch(
        seed, shape, p_terminated=0.2, p_truncated=p_truncated, consistent=consistent
    )
    rng = np.random.default_rng(seed + 100)
    actions = rng.integers(0, A, size=(T + 1, *batch))
    q_table = rng.normal(size=(T + 1, *batch, A))
    pi = rng.dirichlet(np.ones(A), size=(T + 1, *batch)) * 0.8 + 0.2 / A
    mu = rng.dirichlet(np.ones(A), size=(T + 1, *batch)) * 0.8 + 0.2 / A

    def taken(table):
        return np.take_along_axis(table, actions[..., None], -1)[..., 0]

    d.update(
        log_probs=np.log(taken(pi)[:T]),
        behavior_log_probs=np.log(taken(mu)[:T]),
        q_values=taken(q_table)[:T],
        next_action_values=q_table[1:],
        next_policy_probs=pi[1:],
        # what rlax's retrace reads
        actions=actions.astype(np.int32),
        q_table=q_table,
        behavior_next=taken(mu)[1:],
    )
    floats = {k: v.astype(dtype) for k, v in d.items() if v.dtype == np.float64}
    return {**d, **floats}


def _settings(batch, dtype, bad=True):
    """The SETTINGS as stacked arrays (γ and λ per step, ``[K, T, *batch]``)."""
    rng = np.random.default_rng(7)
    shape = (T, *batch)
    rows = [list(s) for s in SETTINGS] + ([[0.9, BAD_LAMBDA, 1.0, 1.0, 1.0, 1.0]] if bad else [])
    columns = list(zip(*rows, strict=True))

    def per_step(values, low, high):
        return np.stack(
            [rng.uniform(low, high, shape) if v is None else np.full(shape, v) for v in values]
        ).astype(dtype)

    return dict(
        gamma=per_step(columns[0], 0.8, 1.0),
        lambda_=per_step(columns[1], 0.0, 1.0),
        rho_bar=np.array(columns[2], dtype),
        c_bar=np.array(columns[3], dtype),
        alpha=np.array(columns[4], dtype),
        pg_rho_bar=np.array(columns[5], dtype),
    )


def _outputs(p, d, truncated):
    """Every function of traces.py on batch `d` at setting `p`."""
    flags = dict(terminated=d["terminated"], truncated=truncated, gamma=p["gamma"])
    options = dict(lambda_=p["lambda_"], rho_bar=p["rho_bar"], c_bar=p["c_bar"], alpha=p["alpha"])
    ratios = (d["log_probs"], d["behavior_log_probs"])
    steps = (d["rewards"], d["values"], d["next_values"])
    q = (d["rewards"], d["q_values"])
    actions = (d["next_action_values"], d["next_policy_probs"])
    lam = dict(**flags, lambda_=p["lambda_"])
    adv = pgjax.vtrace_advantages(*ratios, *steps, **flags, **options, pg_rho_bar=p["pg_rho_bar"])
    return dict(
        vtrace=pgjax.vtrace(*ratios, *steps, **flags, **options),
        targets=adv.targets,
        td_errors=adv.td_errors,
        pg_advantages=adv.pg_advantages,
        importance_corrected_td_errors=pgjax.importance_corrected_td_errors(*ratios, *steps, **lam),
        retrace=pgjax.retrace(*ratios, *q, *actions, **lam, c_bar=p["c_bar"]),
        retrace_continuous=pgjax.retrace_continuous(
            *ratios, *q, d["next_values"], **lam, c_bar=p["c_bar"]
        ),
        tree_backup=pgjax.tree_backup(d["log_probs"], *q, *actions, **lam),
        q_lambda=pgjax.q_lambda(*q, *actions, **lam),
    )


_ARRAYS = (
    "log_probs",
    "behavior_log_probs",
    "rewards",
    "values",
    "next_values",
    "terminated",
    "truncated",
    "q_values",
    "next_action_values",
    "next_policy_probs",
)


@jax.jit
def _all_settings(p, d):
    return jax.vmap(lambda p: _outputs(p, d, d["truncated"]))(p)


def _references(d, p, k):
    """The numpy loops' answers at setting k."""
    at = {name: (v[k] if np.ndim(v) else v) for name, v in p.items()}
    at = {name: np.asarray(v, np.float64) for name, v in at.items()}
    flags = dict(terminated=d["terminated"], truncated=d["truncated"], gamma=at["gamma"])
    ratios = (d["log_probs"], d["behavior_log_probs"])
    steps = (d["rewards"], d["values"], d["next_values"])
    q = (d["rewards"], d["q_values"])
    actions = (d["next_action_values"], d["next_policy_probs"])
    lam = dict(**flags, lambda_=at["lambda_"])
    options = {name: at[name] for name in ("lambda_", "rho_bar", "c_bar", "alpha", "pg_rho_bar")}
    targets, errors, pg = reference.vtrace_advantages(*ratios, *steps, **flags, **options)
    return dict(
        vtrace=targets,
        targets=targets,
        td_errors=errors,
        pg_advantages=pg,
        importance_corrected_td_errors=reference.importance_corrected_td_errors(
            *ratios, *steps, **lam
        ),
        retrace=reference.retrace(*ratios, *q, *actions, **lam, c_bar=at["c_bar"]),
        retrace_continuous=reference.retrace_continuous(
            *ratios, *q, d["next_values"], **lam, c_bar=at["c_bar"]
        ),
        tree_backup=reference.tree_backup(d["log_probs"], *q, *actions, **lam),
        q_lambda=reference.q_lambda(*q, *actions, **lam),
    )


@pytest.mark.parametrize(
    "dtype, batch",
    [(np.float32, (3,)), (np.float64, (2, 2))],
    ids=["float32-[T,3]", "float64-[T,2,2]"],
)
def test_every_function_matches_its_numpy_loop(dtype, batch):
    with jax.enable_x64(dtype == np.float64):
        d = _rollout(0, batch, dtype)
        done = d["terminated"] | d["truncated"]
        assert d["terminated"].any() and d["truncated"].any()  # both kinds of episode end
        assert (~done[:-1]).any()  # and traces that run over several steps
        p = _settings(batch, dtype)
        got = jax.tree.map(np.asarray, _all_settings(p, {k: d[k] for k in _ARRAYS}))
    for name, out in got.items():
        assert out.dtype == dtype and out.shape == (len(SETTINGS) + 1, T, *batch), name
    for k in range(len(SETTINGS)):
        for name, want in _references(d, p, k).items():
            np.testing.assert_allclose(
                got[name][k], want, err_msg=f"{name}, setting {k}", **tolerance(dtype)
            )
    # a traced λ outside [0, 1]: NaN wherever a trace runs on (step t not ending its
    # episode), the one-step answer where it does not
    bad = len(SETTINGS)
    inside = ~done
    inside[-1] = False
    for name, out in got.items():
        assert np.isnan(out[bad][inside]).all(), name
        assert np.isfinite(out[bad][done]).all(), name


def test_vtrace_is_its_recursion_at_the_batch_edges():
    # Hand-checkable: one column, T = 3, ratios 2 (log 2 − 0), ρ̄ = 1.5, c̄ = 1: one
    # episode cut by a truncation at t = 1, then one step that the batch end cuts.
    log_2 = np.log(np.float32(2.0))
    out = pgjax.vtrace_advantages(
        np.full((3, 1), log_2, np.float32),
        np.zeros((3, 1), np.float32),
        np.array([[1.0], [2.0], [3.0]], np.float32),
        np.array([[0.5], [0.25], [1.0]], np.float32),
        np.array([[0.25], [4.0], [8.0]], np.float32),
        terminated=None,
        truncated=np.array([[False], [True], [False]]),
        gamma=0.5,
        rho_bar=1.5,
        pg_rho_bar=1.25,
    )
    delta = 1.5 * np.array([1 + 0.5 * 0.25 - 0.5, 2 + 0.5 * 4 - 0.25, 3 + 0.5 * 8 - 1.0])
    a1, a2 = delta[1], delta[2]
    a0 = delta[0] + 0.5 * 1.0 * a1
    np.testing.assert_allclose(out.td_errors[:, 0], [a0, a1, a2], rtol=1e-6)
    np.testing.assert_allclose(out.targets[:, 0], [0.5 + a0, 0.25 + a1, 1.0 + a2], rtol=1e-6)
    # v̂₁ = v₁ inside the episode (λ = 1); at the cut and the batch end, next_values
    pg = 1.25 * np.array([1 + 0.5 * (0.25 + a1) - 0.5, 2 + 0.5 * 4 - 0.25, 3 + 0.5 * 8 - 1.0])
    np.testing.assert_allclose(out.pg_advantages[:, 0], pg, rtol=1e-6)


# ------------------------------------------------------------------------ rlax


RLAX_SETTINGS = [  # (γ, λ, ρ̄, ρ̄_pg, α); rlax's c̄ is 1
    (0.9, 1.0, 1.0, 1.0, 1.0),
    (0.99, 0.8, 2.0, 0.5, 1.0),
    (0.8, 0.5, 0.7, 1.5, 0.6),
    (0.95, 0.0, 1.2, 1.0, 0.0),
]


@jax.jit
def _against_rlax(p, d):
    """(pgjax, rlax) of each comparable output, per setting; rlax vmapped over the batch."""

    def one_setting(gamma, lam, rho_bar, pg_rho_bar, alpha):
        term = d["terminated"]
        discount = gamma * (1.0 - term.astype(jnp.float32))  # rlax's only discount
        cut_as_end = gamma * (1.0 - (term | d["truncated"]).astype(jnp.float32))
        lp, lb = d["log_probs"], d["behavior_log_probs"]
        rhos = jnp.exp(lp - lb)
        r, v, nv = d["rewards"], d["values"], d["next_values"]
        flags = dict(terminated=term, truncated=d["truncated"], gamma=gamma)
        batch = lambda fn, *axes: jax.vmap(fn, in_axes=axes, out_axes=1)  # noqa: E731
        options = dict(lambda_=lam, clip_rho_threshold=rho_bar)
        vt = dict(lambda_=lam, rho_bar=rho_bar)
        # one call with α traced: V-trace itself where α = 1 (leaky: rlax's leaky_*)
        ours = pgjax.vtrace_advantages(
            lp, lb, r, v, nv, **flags, **vt, alpha=alpha, pg_rho_bar=pg_rho_bar
        )
        pg_options = dict(**options, clip_pg_rho_threshold=pg_rho_bar)
        rlax_adv = batch(
            lambda *a: rlax.vtrace_td_error_and_advantage(*a, **pg_options), 1, 1, 1, 1, 1
        )(v, nv, r, discount, rhos)
        rlax_leaky = batch(
            lambda *a: rlax.leaky_vtrace_td_error_and_advantage(*a, alpha=alpha, **pg_options),
            *(1,) * 5,
        )(v, nv, r, discount, rhos)

        def rlax_vtrace(disc):
            return batch(lambda *a: rlax.vtrace(*a, **options), *(1,) * 5)(v, nv, r, disc, rhos)

        rlax_leaky_errors = batch(
            lambda *a: rlax.leaky_vtrace(*a, alpha_=alpha, **options), *(1,) * 5
        )(v, nv, r, discount, rhos)

        # a consistent rollout for the Q targets and importance-corrected TD(λ)
        a, q_table = d["actions"], d["q_table"]
        q, q_next, pi_next = d["q_values"], d["next_action_values"], d["next_policy_probs"]
        lam_flags = dict(**flags, lambda_=lam)
        retrace = pgjax.retrace(lp, lb, r, q, q_next, pi_next, **lam_flags)
        rlax_retrace = batch(lambda *x: rlax.retrace(*x, lambda_=lam, eps=0.0), *(1,) * 8)(
            q_table[:-1], q_next, a[:-1], a[1:], r, discount, pi_next, d["behavior_next"]
        )
        continuous = pgjax.retrace_continuous(lp, lb, r, q, nv, **lam_flags)
        rlax_continuous = batch(lambda *x: rlax.retrace_continuous(*x, lambda_=lam), *(1,) * 6)(
            q, q[1:], nv, r, discount, (lp - lb)[1:]
        )
        greedy = jax.nn.one_hot(jnp.argmax(q_next, -1), A, dtype=jnp.float32)
        peng = pgjax.q_lambda(r, q_table[:-1].max(-1), q_next, greedy, **lam_flags)
        rlax_peng = batch(lambda *x: rlax.q_lambda(*x, lambda_=lam), *(1,) * 5)(
            q_table[:-1], a[:-1], r, discount, q_next
        )
        pi_taken = jnp.exp(lp[1:])  # π(aₜ₊₁|xₜ₊₁), of the consistent rollout
        tree = pgjax.tree_backup(lp, r, q, q_next, pi_next, **lam_flags)
        rlax_tree = batch(rlax.general_off_policy_returns_from_action_values, *(1,) * 6)(
            q_next, a[1:], r, discount, lam * jnp.concatenate([pi_taken, pi_taken[-1:]]), pi_next
        )
        plain = dict(  # rlax's V-trace, compared where α = 1
            vtrace=(ours.targets - v, rlax_vtrace(discount)),
            vtrace_td_error_and_advantage=(ours.td_errors, rlax_adv.errors),
            pg_advantage=(ours.pg_advantages, rlax_adv.pg_advantage),
        )
        pairs = dict(
            leaky_vtrace=(ours.targets - v, rlax_leaky_errors),
            leaky_vtrace_td_error_and_advantage=(ours.td_errors, rlax_leaky.errors),
            leaky_pg_advantage=(ours.pg_advantages, rlax_leaky.pg_advantage),
            retrace=(retrace - q, rlax_retrace),
            retrace_continuous=(continuous - q, rlax_continuous),
            q_lambda=(peng - q, rlax_peng),
            tree_backup=(tree, rlax_tree),
        )
        # rlax's one discount on a batch with truncations: the cut as a continuation
        # and as a termination
        wrong = dict(as_continuing=rlax_vtrace(discount), as_terminal=rlax_vtrace(cut_as_end))
        return plain, pairs, ours.td_errors, wrong

    return jax.vmap(one_setting)(*p)


def _rlax_inputs(truncated):
    d = _rollout(1, (3,), np.float32, consistent=False, p_truncated=0.3 * truncated)
    keep = _ARRAYS + ("actions", "q_table", "behavior_next")
    p = tuple(np.array(column, np.float32) for column in zip(*RLAX_SETTINGS, strict=True))
    return d, {k: d[k] for k in keep}, p


def test_every_function_agrees_with_rlax_without_truncation():
    d, inputs, p = _rlax_inputs(truncated=False)
    assert not d["truncated"].any() and d["terminated"].any()
    plain, pairs, _, _ = _against_rlax(p, inputs)
    alpha = p[-1]
    assert (alpha == 1).sum() >= 2 and (alpha < 1).sum() >= 2
    compared = {
        name: (ours[alpha == 1], theirs[alpha == 1]) for name, (ours, theirs) in plain.items()
    }
    for name, (ours, theirs) in {**compared, **pairs}.items():
        ours, theirs = np.asarray(ours), np.asarray(theirs)
        assert np.all(np.isfinite(ours)), name
        # float32 rounding of the same sums (ratios up to 15, sums of a few terms)
        np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-5, err_msg=name)
    # leaky V-trace differs from V-trace where α < 1: the leaky comparison saw it
    assert not np.allclose(pairs["leaky_vtrace"][1][alpha < 1], plain["vtrace"][1][alpha < 1])


def test_rlax_one_discount_gets_a_truncated_batch_wrong_and_pgjax_does_not():
    d, inputs, p = _rlax_inputs(truncated=True)
    assert d["truncated"][:-1].any()
    _, _, ours, wrong = _against_rlax(p, inputs)
    for k, (gamma, lam, rho_bar, _, alpha) in enumerate(RLAX_SETTINGS):
        flags = dict(terminated=d["terminated"], truncated=d["truncated"], gamma=gamma)
        arrays = [d[name] for name in _ARRAYS[:5]]

        def truth(alpha, flags=flags, lam=lam, rho_bar=rho_bar, arrays=arrays):
            options = dict(lambda_=lam, rho_bar=rho_bar, alpha=alpha)
            return reference.vtrace_advantages(*arrays, **flags, **options)[1]

        np.testing.assert_allclose(ours[k], truth(alpha), rtol=1e-5, atol=1e-5)
        want = truth(1.0)  # of rlax's (not leaky) V-trace
        # rlax, the cut passed either way, misses by far more than rounding; a cut that
        # is followed by another step of the batch is where it goes wrong
        for how, errors in wrong.items():
            miss = np.abs(np.asarray(errors[k]) - want)
            if how == "as_continuing" and lam == 0:  # one-step: no trace crosses the cut
                np.testing.assert_allclose(miss, 0.0, atol=1e-5)
                continue
            assert miss.max() > 1e-2, (how, k)
            affected = np.zeros_like(miss, bool)
            for b in range(miss.shape[1]):
                cuts = np.flatnonzero(d["truncated"][:-1, b])
                if cuts.size:
                    affected[: cuts.max() + 1, b] = True
            np.testing.assert_allclose(miss[~affected], 0.0, atol=1e-5)


# ------------------------------------------------------------------------ gradients


@jax.jit
def _derivatives(d):
    """Forward derivatives of every output along the ratios, the value arrays, and
    the value arrays scaled with themselves, with the targets stopped and not."""
    term, trunc = d["terminated"], d["truncated"]
    flags = dict(terminated=term, truncated=trunc, gamma=0.9, lambda_=0.8)

    def outputs(lp, lb, r, v, nv, q, q_next, pi_next, differentiate):
        opts = dict(**flags, differentiate_targets=differentiate)
        adv = pgjax.vtrace_advantages(lp, lb, r, v, nv, **opts, rho_bar=1.5, alpha=0.7)
        return dict(
            vtrace=pgjax.vtrace(lp, lb, r, v, nv, **opts, c_bar=0.8),
            targets=adv.targets,
            td_errors=adv.td_errors,
            pg_advantages=adv.pg_advantages,
            importance_corrected_td_errors=pgjax.importance_corrected_td_errors(
                lp, lb, r, v, nv, **opts
            ),
            retrace=pgjax.retrace(lp, lb, r, q, q_next, pi_next, **opts),
            retrace_continuous=pgjax.retrace_continuous(lp, lb, r, q, nv, **opts),
            tree_backup=pgjax.tree_backup(lp, r, q, q_next, pi_next, **opts),
            q_lambda=pgjax.q_lambda(r, q, q_next, pi_next, **opts),
        )

    x = tuple(
        d[k]
        for k in (
            "log_probs",
            "behavior_log_probs",
            "rewards",
            "values",
            "next_values",
            "q_values",
            "next_action_values",
            "next_policy_probs",
        )
    )
    zero = jax.tree.map(jnp.zeros_like, x)
    ones = jax.tree.map(jnp.ones_like, x)
    along = {
        "ratios": (ones[0], -ones[1]) + zero[2:],  # log π − log μ up by 2
        "values": zero[:3] + (ones[3],) + zero[4:],  # V(xₜ) only
        "scaled": zero[:2] + x[2:7] + zero[7:],  # r, V, V', Q: tangent = primal
        "policy": zero[:7] + x[7:],  # π(·|xₜ₊₁) in Eₜ
    }
    tangents = jax.tree.map(lambda *t: jnp.stack(t), *along.values())
    results = {}
    for differentiate in (False, True):

        def f(*x, differentiate=differentiate):
            return outputs(*x, differentiate)

        # one batched forward derivative for the four directions
        derivatives = jax.vmap(lambda t, f=f: jax.jvp(f, x, tuple(t))[1])(tangents)
        results[differentiate] = {
            name: jax.tree.map(lambda y, i=i: y[i], derivatives) for i, name in enumerate(along)
        }
        results[differentiate]["value"] = f(*x)

        # and reverse mode: ∂Σ td_errors/∂V
        def td_sum(v, differentiate=differentiate):
            lp, lb, r, _, nv = x[:5]
            opts = dict(**flags, differentiate_targets=differentiate)
            return jnp.sum(pgjax.vtrace_advantages(lp, lb, r, v, nv, **opts).td_errors)

        results[differentiate]["grad_td_values"] = jax.grad(td_sum)(x[3])
    return results


def test_where_gradients_stop():
    d = _rollout(2, (3,), np.float32)
    got = jax.tree.map(np.asarray, _derivatives({k: d[k] for k in _ARRAYS}))
    stopped, open_ = got[False], got[True]
    errors = ("td_errors", "importance_corrected_td_errors")
    for name in stopped["value"]:
        # ratios and traces never carry gradient, in either mode
        np.testing.assert_array_equal(stopped["ratios"][name], 0.0, err_msg=name)
        np.testing.assert_array_equal(open_["ratios"][name], 0.0, err_msg=name)
        if name == "pg_advantages":  # entirely stopped, in either mode
            for mode in (stopped, open_):
                for along in ("values", "scaled", "policy"):
                    np.testing.assert_array_equal(mode[along][name], 0.0, err_msg=name)
            continue
        if name in errors:  # the default keeps exactly −∇V(xₜ)
            np.testing.assert_array_equal(stopped["values"][name], -1.0, err_msg=name)
            np.testing.assert_array_equal(stopped["scaled"][name], -d["values"], err_msg=name)
        else:  # targets: nothing by default
            for along in ("values", "scaled", "policy"):
                np.testing.assert_array_equal(stopped[along][name], 0.0, err_msg=name)
        # differentiated: the targets are linear in (r, V, V', Q) at fixed ratios, so the
        # derivative along the inputs themselves is the output (Euler's theorem)
        np.testing.assert_allclose(
            open_["scaled"][name], open_["value"][name], rtol=1e-5, atol=1e-5, err_msg=name
        )
    for name in ("retrace", "tree_backup", "q_lambda"):  # π(·|xₜ₊₁) enters Eₜ
        assert np.abs(open_["policy"][name]).max() > 1e-3, name
    np.testing.assert_array_equal(stopped["grad_td_values"], -1.0)
    assert not np.allclose(open_["grad_td_values"], -1.0)


# ------------------------------------------------------------------ extreme ratios


def test_extreme_log_ratio_gaps_stay_finite():
    # gaps log π − log μ of ±1e4 and ±inf (log-probs that are all ≤ 0), on the shapes
    # and settings of the numpy test (no new compilation)
    d = _rollout(3, (3,), np.float32)
    gaps = np.array([-1e4, 1e4, -np.inf, np.inf, 0.0], np.float32)
    lp = np.zeros((T, 3), np.float32)
    lb = np.zeros((T, 3), np.float32)
    for t in range(T):
        for b in range(3):
            gap = gaps[(t + b) % len(gaps)] if b < 2 else gaps[1]  # column 2: all 1e4
            (lb if gap > 0 else lp)[t, b] = -abs(gap)
    d.update(log_probs=lp, behavior_log_probs=lb)
    inputs = {k: d[k] for k in _ARRAYS}
    got = jax.tree.map(np.asarray, _all_settings(_settings((3,), np.float32), inputs))
    for name, out in got.items():
        for k, (_, _, rho_bar, c_bar, alpha, pg_rho_bar) in enumerate(SETTINGS):
            assert not np.isnan(out[k]).any(), (name, k)
            bounded = alpha == 1 and max(rho_bar, c_bar, pg_rho_bar) < INF
            if name in ("retrace", "retrace_continuous"):
                bounded = c_bar < INF
            if name == "importance_corrected_td_errors":
                bounded = False  # untruncated ratios: e^L per step overflows
            if name in ("tree_backup", "q_lambda") or bounded:
                assert np.isfinite(out[k]).all(), (name, k)
    # with ρ̄ = c̄ = 1 the huge ratios are cut to 1: V-trace is then the on-policy
    # λ-return (setting 0: γ = 0.9, λ = 1) where every gap is +1e4 (column 2)
    column = {k: d[k][:, 2] for k in ("rewards", "values", "next_values")}
    flags = {k: d[k][:, 2] for k in ("terminated", "truncated")}
    gae = reference.gae(
        column["rewards"], column["values"], column["next_values"], **flags,
        gamma=0.9, lambda_=1.0,
    )  # fmt: skip
    np.testing.assert_allclose(got["targets"][0][:, 2], gae + column["values"], rtol=1e-5)


# ----------------------------------------------------------------------- bad input


def _bad_calls():
    d = _rollout(4, (3,), np.float32)
    lp, lb, r, v, nv = (d[k] for k in _ARRAYS[:5])
    q, qn, pn = d["q_values"], d["next_action_values"], d["next_policy_probs"]
    flags = dict(terminated=d["terminated"], truncated=None, gamma=0.9)
    lam = dict(**flags, lambda_=0.9)
    return [
        ("vtrace", lambda: pgjax.vtrace(lp[:, :2], lb, r, v, nv, **flags), "log_probs",
         r"must have the shape of `rewards` \[T, \*batch\] = \(5, 3\), got \(5, 2\)"),
        ("vtrace", lambda: pgjax.vtrace(lp, lb, r, None, nv, **flags), "values", "is required"),
        ("vtrace", lambda: pgjax.vtrace(lp, lb, r, v, nv, **flags, rho_bar=0.0), "rho_bar",
         "must be greater than 0.0"),
        ("vtrace", lambda: pgjax.vtrace(lp, lb, r, v, nv, **flags, alpha=1.5), "alpha",
         r"must lie in \[0, 1\], got 1.5"),
        ("vtrace", lambda: pgjax.vtrace(lp, lb, r, v, nv, **flags, alpha=np.full(r.shape, 0.5)),
         "alpha", r"must be a scalar, got shape \(5, 3\)"),
        ("vtrace", lambda: pgjax.vtrace(lp, lb, r, v, nv, **flags, lambda_=-0.1), "lambda_",
         r"must lie in \[0, 1\]"),
        ("vtrace_advantages",
         lambda: pgjax.vtrace_advantages(lp, lb, r, v, nv, **flags, pg_rho_bar=np.ones(2)),
         "pg_rho_bar", "must be a scalar"),
        ("vtrace_advantages",
         lambda: pgjax.vtrace_advantages(lp, lb.astype(np.int32), r, v, nv, **flags),
         "behavior_log_probs", "must have a floating dtype"),
        ("importance_corrected_td_errors",
         lambda: pgjax.importance_corrected_td_errors(lp, lb, r, v, nv[1:], **lam),
         "next_values", "must have the shape of `rewards`"),
        ("retrace", lambda: pgjax.retrace(lp, lb, r, q, qn[..., 0], pn, **lam),
         "next_action_values", r"must be shaped \[T, \*batch, A\]"),
        ("retrace", lambda: pgjax.retrace(lp, lb, r, q, qn[:, :2], pn, **lam),
         "next_action_values",
         r"must be \[T, \*batch, A\] with \[T, \*batch\] the shape of `rewards` \(5, 3\), "
         r"got \(5, 2, 3\)"),
        ("retrace", lambda: pgjax.retrace(lp, lb, r, q, qn, pn[..., :2], **lam),
         "next_policy_probs", "must have the shape of `next_action_values`"),
        ("retrace", lambda: pgjax.retrace(lp, lb, r, q, qn, pn, **lam, c_bar=-1.0),
         "c_bar", "must be greater than 0.0"),
        ("retrace_continuous",
         lambda: pgjax.retrace_continuous(lp, lb, r, q, None, **lam), "next_values",
         "is required"),
        ("tree_backup", lambda: pgjax.tree_backup(None, r, q, qn, pn, **lam), "log_probs",
         "is required"),
        ("q_lambda", lambda: pgjax.q_lambda(r, q, qn, pn.astype(np.int32), **lam),
         "next_policy_probs", "must have a floating dtype"),
        ("q_lambda", lambda: pgjax.q_lambda(r, None, qn, pn, **lam), "q_values", "is required"),
    ]  # fmt: skip


@pytest.mark.parametrize("case", range(len(_bad_calls())))
def test_bad_input_is_one_line_naming_the_argument(case):
    function, call, argument, match = _bad_calls()[case]
    error = assert_input_error(call, pgjax.InputError, match, function=function)
    assert error.argument == argument, str(error)


def test_lambda_is_a_required_keyword_of_the_q_targets():
    d = _rollout(4, (3,), np.float32)
    with pytest.raises(TypeError, match="lambda_"):
        pgjax.q_lambda(
            d["rewards"], d["q_values"], d["next_action_values"], d["next_policy_probs"],
            terminated=None, truncated=None, gamma=0.9,
        )  # fmt: skip
