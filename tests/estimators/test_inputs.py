"""The estimators' input contract: None flags, boolean flags and masks, traced γ, and
one-line InputErrors, the same eagerly, under jit and under vmap.

Every function that takes `terminated` / `truncated` is listed once in FLAGGED with a
call that takes the flags by keyword, so each property below is checked on all of them.
"""

import functools
import inspect
import pickle
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax import InputError
from pgjax.estimators import critics
from tests import reference
from tests.estimators import assert_input_error

T, B, D = 6, 3, 2
_BATCH = {
    k: (v.astype(np.float32) if v.dtype == np.float64 else v)
    for k, v in reference.random_batch(0, (T, B), p_terminated=0.3, p_truncated=0.3).items()
}
R, V, NV = _BATCH["rewards"], _BATCH["values"], _BATCH["next_values"]
TERM, TRUNC = _BATCH["terminated"], _BATCH["truncated"]
LP = np.random.default_rng(1).normal(size=(T, B)).astype(np.float32) - 1.0
LP_MU = np.random.default_rng(2).normal(size=(T, B)).astype(np.float32) - 1.0
PSI = np.random.default_rng(3).normal(size=(T, B, D)).astype(np.float32)
NEXT_PSI = np.random.default_rng(4).normal(size=(T, B, D)).astype(np.float32)
KAPPA = np.ones(D, np.float32)
# Q(xₜ₊₁, ·) and π(·|xₜ₊₁) over 3 actions, for the Retrace family
Q_NEXT = np.random.default_rng(5).normal(size=(T, B, 3)).astype(np.float32)
PI_NEXT = np.random.default_rng(6).dirichlet(np.ones(3), size=(T, B)).astype(np.float32)
NO = np.zeros((T, B), bool)


class Flagged(NamedTuple):
    """One flag-taking estimator: `call(terminated, truncated, gamma=0.9)` with the rest fixed."""

    call: object
    truncation_matters: bool  # a truncation changes the result


def _flagged(fn, *args, truncation_matters=True, takes_gamma=True, **kwargs):
    def call(terminated, truncated, gamma=0.9):
        flags = {"terminated": terminated, "truncated": truncated}
        if takes_gamma:
            flags["gamma"] = gamma
        return fn(*args, **kwargs, **flags)

    return Flagged(call, truncation_matters)


# Every flag-taking estimator, called with its flags (and γ) by keyword, as the calling
# convention has them (every one takes `truncated`).
FLAGGED = {
    "gae": _flagged(pgjax.gae, R, V, NV, lambda_=0.8),
    "discounted_returns": _flagged(pgjax.discounted_returns, R, NV),
    "episode_returns": _flagged(pgjax.episode_returns, R, NV),
    "lambda_returns": _flagged(pgjax.lambda_returns, R, NV, lambda_=0.7),
    "n_step_returns": _flagged(pgjax.n_step_returns, R, NV, n=3),
    "n_step_advantages": _flagged(pgjax.n_step_advantages, R, V, NV, n=3),
    "td_errors": _flagged(pgjax.td_errors, R, V, NV, truncation_matters=False),
    "discount_weights": _flagged(pgjax.discount_weights),
    "per_decision_ratios": _flagged(pgjax.per_decision_ratios, LP, LP_MU, takes_gamma=False),
    "trajectory_ratios": _flagged(pgjax.trajectory_ratios, LP, LP_MU, takes_gamma=False),
    "per_decision_returns": _flagged(pgjax.per_decision_returns, LP, LP_MU, R, next_values=NV),
    "off_policy_pg_loss": _flagged(pgjax.off_policy_pg_loss, LP, LP_MU, R, next_values=NV),
    "vtrace": _flagged(pgjax.vtrace, LP, LP_MU, R, V, NV, lambda_=0.9, rho_bar=1.5),
    "vtrace_advantages": _flagged(pgjax.vtrace_advantages, LP, LP_MU, R, V, NV, alpha=0.7),
    "importance_corrected_td_errors": _flagged(
        pgjax.importance_corrected_td_errors, LP, LP_MU, R, V, NV, lambda_=0.8
    ),
    "retrace": _flagged(pgjax.retrace, LP, LP_MU, R, V, Q_NEXT, PI_NEXT, lambda_=0.9),
    "retrace_continuous": _flagged(pgjax.retrace_continuous, LP, LP_MU, R, V, NV, lambda_=0.9),
    "tree_backup": _flagged(pgjax.tree_backup, LP, R, V, Q_NEXT, PI_NEXT, lambda_=0.9),
    "q_lambda": _flagged(pgjax.q_lambda, R, V, Q_NEXT, PI_NEXT, lambda_=0.9),
    "linear_mc_update": _flagged(
        critics.linear_mc_update,
        KAPPA,
        rewards=R,
        features=PSI,
        next_features=NEXT_PSI,
        step_size=0.1,
    ),
    "linear_td0_update": _flagged(
        critics.linear_td0_update,
        KAPPA,
        rewards=R,
        features=PSI,
        next_features=NEXT_PSI,
        step_size=0.1,
        truncation_matters=False,
    ),
    "linear_n_step_update": _flagged(
        critics.linear_n_step_update,
        KAPPA,
        rewards=R,
        features=PSI,
        next_features=NEXT_PSI,
        n=2,
        step_size=0.1,
    ),
}
# the estimators of returns.py and advantages.py, which take γ
DISCOUNTED = [
    "gae",
    "discounted_returns",
    "episode_returns",
    "lambda_returns",
    "n_step_returns",
    "n_step_advantages",
    "td_errors",
    "discount_weights",
]


def _equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_every_flag_taking_estimator_is_listed():
    takes_flags = {
        name
        for name in pgjax.estimators.__all__
        if callable(getattr(pgjax, name))
        and not inspect.isclass(getattr(pgjax, name))
        and "terminated" in inspect.signature(getattr(pgjax, name)).parameters
    }
    assert takes_flags == set(FLAGGED)


# --------------------------------------------------------------------------- None flags


@pytest.mark.parametrize("name", list(FLAGGED))
def test_none_flags_equal_all_false_arrays(name):
    call, truncation_matters = FLAGGED[name]
    _equal(call(terminated=TERM, truncated=None), call(terminated=TERM, truncated=NO))
    # a real difference is visible: the flags used here do change the result
    if truncation_matters:
        assert not np.array_equal(
            np.asarray(jax.tree.leaves(call(TERM, TRUNC))[0]),
            np.asarray(jax.tree.leaves(call(TERM, None))[0]),
        )
    _equal(call(terminated=None, truncated=TRUNC), call(terminated=NO, truncated=TRUNC))
    if name != "discount_weights":  # there the flags are what gives the shape
        _equal(call(terminated=None, truncated=None), call(terminated=NO, truncated=NO))


@pytest.mark.parametrize("name", ["gae", "discounted_returns", "per_decision_ratios"])
def test_none_flags_work_under_jit(name):
    # jit against jit: a compiled program and the eager ops may round differently
    # (test_modes.py compares the modes, to float rounding)
    call = FLAGGED[name].call
    expected = jax.jit(lambda term: call(terminated=term, truncated=NO))(TERM)
    _equal(jax.jit(lambda term: call(terminated=term, truncated=None))(TERM), expected)


def test_discount_weights_needs_one_flag_array_for_its_shape():
    assert_input_error(
        lambda: pgjax.discount_weights(terminated=None, truncated=None, gamma=0.9),
        InputError,
        "`terminated` and `truncated` cannot both be None",
        function="discount_weights",
    )


@pytest.mark.parametrize("name", DISCOUNTED)
def test_flags_and_gamma_are_required_keywords(name):
    fn = getattr(pgjax, name)
    parameters = inspect.signature(fn).parameters
    for arg in ("terminated", "truncated", "gamma"):
        assert parameters[arg].kind is inspect.Parameter.KEYWORD_ONLY, arg
        assert parameters[arg].default is inspect.Parameter.empty, arg
    # so leaving one out is Python's TypeError naming it, and flags cannot be positional
    arrays = {"discount_weights": (), "gae": (R, V, NV), "n_step_advantages": (R, V, NV)}
    arrays = arrays.get(name, (R, V, NV) if name == "td_errors" else (R, NV))
    options = {"gae": {"lambda_": 0.8}, "lambda_returns": {"lambda_": 0.7}}.get(
        name, {"n": 3} if name.startswith("n_step") else {}
    )
    with pytest.raises(TypeError, match="truncated"):
        fn(*arrays, terminated=TERM, gamma=0.9, **options)
    with pytest.raises(TypeError, match="positional"):
        fn(*arrays, TERM, TRUNC, 0.9, **options)


# ------------------------------------------------------ number arrays are not flags or masks
# Refused by dtype, so the same call is refused eagerly, under jit (the flag a traced
# argument, whose values are unknown while tracing) and under vmap. Each of these would
# otherwise mean something else than it says: a float/int 0/1 array only by luck, an rlax
# discount (0.99 to go on, 0 at a terminal) or gymnax's info["discount"] (1 to go on, 0
# at a terminal) inverted.

NUMBER_FLAGS = {
    "float 0/1": TERM.astype(np.float32),
    "int 0/1": TERM.astype(np.int32),
    "uint8 0/1": TERM.astype(np.uint8),
    "rlax discount 0.99/0": np.where(TERM, 0.0, 0.99).astype(np.float32),
    "gymnax info['discount'] 1/0": np.where(TERM, 0.0, 1.0).astype(np.float32),
}
MODES = {
    "eager": lambda f, x: f(x),
    "jit": lambda f, x: jax.jit(f)(x),
    # a batch of two such arrays, mapped over its new leading axis
    "vmap": lambda f, x: jax.vmap(f)(np.stack([x, x])),
}


def _refused(call, flags, arg, function, mode):
    error = assert_input_error(
        lambda: MODES[mode](call, flags),
        InputError,
        rf"`{arg}` must be a boolean array, got dtype {np.dtype(flags.dtype)}; for an array "
        rf"x of 0/1 numbers pass {arg}=x\.astype\(bool\)",
        function=function,
    )
    assert error.argument == arg
    return error


@pytest.mark.parametrize("mode", list(MODES))
@pytest.mark.parametrize("kind", list(NUMBER_FLAGS))
@pytest.mark.parametrize("name", list(FLAGGED))
def test_number_array_flags_are_refused_in_every_mode(name, kind, mode):
    call = FLAGGED[name].call
    flags = NUMBER_FLAGS[kind]
    error = _refused(lambda f: call(f, TRUNC), flags, "terminated", name, mode)
    # the hint on `terminated` says how to translate a discount array
    assert "pass terminated=(discount == 0) and gamma=the non-zero discount" in str(error)
    error = _refused(lambda f: call(TERM, f), flags, "truncated", name, mode)
    assert "discount" not in error.problem


@pytest.mark.parametrize("name", list(FLAGGED))
def test_closed_over_number_flags_fail_at_trace_time_under_jit(name):
    call = FLAGGED[name].call
    flags = np.full((T, B), 0.5, np.float32)
    # closed over: a constant of the trace, refused while tracing (.lower traces and
    # lowers, and never compiles or runs)
    assert_input_error(
        lambda: jax.jit(lambda: call(flags, TRUNC)).lower(),
        InputError,
        "`terminated` must be a boolean array, got dtype float32",
        function=name,
    )


def test_a_dtype_that_is_no_number_is_refused_too():
    assert_input_error(
        lambda: jax.jit(lambda term: FLAGGED["gae"].call(term, None)).lower(
            jnp.zeros((T, B), jnp.complex64)
        ),
        InputError,
        r"`terminated` must be a boolean array, got dtype complex64",
        function="gae",
    )


MASKED = {
    "mean_baseline": lambda mask: pgjax.mean_baseline(R, mask=mask),
    "leave_one_out_mean_baseline": lambda mask: pgjax.leave_one_out_mean_baseline(R, mask=mask),
    "optimal_baseline": lambda mask: pgjax.optimal_baseline(PSI, R, mask=mask),
    "leave_one_out_optimal_baseline": lambda mask: pgjax.leave_one_out_optimal_baseline(
        PSI, R, mask=mask
    ),
    "reward_to_go_optimal_baseline": lambda mask: pgjax.reward_to_go_optimal_baseline(
        PSI, R, mask=mask
    ),
    "leave_one_out_reward_to_go_optimal_baseline": (
        lambda mask: pgjax.leave_one_out_reward_to_go_optimal_baseline(PSI, R, mask=mask)
    ),
    "normalize_advantages": lambda mask: pgjax.normalize_advantages(R, mask=mask),
    "policy_gradient_loss": lambda mask: pgjax.policy_gradient_loss(LP, R, mask=mask),
    # token-last [6 sequences, 3 tokens], one advantage per sequence
    "sequence_policy_gradient_loss": lambda mask: pgjax.sequence_policy_gradient_loss(
        LP, R[:, 0], mask=mask, aggregation="sequence_mean"
    ),
    "clipped_sequence_loss": lambda mask: pgjax.clipped_sequence_loss(
        LP, LP_MU, R[:, 0], mask=mask, aggregation="token_mean", epsilon_low=0.2, ratio="sequence"
    ),
}


@pytest.mark.parametrize("mode", list(MODES))
@pytest.mark.parametrize("kind", list(NUMBER_FLAGS))
@pytest.mark.parametrize("name", list(MASKED))
def test_number_array_masks_are_refused_in_every_mode(name, kind, mode):
    error = _refused(MASKED[name], NUMBER_FLAGS[kind], "mask", name, mode)
    assert "discount" not in error.problem  # the rlax hint belongs to `terminated` only
    # and a boolean mask is what it takes, in every mode, with the eager answer
    expected = np.asarray(MASKED[name](TERM))
    got = np.asarray(MODES[mode](MASKED[name], TERM))
    for row in got if mode == "vmap" else [got]:
        np.testing.assert_allclose(row, expected, rtol=1e-6, atol=1e-7)


# ---------------------------------------------------------------- traced γ out of range
# A γ outside [0, 1] is an error whenever its value is concrete. Traced (an argument of a
# jitted or vmapped function) it cannot be checked while tracing: the outputs it enters
# are NaN, and the others are what the eager call gives. Which outputs a value enters is
# found here without pgjax's help: those that change when it takes two other legal values.


def _depends(call, bad_at, legal=(0.3, 0.8)):
    """The outputs that change when γ (or the entry `bad_at` of a per-step γ) changes."""

    def with_gamma(value):
        if bad_at is None:
            return np.asarray(call(gamma=np.float32(value)))
        gamma = np.full((T, B), 0.9, np.float32)
        gamma[bad_at] = value
        return np.asarray(call(gamma=gamma))

    a, b = with_gamma(legal[0]), with_gamma(legal[1])
    return a != b


@functools.cache
def _of_gamma(name):
    """FLAGGED[name] as a function of γ alone, one object per estimator: the traced-γ
    tests below jit it, and one function at one shape is one compiled program, shared
    by the scalar γs (1.5, −0.25 and the legal ones) and by the per-step γs."""
    base = FLAGGED[name].call

    def call(gamma):
        return base(TERM, TRUNC, gamma=gamma)

    return call


@pytest.mark.parametrize("bad", [1.5, -0.25])
@pytest.mark.parametrize("per_step", [False, True], ids=["scalar", "per_step"])
@pytest.mark.parametrize("name", DISCOUNTED)
def test_traced_gamma_outside_the_unit_interval_gives_nan_where_it_enters(name, per_step, bad):
    call = _of_gamma(name)
    bad_at = (2, 1) if per_step else None  # a step inside an episode of column 1
    gamma = np.full((T, B), 0.9, np.float32) if per_step else np.float32(0.9)
    if per_step:
        gamma[bad_at] = bad
    else:
        gamma = np.float32(bad)
    assert_input_error(
        lambda: call(gamma), InputError, r"`gamma` must lie in \[0, 1\]", function=name
    )
    enters = _depends(call, bad_at)
    assert enters.any() and not enters.all()
    legal = np.where(gamma == bad, np.float32(0.3), gamma).astype(np.float32)
    expected = np.asarray(call(legal))
    # under jit; and under vmap, one legal γ and one that is not in one batch
    traced = np.asarray(jax.jit(call)(gamma))
    both = np.asarray(jax.vmap(call)(np.stack([legal, gamma])))
    np.testing.assert_allclose(both[0], expected, rtol=1e-6, atol=1e-6)
    for out in (traced, both[1]):
        assert np.isnan(out[enters]).all()  # every output the bad γ enters is NaN
        finite = ~np.isnan(out)  # and no other is a wrong number
        np.testing.assert_allclose(out[finite], expected[finite], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("name", DISCOUNTED)
def test_traced_gamma_inside_the_unit_interval_gives_the_eager_answer(name):
    call = _of_gamma(name)
    for gamma in (np.float32(0.0), np.float32(0.9), np.float32(1.0)):
        np.testing.assert_allclose(jax.jit(call)(gamma), call(gamma), rtol=1e-6, atol=1e-6)
        assert np.all(np.isfinite(np.asarray(jax.jit(call)(gamma))))


@pytest.mark.parametrize("name", ["gae", "lambda_returns"])
def test_traced_lambda_outside_the_unit_interval_gives_nan(name):
    fn = getattr(pgjax, name)
    arrays = (R, V, NV) if name == "gae" else (R, NV)

    def call(lam):
        return fn(*arrays, terminated=TERM, truncated=TRUNC, gamma=0.9, lambda_=lam)

    assert_input_error(
        lambda: call(np.float32(1.2)), InputError, r"`lambda_` must lie in \[0, 1\]", function=name
    )
    out = np.asarray(jax.jit(call)(np.float32(1.2)))
    enters = np.asarray(call(np.float32(0.2))) != np.asarray(call(np.float32(0.7)))
    assert enters.any() and not enters.all()
    assert np.isnan(out[enters]).all()
    finite = ~np.isnan(out)
    np.testing.assert_allclose(out[finite], np.asarray(call(np.float32(0.2)))[finite], rtol=1e-6)


# ------------------------------------------------------------------------ the error itself


def test_the_message_is_one_line_naming_function_argument_shapes_and_layout():
    error = assert_input_error(
        lambda: pgjax.gae(
            np.zeros((128, 4), np.float32),
            np.zeros(128, np.float32),
            np.zeros((128, 4), np.float32),
            terminated=None,
            truncated=None,
            gamma=0.99,
            lambda_=0.95,
        ),
        InputError,
        "values",
        function="gae",
    )
    assert str(error) == (
        "pgjax.gae: `values` must have the shape of `rewards` [T, *batch] = (128, 4), got (128,)"
    )
    assert (error.function, error.argument) == ("pgjax.gae", "values")
    assert isinstance(error, ValueError) and isinstance(error, TypeError)
    assert not isinstance(error, AssertionError)
    assert str(pickle.loads(pickle.dumps(error))) == str(error)


@pytest.mark.parametrize("name", list(FLAGGED))
def test_a_wrong_flag_shape_fails_at_trace_time_naming_the_function(name):
    call = FLAGGED[name].call
    if name == "discount_weights":  # `terminated` gives the shape there: cut `truncated`
        wrong = lambda flags: call(TERM, flags)  # noqa: E731
        arg = "truncated"
    else:
        wrong = lambda flags: call(flags, None)  # noqa: E731
        arg = "terminated"
    assert_input_error(
        lambda: jax.jit(wrong).lower(TERM[:, :1]),
        InputError,
        rf"`{arg}` must have the shape of",
        function=name,
    )


@pytest.mark.parametrize(
    "value, message",
    [
        (None, "must be an array, got None"),
        ("rewards", "must be an array, got 'rewards'"),
        (np.ones((T, B), np.int32), "must have a floating dtype, got int32"),
        (np.float32(1.0), r"must be time-major \[T, \*batch\] \(at least 1 axis\), got shape \(\)"),
    ],
)
def test_a_bad_rewards_argument_is_named(value, message):
    assert_input_error(
        lambda: pgjax.discounted_returns(value, terminated=None, truncated=None, gamma=0.9),
        InputError,
        f"`rewards` {message}",
        function="discounted_returns",
    )


def test_a_missing_required_array_is_named():
    assert_input_error(
        lambda: pgjax.gae(R, None, NV, terminated=None, truncated=None, gamma=0.9, lambda_=0.9),
        InputError,
        "`values` is required",
        function="gae",
    )


@pytest.mark.parametrize("gamma, got", [(1.5, "got 1.5"), (np.array([-0.5, 0.5]), None)])
def test_range_errors_are_short(gamma, got):
    if got is None:  # a wrong-shaped γ is a shape error, before its values are looked at
        assert_input_error(
            lambda: pgjax.discounted_returns(R, terminated=None, truncated=None, gamma=gamma),
            InputError,
            r"`gamma` must be a scalar or per-step",
            function="discounted_returns",
        )
    else:
        assert_input_error(
            lambda: pgjax.discounted_returns(R, terminated=None, truncated=None, gamma=gamma),
            InputError,
            rf"`gamma` must lie in \[0, 1\], {got}$",
            function="discounted_returns",
        )


@pytest.mark.parametrize(
    "call, named",
    [
        (lambda m: pgjax.mean_baseline(R, mask=m), "returns"),
        (lambda m: pgjax.leave_one_out_mean_baseline(R, mask=m), "returns"),
        (lambda m: pgjax.optimal_baseline(PSI, R, mask=m), "returns"),
        (lambda m: pgjax.reward_to_go_optimal_baseline(PSI, R, mask=m), "returns"),
        (lambda m: pgjax.normalize_advantages(R, mask=m), "advantages"),
        (lambda m: MASKED["sequence_policy_gradient_loss"](m), "log_probs"),
        (lambda m: MASKED["clipped_sequence_loss"](m), "log_probs"),
    ],
)
def test_a_wrong_mask_shape_names_the_masked_argument(call, named):
    error = assert_input_error(
        lambda: call(TERM[:, :1]), InputError, rf"`mask` must have the shape of `{named}`"
    )
    assert str(error).endswith(f"`{named}` {(T, B)}, got {(T, 1)}")
