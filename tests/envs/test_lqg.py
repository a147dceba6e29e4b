"""The LQG world against the gymnax API, a plain-numpy float64 step, scipy's matrix
exponential (the default tables), its own noise distributions, and analytic gradients
through its transition (pgjax.exact.lqg is checked in tests/test_exact_lqg.py)."""

import functools

import gymnax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from pgjax import envs
from pgjax.envs import lqg

NUM_ENVS = 20_000
FAMILY_SE = 4.5  # every entry of a sample mean / covariance, in its standard errors


def _tables(seed: int = 0, n: int = 3, m: int = 2) -> dict:
    rng = np.random.default_rng(seed)
    root_q, root_r = rng.normal(size=(n, n)), rng.normal(size=(m, m))
    return dict(
        A=rng.normal(size=(n, n)) / np.sqrt(n),
        B=rng.normal(size=(n, m)),
        Q=root_q @ root_q.T,
        R=root_r @ root_r.T + np.eye(m),
        noise_factor=np.tril(rng.normal(size=(n, n))),
        initial_factor=rng.normal(size=(n, n)),
    )


# one 3-state, 2-input world for the numpy comparisons, shared by the compiled functions
ENV, PARAMS = envs.make("LQG", **_tables(), max_steps_in_episode=3)
batched_reset = jax.jit(lambda keys, params: jax.vmap(ENV.reset, in_axes=(0, None))(keys, params))
batched_step = jax.jit(
    lambda keys, state, actions, params: jax.vmap(ENV.step, in_axes=(0, 0, 0, None))(
        keys, state, actions, params
    )
)


def _numpy(x) -> np.ndarray:
    return np.asarray(x, np.float64)


def test_make_builds_the_documented_double_integrator():
    env, params = envs.make("LQG")
    assert isinstance(env, envs.LQG)
    assert isinstance(env, gymnax.environments.environment.Environment)
    assert env.name == "LQG" and "LQG" in envs.names() and env.num_actions == 1
    assert all(jax.tree.leaves(jax.tree.map(np.array_equal, params, env.default_params)))
    dt = lqg.TIME_STEP
    # zero-order hold by scipy's matrix exponential: expm([[A_c, B_c], [0, 0]] dt)
    held = scipy.linalg.expm(np.array([[0, 1, 0], [0, 0, 1], [0, 0, 0]]) * dt)
    np.testing.assert_allclose(params.A, held[:2, :2], rtol=1e-6)
    np.testing.assert_allclose(params.B, held[:2, 2:], rtol=1e-6)
    assert params.discount == 0.99 and params.max_steps_in_episode == 200
    np.testing.assert_allclose(env.problem(params).W, 0.0025 * np.eye(2), rtol=1e-6)


def test_integrator_chains_are_the_zero_order_hold_of_their_continuous_systems():
    n, m, dt = 4, 2, 0.3
    A, B = lqg.integrator_chain(n, m, dt)
    continuous = np.zeros((n + m, n + m))
    continuous[:n, :n] = np.eye(n, k=1)
    continuous[n - 1, n] = continuous[n - 2, n + 1] = 1.0  # input k at level n − 1 − k
    held = scipy.linalg.expm(continuous * dt)
    np.testing.assert_allclose(A, held[:n, :n], rtol=1e-12)
    np.testing.assert_allclose(B, held[:n, n:], rtol=1e-12, atol=1e-15)


def test_spaces_shapes_and_dtypes():
    env, params = envs.make("LQG")
    obs, state = env.reset(jax.random.key(0), params)
    obs_space = env.observation_space(params)
    assert obs.shape == obs_space.shape == (2,) and obs.dtype == obs_space.dtype == jnp.float32
    assert bool(obs_space.contains(obs)) and bool(env.state_space(params).contains(state))
    action_space = env.action_space(params)
    assert action_space.shape == (1,) and action_space.high == params.action_bound
    action = action_space.sample(jax.random.key(1))
    assert np.all(np.isfinite(action)) and bool(action_space.contains(action))
    obs, state, reward, terminated, truncated, info = env.step(
        jax.random.key(2), state, action, params
    )
    assert obs.shape == (2,) and obs.dtype == jnp.float32
    assert reward.shape == () and reward.dtype == jnp.float32
    assert terminated.shape == truncated.shape == () and terminated.dtype == jnp.bool_
    assert truncated.dtype == jnp.bool_ and not bool(terminated)
    assert info["final_observation"].shape == (2,)
    assert bool(env.state_space(params).contains(state))
    # the loops act with unbounded Gaussian samples: far outside the nominal bound is fine
    _, _, far, *_ = env.step(jax.random.key(3), state, jnp.array([1e3]), params)
    assert np.isfinite(far)


def test_dynamics_equals_a_numpy_step_for_batches():
    rng = np.random.default_rng(1)
    x, u, w = rng.normal(size=(5, 3)), rng.normal(size=(5, 2)), rng.normal(size=(5, 3))
    next_x, reward = lqg.dynamics(
        PARAMS, x.astype(np.float32), u.astype(np.float32), w.astype(np.float32)
    )
    A, B, Q, R = (_numpy(getattr(PARAMS, f)) for f in "ABQR")
    np.testing.assert_allclose(next_x, x @ A.T + u @ B.T + w, rtol=1e-5, atol=1e-5)
    expected = -(np.einsum("bi,ij,bj->b", x, Q, x) + np.einsum("bi,ij,bj->b", u, R, u))
    np.testing.assert_allclose(reward, expected, rtol=1e-5)
    assert next_x.shape == (5, 3) and reward.shape == (5,)


def test_steps_move_by_the_tables_plus_noise_of_covariance_w():
    """x' − (Ax + Bu) over 20000 envs: mean 0 and covariance FFᵀ (each entry within 4.5
    standard errors estimated from the samples); the reward is −(xᵀQx + uᵀRu) of x."""
    keys = jax.random.split(jax.random.key(4), NUM_ENVS)
    obs, state = batched_reset(keys, PARAMS)
    actions = np.random.default_rng(2).normal(size=(NUM_ENVS, 2)).astype(np.float32)
    next_obs, _, reward, terminated, truncated, info = batched_step(
        jax.random.split(jax.random.key(5), NUM_ENVS), state, actions, PARAMS
    )
    x, u = _numpy(obs), _numpy(actions)
    A, B, Q, R = (_numpy(getattr(PARAMS, f)) for f in "ABQR")
    np.testing.assert_array_equal(next_obs, info["final_observation"])  # no reset at step 1
    assert not np.any(terminated) and not np.any(truncated)
    expected = -(np.einsum("bi,ij,bj->b", x, Q, x) + np.einsum("bi,ij,bj->b", u, R, u))
    np.testing.assert_allclose(reward, expected, rtol=1e-4, atol=1e-4)
    for samples, factor in [
        (_numpy(next_obs) - x @ A.T - u @ B.T, PARAMS.noise_factor),
        (x, PARAMS.initial_factor),
    ]:  # the noise, and x₀ of the reset
        covariance = _numpy(factor) @ _numpy(factor).T
        se = np.sqrt(np.diag(covariance) / NUM_ENVS)
        assert np.all(np.abs(samples.mean(0)) < FAMILY_SE * se)
        products = samples[:, :, None] * samples[:, None, :]
        products_se = products.std(0, ddof=1) / np.sqrt(NUM_ENVS)
        assert np.all(np.abs(products.mean(0) - covariance) < FAMILY_SE * products_se)


def test_truncation_at_the_time_limit_and_the_final_observation():
    # no process noise, so that the step's successor is the numpy step A x + B u exactly
    params = PARAMS.replace(noise_factor=jnp.zeros((3, 3), jnp.float32))
    keys = jax.random.split(jax.random.key(6), NUM_ENVS)  # the compiled batch size
    obs, state = batched_reset(keys, params)
    action = np.tile(np.array([[0.5, -1.0]], np.float32), (NUM_ENVS, 1))
    A, B = _numpy(params.A), _numpy(params.B)
    for t in range(3):
        step_keys = jax.random.split(jax.random.key(10 + t), NUM_ENVS)
        expected = _numpy(obs) @ A.T + action @ B.T
        obs, state, _, terminated, truncated, info = batched_step(step_keys, state, action, params)
        assert not np.any(terminated) and np.all(np.asarray(truncated) == (t == 2))
        np.testing.assert_allclose(info["final_observation"], expected, rtol=1e-5, atol=1e-5)
    # after the limit: the observation and state of a reset with step's reset key
    reset_keys = jax.vmap(lambda key: jax.random.split(key)[1])(step_keys)
    reset_obs, reset_state = batched_reset(reset_keys, params)
    np.testing.assert_array_equal(obs, reset_obs)
    np.testing.assert_array_equal(state.x, reset_state.x)
    assert np.all(np.asarray(state.time) == 0)
    assert not np.allclose(info["final_observation"], obs)


def test_vmapped_steps_equal_single_steps():
    keys = jax.random.split(jax.random.key(7), NUM_ENVS)
    _, state = batched_reset(keys, PARAMS)
    actions = np.random.default_rng(3).normal(size=(NUM_ENVS, 2)).astype(np.float32)
    batched = batched_step(keys, state, actions, PARAMS)
    single = ENV.step(keys[5], jax.tree.map(lambda leaf: leaf[5], state), actions[5], PARAMS)
    for one, many in zip(jax.tree.leaves(single), jax.tree.leaves(batched), strict=True):
        np.testing.assert_allclose(one, many[5], rtol=1e-6, atol=1e-6)


def test_make_takes_shapes_from_the_tables_and_checks_them():
    env, params = envs.make("LQG", R=[[0.5]], discount=0.95, max_steps_in_episode=7)
    assert params.R.dtype == jnp.float32 and float(params.R[0, 0]) == 0.5
    assert params.discount == 0.95 and params.max_steps_in_episode == 7
    env, params = envs.make("LQG", A=np.eye(3))
    assert (env.num_states, env.num_actions) == (3, 1) and params.B.shape == (3, 1)
    assert params.Q.shape == params.noise_factor.shape == (3, 3)
    assert (ENV.num_states, ENV.num_actions) == (3, 2) and PARAMS.R.shape == (2, 2)
    with pytest.raises(ValueError, match=r"`B` must be shaped \[n, m\] with n = 3 \(from `A`\)"):
        envs.make("LQG", A=np.eye(3), B=np.ones((2, 1)))
    with pytest.raises(ValueError, match=r"`R` must be shaped \[m, m\] with m = 2"):
        envs.make("LQG", B=np.ones((2, 2)), R=np.eye(3))
    with pytest.raises(ValueError, match=r"`Q` must be shaped \[n, n\], got shape \(2,\)"):
        envs.make("LQG", Q=np.ones(2))
    with pytest.raises(TypeError, match="noise_factor"):
        envs.make("LQG", noise_cov=np.eye(2))


def test_wrong_params_or_actions_are_named_errors():
    env, params = envs.make("LQG")
    _, state = env.reset(jax.random.key(0), params)
    with pytest.raises(ValueError, match=r"`params.A` must be shaped \[n, n\] = \(2, 2\)"):
        env.step(jax.random.key(0), state, jnp.zeros(1), params.replace(A=jnp.eye(3)))
    with pytest.raises(ValueError, match=r"the action must be shaped \[m\] = \(1,\)"):
        env.step(jax.random.key(0), state, jnp.zeros(2), params)
    with pytest.raises(ValueError, match="at least one state"):
        envs.LQG(0, 1)


def test_transition_gradients_are_the_analytic_ones():
    """r₀ + r₁ through two steps; ∂/∂u₀ = −2Ru₀ − 2BᵀQx₁ with the gradient through the
    transition, −2Ru₀ without it (gymnax stops it by default)."""
    env, params = envs.make("LQG")
    x0 = jnp.array([0.3, -0.7], jnp.float32)
    state = lqg.EnvState(time=jnp.int32(0), x=x0)
    u1 = jnp.array([0.2], jnp.float32)
    keys = jax.random.split(jax.random.key(8), 2)

    @functools.partial(jax.jit, static_argnums=1)
    @functools.partial(jax.grad, argnums=0)
    def two_rewards(u0, world):
        _, s1, r0, *_ = world.step_env(keys[0], state, u0, params)
        _, _, r1, *_ = world.step_env(keys[1], s1, u1, params)
        return r0 + r1

    u0 = jnp.array([0.4], jnp.float32)
    with_gradient = two_rewards(u0, env.with_transition_gradients())
    without = two_rewards(u0, env)
    A, B, Q, R = (_numpy(getattr(params, f)) for f in "ABQR")
    w0 = _numpy(env.sample_process_noise(keys[0], params))  # the noise step_env draws
    x1 = A @ _numpy(x0) + B @ _numpy(u0) + w0
    np.testing.assert_allclose(
        with_gradient, -2 * R @ _numpy(u0) - 2 * B.T @ Q @ x1, rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(without, -2 * R @ _numpy(u0), rtol=1e-5, atol=1e-6)
    # and the pathwise estimator's step: dynamics with exogenous w, the same numbers
    step = functools.partial(lqg.dynamics, params)

    def through_dynamics(u0):
        x1, r0 = step(x0, u0, jnp.asarray(w0, jnp.float32))
        return r0 + step(x1, u1, jnp.zeros(2))[1]

    np.testing.assert_allclose(jax.jit(jax.grad(through_dynamics))(u0), with_gradient, rtol=1e-5)
