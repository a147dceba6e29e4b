"""The estimators' input contract: None flags, 0/1 flags, and one-line InputErrors.

Every function that takes `terminated` / `truncated` is listed once in FLAGGED with a
call that takes the flags by keyword, so each property below is checked on all of them.
"""

import pickle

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
NO = np.zeros((T, B), bool)

# name → (call taking terminated= and truncated=, whether it takes `truncated`)
FLAGGED = {
    "gae": (
        lambda terminated, truncated: pgjax.gae(R, V, NV, terminated, truncated, 0.9, 0.8),
        True,
    ),
    "discounted_returns": (
        lambda terminated, truncated: pgjax.discounted_returns(R, terminated, truncated, 0.9, NV),
        True,
    ),
    "episode_returns": (
        lambda terminated, truncated: pgjax.episode_returns(R, terminated, truncated, 0.9, NV),
        True,
    ),
    "lambda_returns": (
        lambda terminated, truncated: pgjax.lambda_returns(R, NV, terminated, truncated, 0.9, 0.7),
        True,
    ),
    "n_step_returns": (
        lambda terminated, truncated: pgjax.n_step_returns(R, NV, terminated, truncated, 0.9, 3),
        True,
    ),
    "n_step_advantages": (
        lambda terminated, truncated: pgjax.n_step_advantages(
            R, V, NV, terminated, truncated, 0.9, 3
        ),
        True,
    ),
    "td_errors": (lambda terminated, truncated: pgjax.td_errors(R, V, NV, terminated, 0.9), False),
    "discount_weights": (
        lambda terminated, truncated: pgjax.discount_weights(terminated, truncated, 0.9),
        True,
    ),
    "per_decision_ratios": (
        lambda terminated, truncated: pgjax.per_decision_ratios(
            LP, LP_MU, terminated=terminated, truncated=truncated
        ),
        True,
    ),
    "trajectory_ratios": (
        lambda terminated, truncated: pgjax.trajectory_ratios(
            LP, LP_MU, terminated=terminated, truncated=truncated
        ),
        True,
    ),
    "per_decision_returns": (
        lambda terminated, truncated: pgjax.per_decision_returns(
            LP, LP_MU, R, NV, terminated=terminated, truncated=truncated, gamma=0.9
        ),
        True,
    ),
    "off_policy_pg_loss": (
        lambda terminated, truncated: pgjax.off_policy_pg_loss(
            LP, LP_MU, R, NV, terminated=terminated, truncated=truncated, gamma=0.9
        ),
        True,
    ),
    "linear_mc_update": (
        lambda terminated, truncated: critics.linear_mc_update(
            KAPPA,
            R,
            PSI,
            NEXT_PSI,
            terminated=terminated,
            truncated=truncated,
            gamma=0.9,
            step_size=0.1,
        ),
        True,
    ),
    "linear_td0_update": (
        lambda terminated, truncated: critics.linear_td0_update(
            KAPPA,
            R,
            PSI,
            NEXT_PSI,
            terminated=terminated,
            truncated=truncated,
            gamma=0.9,
            step_size=0.1,
        ),
        False,  # takes (and checks) `truncated`, which leaves the TD(0) target unchanged
    ),
    "linear_n_step_update": (
        lambda terminated, truncated: critics.linear_n_step_update(
            KAPPA,
            R,
            PSI,
            NEXT_PSI,
            terminated=terminated,
            truncated=truncated,
            gamma=0.9,
            n=2,
            step_size=0.1,
        ),
        True,
    ),
}


def _equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_every_flag_taking_estimator_is_listed():
    import inspect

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
    call, has_truncated = FLAGGED[name]
    _equal(call(terminated=TERM, truncated=None), call(terminated=TERM, truncated=NO))
    # a real difference is visible: the flags used here do change the result
    if has_truncated:
        assert not np.array_equal(
            np.asarray(jax.tree.leaves(call(TERM, TRUNC))[0]),
            np.asarray(jax.tree.leaves(call(TERM, None))[0]),
        )
    _equal(call(terminated=None, truncated=TRUNC), call(terminated=NO, truncated=TRUNC))
    if name != "discount_weights":  # there the flags are what gives the shape
        _equal(call(terminated=None, truncated=None), call(terminated=NO, truncated=NO))


@pytest.mark.parametrize("name", ["gae", "discounted_returns", "per_decision_ratios"])
def test_none_flags_work_under_jit(name):
    call, _ = FLAGGED[name]
    expected = call(terminated=TERM, truncated=NO)
    _equal(jax.jit(lambda term: call(terminated=term, truncated=None))(TERM), expected)


def test_discount_weights_needs_one_flag_array_for_its_shape():
    assert_input_error(
        lambda: pgjax.discount_weights(None, None, 0.9),
        InputError,
        "`terminated` and `truncated` cannot both be None",
        function="discount_weights",
    )


# --------------------------------------------------------------------------- 0/1 flags


@pytest.mark.parametrize("dtype", [np.float32, np.int32, np.uint8])
@pytest.mark.parametrize("name", list(FLAGGED))
def test_numeric_zero_one_flags_equal_booleans(name, dtype):
    call, _ = FLAGGED[name]
    _equal(call(TERM.astype(dtype), TRUNC.astype(dtype)), call(TERM, TRUNC))


@pytest.mark.parametrize("bad", [0.5, 0.99, 2.0, -1.0, np.nan])
@pytest.mark.parametrize("name", list(FLAGGED))
def test_a_flag_other_than_zero_or_one_names_the_function_and_the_argument(name, bad):
    call, has_truncated = FLAGGED[name]
    flags = np.where(TERM, 1.0, 0.0).astype(np.float32)
    flags[2, 1] = bad
    assert_input_error(
        lambda: call(flags, TRUNC),
        InputError,
        r"`terminated` must be booleans or exactly 0/1",
        function=name,
    )
    if has_truncated:
        assert_input_error(
            lambda: call(TERM, flags),
            InputError,
            r"`truncated` must be booleans or exactly 0/1",
            function=name,
        )


def test_an_rlax_style_discount_gets_the_translation_in_the_message():
    discount = np.where(TERM, 0.0, 0.99).astype(np.float32)
    error = assert_input_error(
        lambda: pgjax.gae(R, V, NV, discount, None, 0.99, 0.95),
        InputError,
        r"got 0\.99",
        function="gae",
    )
    assert "terminated=(discount == 0)" in str(error)


@pytest.mark.parametrize(
    "name", ["gae", "discounted_returns", "trajectory_ratios", "linear_mc_update"]
)
def test_concrete_bad_flags_fail_at_trace_time_under_jit(name):
    call, _ = FLAGGED[name]
    flags = np.full((T, B), 0.5, np.float32)
    # closed over: a constant of the trace, so it is checked while tracing (.lower
    # traces and lowers, and never compiles or runs)
    assert_input_error(
        lambda: jax.jit(lambda: call(flags, TRUNC)).lower(),
        InputError,
        "`terminated` must be booleans or exactly 0/1",
        function=name,
    )


def test_traced_flags_have_only_their_dtype_checked():
    # An argument of a jitted function is unknown at trace time: a float flag array is
    # accepted and read as `!= 0` (documented in returns.py); a dtype that cannot be a
    # flag still fails while tracing.
    half = np.full((T, B), 0.5, np.float32)
    traced = jax.jit(lambda term: pgjax.discounted_returns(R, term, None, 0.9))(half)
    _equal(traced, pgjax.discounted_returns(R, np.ones((T, B), bool), None, 0.9))
    assert_input_error(
        lambda: jax.jit(lambda term: pgjax.gae(R, V, NV, term, None, 0.9, 0.9)).lower(
            jnp.zeros((T, B), jnp.complex64)
        ),
        InputError,
        r"`terminated` must be booleans or exactly 0/1, got dtype complex64",
        function="gae",
    )


def test_masks_follow_the_flag_rule():
    weights = np.full((T, B), 0.5, np.float32)
    for numbers in (weights, TERM.astype(np.float32)):  # 0.5s, and 0/1 numbers alike
        assert_input_error(
            lambda numbers=numbers: pgjax.policy_gradient_loss(LP, R, mask=numbers),
            InputError,
            r"`mask` must be a boolean array, got dtype float32; for an array x of 0/1 "
            r"numbers pass mask=x\.astype\(bool\)$",
            function="policy_gradient_loss",
        )


# ------------------------------------------------------------------------ the error itself


def test_the_message_is_one_line_naming_function_argument_shapes_and_layout():
    error = assert_input_error(
        lambda: pgjax.gae(
            np.zeros((128, 4), np.float32),
            np.zeros(128, np.float32),
            np.zeros((128, 4), np.float32),
            None,
            None,
            0.99,
            0.95,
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
    call, _ = FLAGGED[name]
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
        lambda: pgjax.discounted_returns(value, None, None, 0.9),
        InputError,
        f"`rewards` {message}",
        function="discounted_returns",
    )


def test_a_missing_required_array_is_named():
    assert_input_error(
        lambda: pgjax.gae(R, None, NV, None, None, 0.9, 0.9),
        InputError,
        "`values` is required",
        function="gae",
    )


@pytest.mark.parametrize("gamma, got", [(1.5, "got 1.5"), (np.array([-0.5, 0.5]), None)])
def test_range_errors_are_short(gamma, got):
    if got is None:  # a wrong-shaped γ is a shape error, before its values are looked at
        assert_input_error(
            lambda: pgjax.discounted_returns(R, None, None, gamma),
            InputError,
            r"`gamma` must be a scalar or per-step",
            function="discounted_returns",
        )
    else:
        assert_input_error(
            lambda: pgjax.discounted_returns(R, None, None, gamma),
            InputError,
            rf"`gamma` must lie in \[0, 1\], {got}$",
            function="discounted_returns",
        )
