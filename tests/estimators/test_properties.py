"""Property-based tests: the returns, advantages and off-policy ratios on thousands of cases.

The structure of every case is drawn by hypothesis (fixed, reproducible draws:
``derandomize=True``, no example database): T of 1, 2, 3, 5 or 8 with a trailing batch
of (), (k,) or (k, m); random terminated and truncated patterns, both flags set on the
same step included (then ``terminated`` wins: nothing is bootstrapped, as the
docstrings' γₜ(1 − terminatedₜ) factor says); γ and λ in [0, 1] with both ends drawn
exactly, as scalars or per-step arrays; n from 1 to T + 2; float32 and float64. Rewards,
values and log-probs are uniform floats from a numpy generator seeded by a drawn
integer. Each case is compared with the plain-numpy loops of :mod:`tests.reference`, or
with another estimator by an identity the docstrings state.

Cost: every new shape, dtype or static argument compiles a new XLA program, so shapes
come from the fixed set SHAPES, and one jitted function (`_estimators`) computes every
estimator of a case at once: all the properties share its few programs (6 shapes × 2
dtypes × scalar or per-step coefficients). The n-step estimators, whose n is static, have
their own. The estimators are called under ``jit`` (an eager call traces and compiles its
``lax.scan`` again each time, ~0.1 s, too slow for thousands of cases); eager and vmap
calls of the same functions are compared with the references and with the batched call
in test_returns.py and test_offpolicy.py, and test_inputs.py checks their errors in all
three modes. Most of the file's time is its compiles and hypothesis's draws: 37 CPU-s at
250 cases per property, 18.5 at the fast tier's 25 (EXAMPLES_VARIABLE below; -n 0,
measured side by side on the loaded 2-core AMD EPYC, 2026-12-24).
"""

from __future__ import annotations

import functools
import os
from typing import NamedTuple

import jax
import numpy as np
from hypothesis import event, example, given, settings
from hypothesis import strategies as st

import pgjax
from tests import reference

# T = 1 to 8 with each kind of trailing batch; T = 1 first, with and without a batch.
SHAPES = [(1,), (1, 2, 3), (2, 3), (3,), (5, 2, 2), (8, 3)]
DTYPES = [np.float32, np.float64]
# Cases drawn per property: 250 in CI and in the plain `python -m pytest -q`. The fast tier
# (README, "Tests") draws fewer, PGJAX_TESTS_PROPERTY_EXAMPLES=25, for a quick check while
# an estimator is changed; the @example cases (T = 1) run whatever the number.
EXAMPLES_VARIABLE = "PGJAX_TESTS_PROPERTY_EXAMPLES"
EXAMPLES = int(os.environ.get(EXAMPLES_VARIABLE) or 250)
if EXAMPLES < 1:
    raise ValueError(f"{EXAMPLES_VARIABLE} must be a positive number of examples, got {EXAMPLES}")

SETTINGS = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None)


class Case(NamedTuple):
    dtype: type
    rewards: np.ndarray
    values: np.ndarray
    next_values: np.ndarray
    log_probs: np.ndarray
    behavior_log_probs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    gamma: float | np.ndarray  # a Python float holds a value of `dtype` exactly
    lambda_: float | np.ndarray
    n: int

    @property
    def T(self) -> int:
        return self.rewards.shape[0]

    @property
    def flags(self) -> dict:
        return dict(terminated=self.terminated, truncated=self.truncated)


def _values_from_states(states, finals, terminated, truncated):
    """values[t] = V(sₜ) and next_values[t] = V(sₜ₊₁), equal to values[t+1] inside
    episodes and the value of the true final state where step t ended one."""
    return states[:-1], np.where(terminated | truncated, finals, states[1:])


def _bits(mask: int, shape) -> np.ndarray:
    """The bits of a drawn integer as a boolean array (bit i is entry i in C order)."""
    size = int(np.prod(shape))
    return ((mask >> np.arange(size)) & 1).astype(bool).reshape(shape)


@st.composite
def patterns(draw, shape):
    """A random boolean pattern, drawn bit by bit as integers (cheap to draw, and shrunk
    towards fewer set entries): one integer (each entry set with probability ½, all set
    and none set among the likely draws), or the AND of two or three (¼, ⅛)."""
    size = int(np.prod(shape))
    masks = draw(st.lists(st.integers(0, 2**size - 1), min_size=1, max_size=3))
    return _bits(functools.reduce(lambda a, b: a & b, masks), shape)


@st.composite
def cases(draw, *, consistent=None, n_at_least_T=False):
    """A Case; `consistent`: next_values[t] == values[t+1] inside episodes (None: drawn).

    The structure is drawn by hypothesis: dtype, shape, the flags, γ and λ (both ends
    exactly among them, scalar or per step), n; the rewards, values and log-probs are
    uniform floats from a numpy generator seeded by a drawn integer: drawing each float
    through hypothesis took most of the time, and no value of theirs is special to these
    estimators (theirs are γ, λ ∈ {0, 1} and the flags, which hypothesis draws).
    """
    dtype = draw(st.sampled_from(DTYPES))
    shape = draw(st.sampled_from(SHAPES))
    per_step = draw(st.booleans())
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    unit = st.sampled_from([0.0, 1.0]) | st.floats(0, 1, width=np.finfo(dtype).bits)

    def uniform(low, high, array_shape=shape):
        return rng.uniform(low, high, array_shape).astype(dtype)

    def coefficient():
        if not per_step:
            return float(dtype(draw(unit)))
        ones = draw(patterns(shape))
        zeros = draw(patterns(shape)) & ~ones
        return np.where(ones, 1, np.where(zeros, 0, uniform(0, 1))).astype(dtype)

    T = shape[0]
    terminated = draw(patterns(shape))
    truncated = draw(patterns(shape))
    states = uniform(-10, 10, (T + 1, *shape[1:]))
    finals = uniform(-10, 10)
    if consistent is None:
        consistent = draw(st.booleans())
    if consistent:
        values, next_values = _values_from_states(states, finals, terminated, truncated)
    else:
        values, next_values = states[1:], finals
    return Case(
        dtype=dtype,
        rewards=uniform(-10, 10),
        values=values,
        next_values=next_values,
        log_probs=uniform(-2, 0),  # |log ρ| ≤ 2, ρ_{t₀:t} ≤ e¹⁶
        behavior_log_probs=uniform(-2, 0),
        terminated=terminated,
        truncated=truncated,
        gamma=coefficient(),
        lambda_=coefficient(),
        n=draw(st.integers(T if n_at_least_T else 1, T + 2)),
    )


def fixed_case(shape, dtype, per_step, seed=0, n=1):
    """A Case from a numpy seed, with data consistent inside episodes, for @example."""
    rng = np.random.default_rng(seed)
    terminated = rng.random(shape) < 0.3
    truncated = rng.random(shape) < 0.3
    states = rng.uniform(-10, 10, (shape[0] + 1, *shape[1:])).astype(dtype)
    values, next_values = _values_from_states(
        states, rng.uniform(-10, 10, shape).astype(dtype), terminated, truncated
    )

    def coefficient(value):
        return rng.uniform(0, 1, shape).astype(dtype) if per_step else float(dtype(value))

    return Case(
        dtype=dtype,
        rewards=rng.uniform(-10, 10, shape).astype(dtype),
        values=values,
        next_values=next_values,
        log_probs=rng.uniform(-2, 0, shape).astype(dtype),
        behavior_log_probs=rng.uniform(-2, 0, shape).astype(dtype),
        terminated=terminated,
        truncated=truncated,
        gamma=coefficient(0.9),
        lambda_=coefficient(0.7),
        n=n,
    )


# Whatever hypothesis draws, every property also runs on T = 1, alone and with a batch.
ONE_STEP = [
    fixed_case((1,), np.float32, per_step=False),
    fixed_case((1, 2, 3), np.float64, per_step=True, seed=1),
]


def with_one_step_examples(test):
    for case in ONE_STEP:
        test = example(case=case)(test)
    return test


# ------------------------------------------------------------------------ the programs


@jax.jit
def _estimators(case_arrays, gamma, lambda_):
    """Every estimator of a case but the n-step ones (one program per shape and dtype)."""
    r, v, nv, lp, lb, term, trunc = case_arrays
    ep = dict(terminated=term, truncated=trunc, gamma=gamma)
    flags = dict(terminated=term, truncated=trunc)
    return dict(
        discounted_returns=pgjax.discounted_returns(r, **ep),
        discounted_returns_bootstrapped=pgjax.discounted_returns(r, nv, **ep),
        episode_returns=pgjax.episode_returns(r, **ep),
        episode_returns_bootstrapped=pgjax.episode_returns(r, nv, **ep),
        discount_weights=pgjax.discount_weights(**ep),
        td_errors=pgjax.td_errors(r, v, nv, **ep),
        lambda_returns=pgjax.lambda_returns(r, nv, **ep, lambda_=lambda_),
        gae=pgjax.gae(r, v, nv, **ep, lambda_=lambda_),
        per_decision_ratios=pgjax.per_decision_ratios(lp, lb, **flags),
        trajectory_ratios=pgjax.trajectory_ratios(lp, lb, **flags),
        per_decision_returns=pgjax.per_decision_returns(lp, lb, r, **ep),
        per_decision_returns_bootstrapped=pgjax.per_decision_returns(lp, lb, r, nv, **ep),
    )


@functools.partial(jax.jit, static_argnames="n")
def _n_step(case_arrays, gamma, *, n):
    r, v, nv, _, _, term, trunc = case_arrays
    ep = dict(terminated=term, truncated=trunc, gamma=gamma, n=n)
    return dict(
        n_step_returns=pgjax.n_step_returns(r, nv, **ep),
        n_step_advantages=pgjax.n_step_advantages(r, v, nv, **ep),
    )


def run(case: Case, *, lambda_=None, n=None) -> dict:
    """The estimators on `case` in its dtype (float64 with x64 on for this call only),
    as float64 numpy arrays. `lambda_` replaces the case's λ (per step if the case's
    is); `n` asks for the n-step estimators."""
    event(f"T={case.T}")
    event(f"{np.dtype(case.dtype).name}, {'per-step' if np.ndim(case.gamma) else 'scalar'} γ")
    arrays = (
        case.rewards,
        case.values,
        case.next_values,
        case.log_probs,
        case.behavior_log_probs,
        case.terminated,
        case.truncated,
    )
    if lambda_ is None:
        lambda_ = case.lambda_
    elif np.ndim(case.lambda_):  # a per-step λ stays per step: the same programs
        lambda_ = np.full_like(case.lambda_, lambda_)
    with jax.enable_x64(case.dtype == np.float64):
        if n is None:
            out = _estimators(arrays, case.gamma, lambda_)
        else:
            out = _n_step(arrays, case.gamma, n=n)
        out = jax.device_get(out)
    for name, x in out.items():
        assert x.shape == case.rewards.shape, name
        assert x.dtype == case.dtype, (name, x.dtype)
    return {name: np.asarray(x, np.float64) for name, x in out.items()}


# ------------------------------------------------------------------------- tolerances
#
# The standard model of floating-point arithmetic: each operation returns the exact
# result times (1 + δ) plus η, |δ| ≤ u = eps/2 of the dtype and |η| ≤ tiny (its smallest
# normal number, which also covers subnormals flushed to zero). Every estimator here is
# a recurrence yₜ = aₜ + cₜ·yₜ₊₁ (n-step: n − 1 ≤ T − 1 such passes) whose coefficients
# |cₜ| ≤ 1 are products of γ, λ and flags, so an error made at one step is carried on
# undamped at worst. With M = max |rₜ|, |V(sₜ)|, |V(sₜ₊₁)| of the case, every quantity
# of the recurrences is bounded by Y = 3(T + 1)M (a return sums at most T + 1 terms of
# size ≤ M with weights ≤ 1, and a λ-return is a convex mixture of them; a TD error is
# ≤ 3M and GAE sums at most T of them). The longest per-step update, GAE's
# rₜ + γₜ·V(sₜ₊₁) − V(sₜ) + (γₜλₜ)·Aₜ₊₁, rounds 6 times. So one side's error is at most
#
#     6T(u·Y + tiny) = 18 u T (T + 1) M + 6 T tiny,
#
# which also bounds the float64 references' (each output a sum of at most T + 1 products
# of at most T + 1 factors: fewer than 6T roundings). The tolerance is the sum of the two
# sides' bounds, each with its own dtype's u and tiny: pgjax against a float64 reference,
# or two pgjax estimators against each other. E.g. against the reference, 7.7e-4 for
# float32 at T = 8 and M = 10 (returns of up to 90) and 2.1e-5 at T = 1; 2.9e-12 for
# float64 at T = 8. No relative term: the bound is absolute. (Measured over this file's
# cases, the largest error is 5% of its bound.)


def _one_side(dtype, T: int, magnitude: float) -> float:
    u, tiny = float(np.finfo(dtype).eps) / 2, float(np.finfo(dtype).tiny)
    return 18 * u * T * (T + 1) * magnitude + 6 * T * tiny


def atol(case: Case, magnitude: float, against: str = "reference") -> float:
    """The bound above for `case`; `against`: "reference" (float64) or "pgjax"."""
    other = np.float64 if against == "reference" else case.dtype
    return _one_side(case.dtype, case.T, magnitude) + _one_side(other, case.T, magnitude)


def magnitude(case: Case) -> float:
    """M: the largest reward or value of the case."""
    return float(max(np.abs(x).max() for x in (case.rewards, case.values, case.next_values)))


# The ratios are exp(Σ_{k=t₀}^{t} log ρₖ) with log ρₖ = log πₖ − log μₖ. pgjax's sum of
# at most T rounded terms (T − 1 additions and a subtraction each) of a running total
# bounded by S = T·max|log ρ| (≤ 2T here) is off by at most (T + 1)·u·S, which exp turns
# into the same relative error, plus exp's own: within 4u (2 ulp; measured ≤ 1.8u for
# XLA's CPU exp in float32 and float64 over [−16, 16]). The float64 reference takes at
# most T + 1 exps (u₆₄ each, and u₆₄ from its subtraction) and T products: ≤ 4(T + 1)u₆₄
# relative. Both sides:
#
#     rtol = ((T + 1)·S + 4)·u + 4(T + 1)·u₆₄.


def ratio_rtol(case: Case) -> float:
    T = case.T
    S = T * float(np.abs(case.log_probs.astype(np.float64) - case.behavior_log_probs).max())
    u, u64 = (float(np.finfo(d).eps) / 2 for d in (case.dtype, np.float64))
    return ((T + 1) * S + 4) * u + 4 * (T + 1) * u64


def assert_close(got, want, tolerance, **kwargs):
    np.testing.assert_allclose(got, want, rtol=0, atol=tolerance, **kwargs)


def _reference_inputs(case: Case) -> dict:
    """The case's arrays in float64, γ and λ as the values pgjax reads (exact in float64)."""

    def wide(x):
        return np.asarray(x, np.float64) if np.ndim(x) else x

    return dict(
        rewards=wide(case.rewards),
        values=wide(case.values),
        next_values=wide(case.next_values),
        gamma=wide(case.gamma),
        lambda_=wide(case.lambda_),
    )


# ------------------------------------------------------------- against the references


@SETTINGS
@given(case=cases())
@with_one_step_examples
def test_discounted_and_episode_returns_match_the_reference(case):
    got = run(case)
    x = _reference_inputs(case)
    episode = dict(case.flags, gamma=x["gamma"])
    tol = atol(case, magnitude(case))
    for name, ref in [
        ("discounted_returns", reference.discounted_returns),
        ("episode_returns", reference.episode_returns),
    ]:
        assert_close(got[name], ref(x["rewards"], **episode), tol, err_msg=name)
        assert_close(
            got[f"{name}_bootstrapped"],
            ref(x["rewards"], x["next_values"], **episode),
            tol,
            err_msg=f"{name} with next_values",
        )


@SETTINGS
@given(case=cases())
@with_one_step_examples
def test_discount_weights_match_the_reference(case):
    got = run(case)["discount_weights"]
    gamma = _reference_inputs(case)["gamma"]
    assert_close(got, reference.discount_weights(**case.flags, gamma=gamma), atol(case, 1.0))


@SETTINGS
@given(case=cases())
@with_one_step_examples
def test_td_errors_match_the_reference(case):
    got = run(case)["td_errors"]
    x = _reference_inputs(case)
    want = reference.td_errors(
        x["rewards"], x["values"], x["next_values"], **case.flags, gamma=x["gamma"]
    )
    assert_close(got, want, atol(case, magnitude(case)))


@SETTINGS
@given(case=cases())
@with_one_step_examples
def test_lambda_returns_match_the_reference(case):
    got = run(case)["lambda_returns"]
    x = _reference_inputs(case)
    want = reference.lambda_returns(
        x["rewards"], x["next_values"], **case.flags, gamma=x["gamma"], lambda_=x["lambda_"]
    )
    assert_close(got, want, atol(case, magnitude(case)))


@SETTINGS
@given(case=cases())
@with_one_step_examples
def test_gae_matches_the_reference(case):
    got = run(case)["gae"]
    x = _reference_inputs(case)
    want = reference.gae(
        x["rewards"],
        x["values"],
        x["next_values"],
        **case.flags,
        gamma=x["gamma"],
        lambda_=x["lambda_"],
    )
    assert_close(got, want, atol(case, magnitude(case)))


@SETTINGS
@given(case=cases())
@with_one_step_examples
def test_n_step_returns_and_advantages_match_the_reference(case):
    got = run(case, n=case.n)
    x = _reference_inputs(case)
    want = reference.n_step_returns(
        x["rewards"], x["next_values"], **case.flags, gamma=x["gamma"], n=case.n
    )
    tol = atol(case, magnitude(case))
    assert_close(got["n_step_returns"], want, tol, err_msg="n_step_returns")
    assert_close(got["n_step_advantages"], want - x["values"], tol, err_msg="n_step_advantages")


@SETTINGS
@given(case=cases())
@with_one_step_examples
def test_per_decision_and_trajectory_ratios_match_the_reference(case):
    got = run(case)
    rtol = ratio_rtol(case)
    for name, ref in [
        ("per_decision_ratios", reference.per_decision_ratios),
        ("trajectory_ratios", reference.trajectory_ratios),
    ]:
        want = ref(case.log_probs, case.behavior_log_probs, **case.flags)
        np.testing.assert_allclose(got[name], want, rtol=rtol, atol=0, err_msg=name)


@SETTINGS
@given(case=cases())
@with_one_step_examples
def test_per_decision_returns_match_the_reference(case):
    # The per-decision return is discounted_returns of the weighted rewards ρ_{t₀:k}rₖ
    # (and bootstraps ρ_{t₀:k}V(sₖ₊₁)): the returns' bound with M the largest weighted
    # term, plus the weights' relative error carried by each of at most T + 1 terms.
    got = run(case)
    x = _reference_inputs(case)
    weights = reference.per_decision_ratios(case.log_probs, case.behavior_log_probs, **case.flags)
    weighted = float(max(np.abs(weights * x[k]).max() for k in ("rewards", "next_values")))
    tol = atol(case, weighted) + (case.T + 1) * weighted * ratio_rtol(case)
    args = (case.log_probs, case.behavior_log_probs, x["rewards"])
    episode = dict(case.flags, gamma=x["gamma"])
    want = reference.per_decision_returns(*args, **episode)
    assert_close(got["per_decision_returns"], want, tol, err_msg="without next_values")
    want = reference.per_decision_returns(*args, x["next_values"], **episode)
    assert_close(got["per_decision_returns_bootstrapped"], want, tol, err_msg="bootstrapped")


# ------------------------------------------------------- identities of the docstrings


@SETTINGS
@given(case=cases(consistent=True))
@with_one_step_examples
def test_gae_with_lambda_one_is_the_bootstrapped_return_minus_the_values(case):
    # gae: "λ = 1 gives Gₜ − V(sₜ) with the bootstrapped Monte-Carlo return"; the TD
    # errors telescope only where next_values[t] == values[t+1], inside episodes.
    got = run(case, lambda_=1.0)
    assert_close(
        got["gae"],
        got["discounted_returns_bootstrapped"] - case.values,
        atol(case, magnitude(case), against="pgjax"),
    )


@SETTINGS
@given(case=cases(consistent=True))
@with_one_step_examples
def test_gae_plus_values_is_the_lambda_return(case):
    # lambda_returns: "With next_values[t] == values[t+1] inside episodes,
    # Gᵗ^λ = GAE(γ, λ)ₜ + V(sₜ)", for any γ and λ, scalar or per step.
    got = run(case)
    assert_close(
        got["gae"] + case.values,
        got["lambda_returns"],
        atol(case, magnitude(case), against="pgjax"),
    )


@SETTINGS
@given(case=cases())
@with_one_step_examples
def test_lambda_return_with_lambda_zero_is_the_one_step_target(case):
    # lambda_returns: "λ = 0 gives the TD(0) target"; n_step_returns: "n = 1 is the TD(0)
    # target rₜ + γV(sₜ₊₁)"; and the target minus V(sₜ) is the TD error (and gae at λ = 0).
    got = run(case, lambda_=0.0)
    one_step = run(case, n=1)
    tol = atol(case, magnitude(case), against="pgjax")
    assert_close(got["lambda_returns"], one_step["n_step_returns"], tol, err_msg="n = 1")
    assert_close(got["lambda_returns"] - case.values, got["td_errors"], tol, err_msg="td")
    assert_close(got["gae"], got["td_errors"], tol, err_msg="gae at λ = 0")


@SETTINGS
@given(case=cases(n_at_least_T=True))
@with_one_step_examples
def test_n_step_returns_with_n_at_least_T_are_the_bootstrapped_returns(case):
    # n_step_returns: "n ≥ T is the bootstrapped Monte-Carlo return of discounted_returns"
    n = max(case.n, case.T)  # the explicit examples' n = 1 becomes T
    got = run(case, n=n)
    full = run(case)["discounted_returns_bootstrapped"]
    tol = atol(case, magnitude(case), against="pgjax")
    assert_close(got["n_step_returns"], full, tol, err_msg="returns")
    assert_close(got["n_step_advantages"], full - case.values, tol, err_msg="advantages")
