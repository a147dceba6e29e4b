"""returns.py against the plain-numpy definitions, rlax, and its own properties."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import rlax

import pgjax
from pgjax import InputError
from tests import reference
from tests.conftest import tolerance
from tests.estimators import assert_input_error

SHAPES = [(7,), (12, 3), (9, 2, 3)]

# (pgjax function, reference, positional argument names in order, keyword argument
# names, extra keyword arguments): both are called as f(*positional, **keywords, **extra)
FLAGS = ("terminated", "truncated", "gamma")
CASES = {
    "discounted_returns": (
        pgjax.discounted_returns,
        reference.discounted_returns,
        ("rewards",),
        FLAGS,
        {},
    ),
    "discounted_returns_bootstrapped": (
        pgjax.discounted_returns,
        reference.discounted_returns,
        ("rewards", "next_values"),
        FLAGS,
        {},
    ),
    "episode_returns": (
        pgjax.episode_returns,
        reference.episode_returns,
        ("rewards",),
        FLAGS,
        {},
    ),
    "episode_returns_bootstrapped": (
        pgjax.episode_returns,
        reference.episode_returns,
        ("rewards", "next_values"),
        FLAGS,
        {},
    ),
    "discount_weights": (
        pgjax.discount_weights,
        reference.discount_weights,
        (),
        FLAGS,
        {},
    ),
    "td_errors": (
        pgjax.td_errors,
        reference.td_errors,
        ("rewards", "values", "next_values"),
        FLAGS,
        {},
    ),
    "n_step_returns_3": (
        pgjax.n_step_returns,
        reference.n_step_returns,
        ("rewards", "next_values"),
        FLAGS,
        {"n": 3},
    ),
    "n_step_returns_1": (
        pgjax.n_step_returns,
        reference.n_step_returns,
        ("rewards", "next_values"),
        FLAGS,
        {"n": 1},
    ),
    "lambda_returns": (
        pgjax.lambda_returns,
        reference.lambda_returns,
        ("rewards", "next_values"),
        (*FLAGS, "lambda_"),
        {},
    ),
    "gae": (
        pgjax.gae,
        reference.gae,
        ("rewards", "values", "next_values"),
        (*FLAGS, "lambda_"),
        {},
    ),
}
CASES["n_step_advantages_2"] = (
    pgjax.n_step_advantages,
    lambda rewards, values, next_values, *, terminated, truncated, gamma, n: (
        reference.n_step_returns(
            rewards, next_values, terminated=terminated, truncated=truncated, gamma=gamma, n=n
        )
        - values
    ),
    ("rewards", "values", "next_values"),
    FLAGS,
    {"n": 2},
)


def _split(name, inputs):
    """The positional and keyword arguments of case `name`, taken from `inputs`."""
    _, _, positional, keywords, _ = CASES[name]
    return [inputs[k] for k in positional], {k: inputs[k] for k in keywords}


def _all_positional(name):
    """Case `name` as a function of all its arrays positionally, in the order of _split
    (jax.vmap maps positional arguments only)."""
    fn, _, positional, keywords, extra = CASES[name]

    def call(*arrays):
        args, kwargs = (
            arrays[: len(positional)],
            dict(zip(keywords, arrays[len(positional) :], strict=True)),
        )
        return fn(*args, **kwargs, **extra)

    return call


def _inputs(seed, shape, dtype, per_step):
    batch = reference.random_batch(seed, shape, consistent=False)
    rng = np.random.default_rng(seed + 1000)
    batch["gamma"] = rng.uniform(0.5, 1.0, shape) if per_step else 0.9
    batch["lambda_"] = rng.uniform(0.0, 1.0, shape) if per_step else 0.7
    floats = {"rewards", "values", "next_values"} | ({"gamma", "lambda_"} if per_step else set())
    return {k: (v.astype(dtype) if k in floats else v) for k, v in batch.items()}


@functools.cache
def _compiled(name, jit):
    fn, _, _positional, _keywords, extra = CASES[name]
    bound = functools.partial(fn, **extra)
    return jax.jit(bound) if jit else bound


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize(
    "shape,per_step,jit",
    [((7,), False, True), ((12, 3), True, True), ((9, 2, 3), True, True), ((12, 3), False, False)],
    ids=["T-scalar-jit", "TxB-per_step-jit", "TxBxB-per_step-jit", "TxB-scalar-eager"],
)
def test_matches_numpy_reference(name, shape, per_step, jit, float_dtype):
    _, ref, _, _, extra = CASES[name]
    inputs = _inputs(sum(shape) + 7 * per_step, shape, float_dtype, per_step)
    args, kwargs = _split(name, inputs)
    got = _compiled(name, jit)(*args, **kwargs)
    assert got.shape == shape
    assert got.dtype == float_dtype
    np.testing.assert_allclose(got, ref(*args, **kwargs, **extra), **tolerance(float_dtype))


@pytest.mark.parametrize("name", sorted(CASES))
def test_vmap_over_a_batch_axis_equals_batched_call(name):
    inputs = _inputs(3, (10, 4), np.float32, per_step=True)
    args, kwargs = _split(name, inputs)
    call = _all_positional(name)
    vmapped = jax.vmap(call, in_axes=1, out_axes=1)(*args, *kwargs.values())
    np.testing.assert_allclose(vmapped, call(*args, *kwargs.values()), rtol=1e-6, atol=1e-6)


def test_truncated_batch_equals_each_episode_computed_alone():
    batch = reference.random_batch(1, (24,), p_terminated=0.1, p_truncated=0.1)
    done = batch["terminated"] | batch["truncated"]
    ends = list(np.flatnonzero(done)) + [23]
    assert batch["truncated"][:-1].any() and batch["terminated"].any()
    full = {
        "returns": pgjax.discounted_returns(
            batch["rewards"].astype(np.float32),
            batch["next_values"].astype(np.float32),
            terminated=batch["terminated"],
            truncated=batch["truncated"],
            gamma=0.95,
        ),
        "gae": pgjax.gae(
            *[batch[k].astype(np.float32) for k in ("rewards", "values", "next_values")],
            terminated=batch["terminated"],
            truncated=batch["truncated"],
            gamma=0.95,
            lambda_=0.8,
        ),
    }
    start = 0
    for end in ends:
        piece = {k: v[start : end + 1] for k, v in batch.items()}
        alone_returns = pgjax.discounted_returns(
            piece["rewards"].astype(np.float32),
            piece["next_values"].astype(np.float32),
            terminated=piece["terminated"],
            truncated=piece["truncated"],
            gamma=0.95,
        )
        alone_gae = pgjax.gae(
            *[piece[k].astype(np.float32) for k in ("rewards", "values", "next_values")],
            terminated=piece["terminated"],
            truncated=piece["truncated"],
            gamma=0.95,
            lambda_=0.8,
        )
        np.testing.assert_allclose(full["returns"][start : end + 1], alone_returns, rtol=1e-6)
        np.testing.assert_allclose(full["gae"][start : end + 1], alone_gae, rtol=1e-5, atol=1e-6)
        start = end + 1


def test_truncation_bootstraps_but_termination_does_not():
    rewards = jnp.ones(3)
    next_values = jnp.full(3, 10.0)
    flags = jnp.array([False, True, False])
    none = jnp.zeros(3, bool)
    truncated = pgjax.discounted_returns(
        rewards, next_values, terminated=none, truncated=flags, gamma=0.5
    )
    terminated = pgjax.discounted_returns(
        rewards, next_values, terminated=flags, truncated=none, gamma=0.5
    )
    # step 1 is cut: truncation completes it with γ·V(s₂) = 5, termination with 0
    np.testing.assert_allclose(truncated, [1 + 0.5 * 6, 6, 1 + 5])
    np.testing.assert_allclose(terminated, [1 + 0.5 * 1, 1, 1 + 5])
    # δₜ bootstraps from V(sₜ₊₁) at a truncation as anywhere else: the flag changes nothing
    values = jnp.zeros(3)
    np.testing.assert_array_equal(
        pgjax.td_errors(rewards, values, next_values, terminated=none, truncated=flags, gamma=0.5),
        [6.0, 6.0, 6.0],
    )
    np.testing.assert_array_equal(
        pgjax.td_errors(rewards, values, next_values, terminated=flags, truncated=none, gamma=0.5),
        [6.0, 1.0, 6.0],
    )


# --- rlax, on inputs it can express: no truncation, one shared values array -------------


def _rlax_batch(seed, shape=(16, 5)):
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=shape).astype(np.float32)
    terminated = rng.random(shape) < 0.15
    values = rng.normal(size=(shape[0] + 1, shape[1])).astype(np.float32)
    gamma = np.float32(rng.uniform(0.8, 1.0))
    lam = np.float32(rng.uniform(0.0, 1.0))
    discount = (gamma * ~terminated).astype(np.float32)
    return rewards, terminated, values, gamma, lam, discount


def _over_batch(fn, *in_axes):
    return jax.jit(jax.vmap(fn, in_axes=in_axes, out_axes=1))


_RLAX = {
    "gae": _over_batch(rlax.truncated_generalized_advantage_estimation, 1, 1, None, 1),
    "lambda": _over_batch(rlax.lambda_returns, 1, 1, 1, None),
    "discounted": _over_batch(rlax.discounted_returns, 1, 1, 1),
    "n_step": _over_batch(functools.partial(rlax.n_step_bootstrapped_returns, n=4), 1, 1, 1),
    "td": jax.jit(jax.vmap(jax.vmap(rlax.td_learning))),
}
_PGJAX = {
    "gae": jax.jit(functools.partial(pgjax.gae, truncated=None)),
    "lambda": jax.jit(functools.partial(pgjax.lambda_returns, truncated=None)),
    "discounted": jax.jit(functools.partial(pgjax.discounted_returns, truncated=None)),
    "n_step": jax.jit(functools.partial(pgjax.n_step_returns, truncated=None, n=4)),
    "td": jax.jit(functools.partial(pgjax.td_errors, truncated=None)),
}


@pytest.mark.parametrize("seed", range(20))
def test_agrees_with_rlax_without_truncation(seed):
    rewards, terminated, values, gamma, lam, discount = _rlax_batch(seed)
    v, nv = values[:-1], values[1:]
    # rlax's per-step discounts, translated as the error hint says: terminated =
    # (discount == 0), γ = the non-zero discount
    flags = dict(terminated=discount == 0, gamma=gamma)
    assert np.array_equal(flags["terminated"], terminated)
    close = dict(rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        _PGJAX["gae"](rewards, v, nv, **flags, lambda_=lam),
        _RLAX["gae"](rewards, discount, lam, values),
        **close,
    )
    np.testing.assert_allclose(
        _PGJAX["lambda"](rewards, nv, **flags, lambda_=lam),
        _RLAX["lambda"](rewards, discount, nv, lam),
        **close,
    )
    np.testing.assert_allclose(
        _PGJAX["discounted"](rewards, nv, **flags),
        _RLAX["discounted"](rewards, discount, nv),
        **close,
    )
    np.testing.assert_allclose(
        _PGJAX["n_step"](rewards, nv, **flags),
        _RLAX["n_step"](rewards, discount, nv),
        **close,
    )
    np.testing.assert_allclose(
        _PGJAX["td"](rewards, v, nv, **flags),
        _RLAX["td"](v, rewards, discount, nv),
        **close,
    )


# --- properties on rollout-consistent values -----------------------------------------


@pytest.fixture(scope="module")
def rollout():
    batch = reference.random_batch(5, (30, 4), p_terminated=0.07, p_truncated=0.07)
    batch = {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in batch.items()}
    return batch, 0.97


def _flags(b, gamma):
    return dict(terminated=b["terminated"], truncated=b["truncated"], gamma=gamma)


def test_gae_lambda_one_plus_values_is_bootstrapped_monte_carlo(rollout):
    b, gamma = rollout
    advantages = pgjax.gae(
        b["rewards"], b["values"], b["next_values"], **_flags(b, gamma), lambda_=1.0
    )
    returns = pgjax.discounted_returns(b["rewards"], b["next_values"], **_flags(b, gamma))
    np.testing.assert_allclose(advantages + b["values"], returns, rtol=1e-5, atol=1e-5)


def test_gae_lambda_zero_is_td_error(rollout):
    b, gamma = rollout
    advantages = pgjax.gae(
        b["rewards"], b["values"], b["next_values"], **_flags(b, gamma), lambda_=0.0
    )
    deltas = pgjax.td_errors(b["rewards"], b["values"], b["next_values"], **_flags(b, gamma))
    np.testing.assert_allclose(advantages, deltas, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("lam", [0.0, 0.5, 0.95, 1.0])
def test_lambda_returns_are_gae_plus_values(rollout, lam):
    b, gamma = rollout
    advantages = pgjax.gae(
        b["rewards"], b["values"], b["next_values"], **_flags(b, gamma), lambda_=lam
    )
    returns = pgjax.lambda_returns(b["rewards"], b["next_values"], **_flags(b, gamma), lambda_=lam)
    np.testing.assert_allclose(returns, advantages + b["values"], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("n", [30, 31, 100])
def test_n_step_with_n_at_least_T_is_monte_carlo(rollout, n):
    b, gamma = rollout
    n_step = pgjax.n_step_returns(b["rewards"], b["next_values"], **_flags(b, gamma), n=n)
    returns = pgjax.discounted_returns(b["rewards"], b["next_values"], **_flags(b, gamma))
    np.testing.assert_allclose(n_step, returns, rtol=1e-5, atol=1e-5)


def test_one_step_return_is_td_target(rollout):
    b, gamma = rollout
    one = pgjax.n_step_returns(b["rewards"], b["next_values"], **_flags(b, gamma), n=1)
    deltas = pgjax.td_errors(b["rewards"], b["values"], b["next_values"], **_flags(b, gamma))
    np.testing.assert_allclose(one - b["values"], deltas, rtol=1e-6, atol=1e-6)


def test_discount_weights_restart_at_every_episode():
    terminated = np.array([False, False, True, False, False, False])
    truncated = np.array([False, False, False, False, True, False])
    weights = pgjax.discount_weights(terminated=terminated, truncated=truncated, gamma=0.5)
    np.testing.assert_allclose(weights, [1, 0.5, 0.25, 1, 0.5, 1])


# --- gradients -----------------------------------------------------------------------


def _grad_inputs():
    b = reference.random_batch(8, (6, 2), p_terminated=0.2, p_truncated=0.2)
    return b, 0.9, 0.8


RETURN_TARGETS = {
    "discounted_returns": lambda b, r, v, nv, g, lam, **kw: pgjax.discounted_returns(
        r, nv, **_flags(b, g), **kw
    ),
    "episode_returns": lambda b, r, v, nv, g, lam, **kw: pgjax.episode_returns(
        r, nv, **_flags(b, g), **kw
    ),
    "n_step_returns": lambda b, r, v, nv, g, lam, **kw: pgjax.n_step_returns(
        r, nv, **_flags(b, g), n=2, **kw
    ),
    "lambda_returns": lambda b, r, v, nv, g, lam, **kw: pgjax.lambda_returns(
        r, nv, **_flags(b, g), lambda_=lam, **kw
    ),
}
ADVANTAGES = {
    "td_errors": lambda b, r, v, nv, g, lam, **kw: pgjax.td_errors(r, v, nv, **_flags(b, g), **kw),
    "gae": lambda b, r, v, nv, g, lam, **kw: pgjax.gae(r, v, nv, **_flags(b, g), lambda_=lam, **kw),
    "n_step_advantages": lambda b, r, v, nv, g, lam, **kw: pgjax.n_step_advantages(
        r, v, nv, **_flags(b, g), n=3, **kw
    ),
}


@pytest.mark.parametrize("name", sorted(RETURN_TARGETS) + sorted(ADVANTAGES))
def test_no_gradient_flows_into_targets_by_default(name):
    fn = {**RETURN_TARGETS, **ADVANTAGES}[name]
    b, gamma, lam = _grad_inputs()
    r, v, nv = (b[k].astype(np.float32) for k in ("rewards", "values", "next_values"))
    grads = jax.grad(lambda r, v, nv: jnp.sum(fn(b, r, v, nv, gamma, lam)), argnums=(0, 1, 2))(
        r, v, nv
    )
    np.testing.assert_array_equal(grads[0], 0.0)
    np.testing.assert_array_equal(grads[2], 0.0)
    # advantages are target − V(sₜ): their only gradient is −1 into V(sₜ)
    np.testing.assert_array_equal(grads[1], -1.0 if name in ADVANTAGES else 0.0)


@pytest.mark.parametrize("name", sorted(RETURN_TARGETS) + sorted(ADVANTAGES))
def test_gradients_flow_when_targets_are_not_stopped(name):
    fn = {**RETURN_TARGETS, **ADVANTAGES}[name]
    b, gamma, lam = _grad_inputs()
    with jax.enable_x64(True):

        def f(r, v, nv):
            return fn(b, r, v, nv, gamma, lam, differentiate_targets=True)

        args = tuple(jnp.asarray(b[k]) for k in ("rewards", "values", "next_values"))
        # every estimator is linear in (r, V, V'), so first order is the whole story
        jax.test_util.check_grads(jax.jit(f), args, order=1, modes=["fwd", "rev"])
        # and the gradient is not trivially zero
        assert np.abs(jax.grad(lambda r: jnp.sum(f(r, *args[1:])))(args[0])).sum() > 0


def test_gradient_with_respect_to_per_step_gamma():
    b, _, _ = _grad_inputs()
    with jax.enable_x64(True):
        gamma = jnp.asarray(np.random.default_rng(0).uniform(0.6, 0.9, (6, 2)))

        def f(g):
            return pgjax.discounted_returns(
                b["rewards"],
                b["next_values"],
                terminated=b["terminated"],
                truncated=b["truncated"],
                gamma=g,
                differentiate_targets=True,
            )

        jax.test_util.check_grads(jax.jit(f), (gamma,), order=2, modes=["fwd", "rev"])


# --- bad input -------------------------------------------------------------------------


def _good(shape=(5, 2)):
    b = reference.random_batch(0, shape)
    return {k: (v.astype(np.float32) if v.dtype == np.float64 else v) for k, v in b.items()}


BAD_INPUTS = [
    # (function name, argument to replace, bad value, error type, message fragment)
    ("discounted_returns", "rewards", np.ones((5, 2), np.int32), TypeError, "rewards"),
    ("gae", "rewards", np.float32(1.0), ValueError, "rewards"),
    ("gae", "values", np.zeros((6, 2), np.float32), InputError, "values"),
    ("gae", "values", np.zeros((5,), np.float32), InputError, "values"),
    ("gae", "next_values", np.zeros((5, 3), np.float32), InputError, "next_values"),
    ("gae", "terminated", np.zeros((5,), bool), InputError, "terminated"),
    ("gae", "truncated", np.zeros((2, 5), bool), InputError, "truncated"),
    ("gae", "gamma", 1.5, ValueError, "gamma"),
    ("gae", "gamma", -0.1, ValueError, "gamma"),
    ("gae", "gamma", np.full((5,), 0.9, np.float32), InputError, "gamma"),
    ("gae", "lambda_", -0.1, ValueError, "lambda_"),
    ("gae", "lambda_", np.full((5, 2), 1.2, np.float32), ValueError, "lambda_"),
    ("lambda_returns", "lambda_", 2.0, ValueError, "lambda_"),
    ("n_step_returns", "n", 0, ValueError, "`n`"),
    ("n_step_returns", "n", 2.0, TypeError, "`n`"),
    ("n_step_advantages", "n", -3, ValueError, "`n`"),
    ("td_errors", "next_values", np.zeros((5, 2), np.int32), TypeError, "next_values"),
    ("td_errors", "truncated", np.zeros((5, 3), bool), InputError, "truncated"),
    ("td_errors", "truncated", np.zeros((5, 2), np.float32), InputError, "`truncated` must be a"),
    ("gae", "terminated", np.zeros((5, 2), np.float32), InputError, "`terminated` must be a"),
    ("gae", "gamma", np.zeros((), bool), InputError, "`gamma` must be a real number"),
    ("discount_weights", "gamma", 1.01, ValueError, "gamma"),
    ("discount_weights", "truncated", np.zeros((4, 2), bool), InputError, "truncated"),
    ("episode_returns", "next_values", np.zeros((4, 2), np.float32), InputError, "next_values"),
]
SIGNATURES = {  # every argument each takes (all passed by keyword below)
    "discounted_returns": ("rewards", *FLAGS),
    "episode_returns": ("rewards", "next_values", *FLAGS),
    "gae": ("rewards", "values", "next_values", *FLAGS, "lambda_"),
    "lambda_returns": ("rewards", "next_values", *FLAGS, "lambda_"),
    "n_step_returns": ("rewards", "next_values", *FLAGS, "n"),
    "n_step_advantages": ("rewards", "values", "next_values", *FLAGS, "n"),
    "td_errors": ("rewards", "values", "next_values", *FLAGS),
    "discount_weights": FLAGS,
}


@pytest.mark.parametrize(
    "name,arg,value,error,message",
    BAD_INPUTS,
    ids=[f"{c[0]}-{c[1]}-{i}" for i, c in enumerate(BAD_INPUTS)],
)
@pytest.mark.parametrize("jit", [False, True], ids=["eager", "jit"])
def test_bad_input_names_the_argument(name, arg, value, error, message, jit):
    kwargs = {**_good(), "gamma": 0.9, "lambda_": 0.9, "n": 2}
    kwargs = {k: kwargs[k] for k in SIGNATURES[name]}
    kwargs[arg] = value
    fn = getattr(pgjax, name)
    static = {k: kwargs.pop(k) for k in ("n",) if k in kwargs}
    arrays = {k: v for k, v in kwargs.items() if not np.isscalar(v)}
    scalars = {k: v for k, v in kwargs.items() if np.isscalar(v)}
    if jit and error is ValueError and arg in ("gamma", "lambda_"):
        # a traced array's values are unknown at trace time: ranges are checked where the
        # value is concrete, as it is when closed over (how γ and λ are normally passed)
        scalars[arg] = arrays.pop(arg, value)
    call = functools.partial(fn, **static, **scalars)
    if jit:
        call = jax.jit(call)
    assert_input_error(lambda: call(**arrays), error, message, function=name)


def test_range_checks_skip_traced_gamma_without_error():
    b = _good()
    out = jax.jit(pgjax.discounted_returns)(
        b["rewards"], terminated=b["terminated"], truncated=b["truncated"], gamma=jnp.float32(0.9)
    )
    assert np.isfinite(out).all()


def test_extreme_but_legal_inputs_stay_finite():
    rewards = jnp.full((200, 3), 1e30, jnp.float32)
    flags = jnp.zeros((200, 3), bool)
    for gamma in (0.0, 1.0):
        out = pgjax.discounted_returns(rewards, terminated=flags, truncated=flags, gamma=gamma)
        assert not np.isnan(out).any()
    zeros = rewards * 0
    tiny = pgjax.gae(zeros, zeros, zeros, terminated=flags, truncated=flags, gamma=1.0, lambda_=1.0)
    assert np.all(tiny == 0)
