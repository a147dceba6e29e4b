"""Analytic policy gradient: the Trainer contract, and one update against jax.grad of a
hand-written unroll of gymnax's step_env with the same keys."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax.algos import apg, networks

NUM_SEEDS = 2
# 2 envs × 4-step unrolls, 2 updates: tiny to compile; Adam without clipping, so the
# first step is known in closed form
CONFIG = apg.APGConfig(
    total_timesteps=16,
    num_envs=2,
    max_episode_steps=4,
    hidden=(8,),
    learning_rate=0.01,
    max_grad_norm=None,
)


@functools.cache
def _seeds_run():
    """Two seeds trained as ``pgjax train`` trains them (pgjax.runs.checkpoint): the
    initial states from one program, then chunks of ``trainer.run`` under jit(vmap), here
    of one update each (one program to compile). ``(trainer, start, after the first
    update, (final state, metrics [seeds, updates]))``."""
    trainer = apg.make_train(CONFIG, *pgjax.envs.make("Pendulum-v1"))
    start = jax.jit(jax.vmap(trainer.init))(jax.random.split(jax.random.key(0), NUM_SEEDS))
    chunk = jax.jit(jax.vmap(lambda state: trainer.run(state, 1)))
    first, first_metrics = chunk(start)
    state, last_metrics = chunk(first)
    metrics = jax.tree.map(lambda a, b: np.concatenate([a, b], 1), first_metrics, last_metrics)
    return trainer, start, first, (state, metrics)


def test_two_seeds_train_under_jit_vmap_with_finite_metrics():
    trainer, _, _, (state, metrics) = _seeds_run()
    assert trainer.num_updates == 2 and trainer.steps_per_update == 2 * 4
    assert set(metrics) >= {
        "episode_return",
        "discounted_return",
        "grad_norm",
        "policy_std",
        "episode_length",
        "episodes",
        "transitions",
    }
    for name, values in metrics.items():
        assert values.shape == (NUM_SEEDS, 2), name
        assert np.isfinite(values).all(), name
    np.testing.assert_array_equal(metrics["transitions"], 8.0)  # Pendulum never terminates
    obs = jnp.zeros((5, 3))
    head = trainer.policy.head(jax.tree.map(lambda x: x[0], trainer.policy.params_of(state)), obs)
    assert isinstance(head, networks.DiagonalGaussian) and head.mean.shape == (5, 1)


def _reference(
    env, env_params, actor, params, key, *, num_envs, horizon, gamma, truncation, dynamics_gradient
):
    """The update's unroll written out step by step, with the update's keys:
    ``(J, (undiscounted returns, lengths))``, J the mean discounted return (traced in
    `params`, so jax.grad of it is the reference gradient)."""
    env = env.with_transition_gradients()
    step = jax.vmap(env.step_env, (0, 0, 0, None))
    _, gradient_key = jax.random.split(key)
    reset_key, noise_key, env_key = jax.random.split(gradient_key, 3)
    obs, state = jax.vmap(env.reset, (0, None))(jax.random.split(reset_key, num_envs), env_params)
    action_dim = env.action_space(env_params).shape[0]
    noise = jax.random.normal(noise_key, (horizon, num_envs, action_dim))
    keys = jax.random.split(env_key, (horizon, num_envs))
    alive = objective = total = length = jnp.zeros(num_envs)
    alive = alive + 1.0
    for t in range(horizon):
        if truncation is not None and t > 0 and t % truncation == 0:
            state, obs = jax.lax.stop_gradient((state, obs))
        head = actor.apply(params, obs)
        action = head.mean + jnp.exp(head.log_std) * noise[t]
        env_in = state if dynamics_gradient else jax.lax.stop_gradient(state)
        obs, state, reward, terminated, _ = step(keys[t], env_in, action, env_params)
        objective = objective + gamma**t * alive * reward
        total = total + alive * reward
        length = length + alive
        alive = alive * (1.0 - terminated.astype(jnp.float32))
    return jnp.mean(objective), (total, length)


def _update(env_name, env_overrides, **overrides):
    """One update of a fresh APG state: ``(env, env_params, cfg, state, new_state, metrics)``."""
    env, env_params = pgjax.envs.make(env_name, **env_overrides)
    cfg = apg.APGConfig(**{**vars(CONFIG), **overrides})
    trainer = apg.make_train(cfg, env, env_params)
    state = jax.jit(trainer.init)(jax.random.key(3))  # as `pgjax train` makes it: one program
    return (env, env_params, cfg, state, *jax.jit(trainer.update)(state))


def _check_update_against_reference(env, env_params, cfg, state, new_state, metrics):
    actor = networks.policy_for_env(env, env_params, cfg.network, cfg.hidden, cfg.activation)
    (objective, (returns, lengths)), grads = jax.value_and_grad(_reference, 3, has_aux=True)(
        env,
        env_params,
        actor,
        state.params,
        state.key,
        num_envs=cfg.num_envs,
        horizon=cfg.max_episode_steps,
        gamma=cfg.gamma,
        truncation=cfg.truncation,
        dynamics_gradient=cfg.dynamics_gradient,
    )
    flat_grads = np.concatenate([np.ravel(g) for g in jax.tree.leaves(grads)])
    assert np.linalg.norm(flat_grads) > 1e-3  # a gradient worth comparing
    np.testing.assert_allclose(metrics["grad_norm"], np.linalg.norm(flat_grads), rtol=1e-4)
    np.testing.assert_allclose(metrics["discounted_return"], objective, rtol=1e-5)
    np.testing.assert_allclose(metrics["episode_return"], np.mean(returns), rtol=1e-5)
    np.testing.assert_allclose(metrics["transitions"], np.sum(lengths))
    # Adam's first step ascending g: θ + α g / (|g| + ε) elementwise (m̂ = g, v̂ = g²)
    expected = jax.tree.map(
        lambda p, g: p + cfg.learning_rate * g / (jnp.abs(g) + 1e-5), state.params, grads
    )
    for got, want in zip(jax.tree.leaves(new_state.params), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(got, want, atol=cfg.learning_rate * 1e-3)
    return lengths


def test_the_first_update_of_a_seed_ascends_the_gradient_of_a_hand_written_unroll():
    _, start, first, (_, metrics) = _seeds_run()  # full backpropagation
    seed = functools.partial(jax.tree.map, lambda x: x[0])  # seed 0 ([0, 0]: its 1st update)
    _check_update_against_reference(
        *pgjax.envs.make("Pendulum-v1"),
        CONFIG,
        seed(start),
        seed(first),
        jax.tree.map(lambda x: x[0, 0], metrics),
    )


@pytest.mark.parametrize("truncation,dynamics_gradient", [(2, True), (None, False)])
def test_truncation_and_the_dynamics_gradient_reach_the_estimator(truncation, dynamics_gradient):
    _check_update_against_reference(
        *_update("Pendulum-v1", {}, truncation=truncation, dynamics_gradient=dynamics_gradient)
    )


def test_rewards_after_a_termination_are_masked_out():
    # the goal just right of the start region: some cars reach it inside the unroll
    lengths = _check_update_against_reference(
        *_update("MountainCarContinuous-v0", {"goal_position": -0.45}, num_envs=4)
    )
    assert ((lengths > 0) & (lengths < CONFIG.max_episode_steps)).any(), lengths


def test_the_gradient_on_the_lqg_world_is_the_exact_finite_horizon_gradient_in_mean():
    env, env_params = pgjax.envs.make("LQG")  # the double integrator, γ = 0.99
    horizon, num_envs, num_batches = 10, 256, 32
    cfg = apg.APGConfig(
        network="linear",
        num_envs=num_envs,
        max_episode_steps=horizon,
        gamma=float(env_params.discount),
    )
    actor = networks.policy_for_env(env, env_params, "linear")
    gradient = apg.make_gradient(cfg, apg.differentiable(env, env_params, cfg), env_params, actor)
    gain, std = np.array([[-0.8, -1.2]], np.float32), np.array([0.5], np.float32)
    # the linear policy u = θᵀ[x, 1] + σε with θ = [Kᵀ; 0]
    params = {
        "params": {
            "theta": jnp.asarray(np.concatenate([gain.T, [[0.0]]])),
            "log_std": jnp.log(jnp.asarray(std)),
        }
    }
    grads, _ = jax.jit(jax.vmap(gradient, (None, 0)))(
        params, jax.random.split(jax.random.key(5), num_batches)
    )
    samples = np.concatenate(
        [
            np.asarray(networks.PolicyParams.of(grads).theta).reshape(num_batches, -1),
            np.asarray(networks.PolicyParams.of(grads).log_std),
        ],
        axis=1,
    )
    problem = env.problem(env_params)  # the closed form one program, not op by op
    exact = jax.jit(lambda: pgjax.exact.lqg_gradient(problem, gain, std, horizon=horizon))()
    # ∂/∂θ = [∇_K Jᵀ; ∂J/∂b = 0 (J is even in (x, u) at b = 0)], ∂/∂log σ = σ ∂J/∂σ
    expected = np.concatenate([np.ravel(exact.K), [0.0], std * np.asarray(exact.std)])
    mean = samples.mean(axis=0)
    standard_error = samples.std(axis=0, ddof=1) / np.sqrt(num_batches)
    # each batch mean of 256 unrolls is an independent sample: 4 standard errors each
    np.testing.assert_array_less(np.abs(mean - expected), 4 * standard_error + 1e-4)
    assert (standard_error[:2] < 0.1 * np.abs(expected[:2])).all()  # a test that can fail


def test_learns_a_near_optimal_linear_gain_on_the_lqg_world():
    env, env_params = pgjax.envs.make("LQG")  # the double integrator, γ = 0.99
    horizon = 50
    cfg = apg.APGConfig(
        network="linear",
        num_envs=16,
        max_episode_steps=horizon,
        total_timesteps=16 * horizon * 100,
        learning_rate=0.03,
        gamma=float(env_params.discount),
    )
    state, _ = jax.jit(apg.make_train(cfg, env, env_params))(jax.random.key(0))
    policy = networks.PolicyParams.of(state.params)
    theta, std = np.asarray(policy.theta), np.exp(np.asarray(policy.log_std))
    problem = env.problem(env_params)
    # near-optimal: the finite-horizon Riccati recursion's first gain, used at every step
    # and acting without noise (what the learned gain is measured against)
    A, B, Q, R = (np.asarray(x, np.float64) for x in (problem.A, problem.B, problem.Q, problem.R))
    gamma, P = cfg.gamma, np.zeros_like(Q)
    for _ in range(horizon):
        gain = -np.linalg.solve(R + gamma * B.T @ P @ B, gamma * B.T @ P @ A)
        P = Q + gain.T @ R @ gain + gamma * (A + B @ gain).T @ P @ (A + B @ gain)
    # the learned gain, the near-optimal one, and K = 0, σ = 1 (where it began): one program
    learned, best, start = map(
        float,
        jax.jit(
            lambda: [
                pgjax.exact.lqg_return(problem, K, s, horizon=horizon)
                for K, s in (
                    (theta[:-1].T, std),
                    (gain, np.zeros(1)),
                    (np.zeros((1, 2)), np.ones(1)),
                )
            ]
        )(),
    )
    assert start < 10 * best and learned > 1.05 * best, (start, learned, best)


def test_refuses_discrete_actions_and_envs_without_transition_gradients():
    env, params = pgjax.envs.make("CartPole-v1")
    with pytest.raises(ValueError, match="continuous action spaces only"):
        apg.make_train(CONFIG, env, params)
    env, params = pgjax.envs.make("Pendulum-v1")
    env._supports_transition_gradients = False  # as an env without differentiable steps
    with pytest.raises(ValueError, match="does not support transition gradients"):
        apg.make_train(CONFIG, env, params)
    apg.make_train(apg.APGConfig(**{**vars(CONFIG), "dynamics_gradient": False}), env, params)


@pytest.mark.parametrize(
    "overrides,message",
    [
        ({"truncation": 0}, "APGConfig.truncation must be None or a positive int"),
        ({"gamma": 1.5}, "APGConfig.gamma must be in"),
        ({"dynamics_gradient": "yes"}, "APGConfig.dynamics_gradient must be True or False"),
    ],
)
def test_bad_config_values_raise_naming_the_field(overrides, message):
    with pytest.raises(ValueError, match=message):
        apg.APGConfig(**overrides)


def test_a_budget_below_one_update_and_a_truncation_above_the_horizon_are_refused():
    env, params = pgjax.envs.make("Pendulum-v1")
    with pytest.raises(ValueError, match="APGConfig.total_timesteps must be at least one"):
        apg.make_train(apg.APGConfig(total_timesteps=99, num_envs=2), env, params)
    with pytest.raises(
        ValueError, match="APGConfig.truncation must be None or at most the horizon 4"
    ):
        apg.make_train(apg.APGConfig(**{**vars(CONFIG), "truncation": 5}), env, params)
