"""Networks name their parameters by role, and the by-role views reach them by what they
do; heads sample, score and rank actions."""

import functools
import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pgjax.algos import networks


@pytest.mark.parametrize("network", ["mlp", "linear"])
def test_actor_critic_parameters_are_policy_and_value(network):
    model = networks.ActorCritic(3, True, network, (8,))
    params = model.init(jax.random.key(0), jnp.zeros((2, 4)))
    assert set(params["params"]) == {"policy", "value"}
    roles = networks.ActorCriticParams.of(params)
    assert roles.merged() == params
    policy = networks.PolicyNet(3, True, network, (8,))
    value = networks.ValueNet(network, (8,))
    obs = jax.random.normal(jax.random.key(1), (5, 4))
    head, v = model.apply(params, obs)
    np.testing.assert_array_equal(head.logits, policy.apply({"params": roles.policy}, obs).logits)
    np.testing.assert_array_equal(v, value.apply({"params": roles.value}, obs))


def test_a_shared_torso_cannot_be_split_by_role():
    model = networks.ActorCritic(2, False, "mlp", (8,), shared_torso=True)
    params = model.init(jax.random.key(0), jnp.zeros((1, 3)))
    assert set(params["params"]) == {"torso", "policy", "value"}
    with pytest.raises(ValueError, match="shared torso"):
        networks.ActorCriticParams.of(params)


def _numpy_mlp(layers, x):
    """The hidden layers (tanh, the default activation), in float64."""
    for layer in layers:
        x = np.tanh(x @ np.asarray(layer.kernel, np.float64) + np.asarray(layer.bias, np.float64))
    return x


def _numpy_dense(layer, x):
    return x @ np.asarray(layer.kernel, np.float64) + np.asarray(layer.bias, np.float64)


@pytest.mark.parametrize("network,shared_torso", [("mlp", False), ("linear", False), ("mlp", True)])
@pytest.mark.parametrize("discrete", [True, False])
def test_the_by_role_view_computes_the_actor_critic_in_numpy(network, shared_torso, discrete):
    model = networks.ActorCritic(2, discrete, network, (8, 6), shared_torso=shared_torso)
    params = model.init(jax.random.key(0), jnp.zeros((1, 3)))
    params = jax.tree.map(  # away from the initial zeros, so every part shows
        lambda x: jax.random.normal(jax.random.key(x.size), x.shape), params
    )
    obs = jax.random.normal(jax.random.key(1), (5, 3))
    head, value = model.apply(params, obs)
    obs = np.asarray(obs, np.float64)
    view = networks.by_role(params)
    if network == "linear":
        features = np.concatenate([obs, np.ones((5, 1))], -1)
        out = features @ np.asarray(view.policy.theta, np.float64)
        want_value = features @ np.asarray(view.value.kappa, np.float64)
        assert view.policy.hidden == () and view.policy.out is None and view.value.out is None
    else:
        out = _numpy_dense(view.policy.out, _numpy_mlp(view.policy.hidden, obs))
        want_value = _numpy_dense(view.value.out, _numpy_mlp(view.value.hidden, obs))[:, 0]
        assert view.policy.theta is None and view.value.kappa is None
        assert [layer.kernel.shape for layer in view.policy.hidden] == [(3, 8), (8, 6)]
    np.testing.assert_allclose(head.logits if discrete else head.mean, out, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(value, want_value, rtol=1e-5, atol=1e-5)
    if discrete:
        assert view.policy.log_std is None
    else:
        np.testing.assert_array_equal(head.log_std, np.broadcast_to(view.policy.log_std, (5, 2)))


def test_the_policy_and_value_views_read_the_networks_on_their_own():
    obs = jnp.zeros((1, 4))
    policy = networks.PolicyNet(2, False, "linear")
    policy_params = policy.init(jax.random.key(0), obs)
    view = networks.PolicyParams.of(policy_params)
    assert view.theta.shape == (5, 2) and view.log_std.shape == (2,)
    assert networks.PolicyParams.of(policy_params["params"]) == view  # without flax's level
    critic = networks.QNetwork(3, (8,), "tanh")
    q_view = networks.ValueParams.of(critic.init(jax.random.key(0), obs))
    assert q_view.out.kernel.shape == (8, 3) and len(q_view.hidden) == 1
    actor = networks.DeterministicActor(2, (-1.0, -1.0), (1.0, 1.0), (0.1, 0.1), hidden=(8,))
    actor_view = networks.PolicyParams.of(actor.init(jax.random.key(0), obs))
    assert actor_view.out.kernel.shape == (8, 2) and actor_view.log_std is None  # σ is fixed


def test_hidden_layers_are_in_the_order_they_apply_past_ten():
    widths = tuple(range(2, 14))  # 12 layers: Dense_10 and Dense_11 sort before Dense_2 by name
    mlp = networks.MLP(widths, "tanh")
    params = jax.jit(mlp.init)(jax.random.key(0), jnp.zeros((1, 1)))  # one program
    layers = networks.hidden_layers(params["params"])
    assert [layer.kernel.shape for layer in layers] == list(
        zip((1, *widths[:-1]), widths, strict=True)
    )


def test_by_role_names_what_it_expects_of_a_lone_policy():
    policy = networks.PolicyNet(2, True, "mlp", (4,))
    params = policy.init(jax.random.key(0), jnp.zeros((1, 3)))
    message = (
        r"^by_role: `params` must be an ActorCritic's, with 'policy' and 'value', got "
        r"\['head', 'torso'\]; a lone policy's view is PolicyParams.of\(params\)$"
    )
    with pytest.raises(ValueError, match=message):
        networks.by_role(params)


# ------------------------------------------- the orthogonal initialiser, flax's bit for bit

SHAPES = [(4, 64), (64, 64), (64, 2), (64, 1), (2, 3, 5)]  # tall, square, wide, 3-d
SCALES = (1.0, 2**0.5, 0.01)


def flax_orthogonal(scale):
    return nn.initializers.orthogonal(scale)


@pytest.mark.parametrize("shape", SHAPES)
def test_orthogonal_is_flax_orthogonal_bit_for_bit(shape):
    key = jax.random.key(3)
    raw = jax.random.PRNGKey(3)  # the legacy uint32 key flax's modules pass

    def every_scale(make):  # one program per initialiser and shape, not one per scale
        return jax.jit(lambda key: [make(scale)(key, shape) for scale in SCALES])

    ours_every, theirs_every = (
        every_scale(networks.orthogonal)(key),
        every_scale(flax_orthogonal)(key),
    )
    for scale, ours_jitted, theirs_jitted in zip(SCALES, ours_every, theirs_every, strict=True):
        ours, theirs = networks.orthogonal(scale), flax_orthogonal(scale)
        np.testing.assert_array_equal(ours(key, shape), theirs(key, shape), err_msg=str(scale))
        np.testing.assert_array_equal(ours_jitted, theirs_jitted, err_msg=str(scale))
        np.testing.assert_array_equal(ours(raw, shape), theirs(raw, shape), err_msg=str(scale))


def _row_by_row(f):
    """What ``jax.vmap(f)`` means, each row computed alone: ``lax.map``, a loop over the
    rows, in which flax's initialiser is its unbatched QR."""
    return functools.partial(jax.lax.map, f)


@pytest.mark.parametrize("shape", SHAPES)
def test_orthogonal_under_vmap_is_flax_orthogonal_row_by_row(shape):
    """pgjax's initialiser under every vmap gives flax's, row by row. flax's own vmapped
    program is not run here: its batched LAPACK QR is the kernel that can deadlock XLA:CPU's
    concurrency-optimised scheduler (benchmarks/deadlock.py), and a suite worker running it
    as this test's reference once hung there (2026-12-24)."""
    ours, theirs = networks.orthogonal(1.5), flax_orthogonal(1.5)

    def batched(init, batch):
        """One program per initialiser: batched over keys, twice over a grid of them, over
        something else with the key shared (the initialiser is not batched at all), and
        with a key batched on the inner level only."""

        def program(keys, grid, shared, scales):
            return (
                batch(lambda key: init(key, shape))(keys),
                batch(batch(lambda key: init(key, shape)))(grid),
                batch(lambda s: s * init(shared, shape))(scales),
                batch(lambda s: batch(lambda k: s * init(k, shape))(keys[:2]))(scales),
            )

        return jax.jit(program)

    keys = jax.random.split(jax.random.key(4), 6)
    args = (keys, keys.reshape(2, 3), jax.random.key(5), jnp.arange(3.0))
    reference = batched(theirs, _row_by_row)
    flax_calls = lapack_calls(reference.lower(*args).as_text())
    assert flax_calls and all(batch == "0" for _, batch in flax_calls), flax_calls
    got, want = batched(ours, jax.vmap)(*args), reference(*args)
    for part, a, b in zip(("keys", "grid", "shared key", "inner keys"), got, want, strict=True):
        np.testing.assert_array_equal(a, b, err_msg=part)


def test_orthogonal_column_axis_and_dtype_are_flax_ones():
    key, shape, axes = jax.random.key(6), (3, 4, 5), (0, 1, -1)

    def every_axis(make):  # one program per initialiser, not op by op
        return jax.jit(lambda key: [make(1.0, axis)(key, shape) for axis in axes])

    ours_every, theirs_every = (
        every_axis(networks.orthogonal)(key),
        every_axis(nn.initializers.orthogonal)(key),
    )
    for axis, ours, theirs in zip(axes, ours_every, theirs_every, strict=True):
        np.testing.assert_array_equal(ours, theirs, err_msg=str(axis))
    with jax.enable_x64(True):
        ours = jax.jit(lambda key: networks.orthogonal(1.0)(key, (4, 4), jnp.float64))(key)
        theirs = jax.jit(lambda key: flax_orthogonal(1.0)(key, (4, 4), jnp.float64))(key)
        assert ours.dtype == jnp.float64
        np.testing.assert_array_equal(ours, theirs)


def lapack_calls(lowered_text: str) -> list[tuple[str, str]]:
    """``(kernel, num_batch_dims)`` of every LAPACK custom call in a lowered program."""
    return re.findall(r"custom_call @(\w*lapack\w*)\(.*?num_batch_dims = \"(\d+)\"", lowered_text)


def test_no_batched_lapack_kernel_under_vmap_only_unbatched_ones():
    keys = jax.random.split(jax.random.key(0), 3)

    def program(init):
        return jax.jit(jax.vmap(lambda key: init(key, (4, 64)))).lower(keys).as_text()

    # what the check sees: flax's initialiser under vmap is a batched QR
    assert ("lapack_sgeqrf_ffi", "1") in lapack_calls(program(flax_orthogonal(1.0)))
    ours = lapack_calls(program(networks.orthogonal(1.0)))
    assert ours and all(batch == "0" for _, batch in ours), ours
