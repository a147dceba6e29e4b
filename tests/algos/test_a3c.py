"""Simulated A3C: seeds under jit(vmap), a bandit, the ring buffer of stale parameters."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import pgjax
from pgjax.algos import a2c, a3c, networks, rollout

BANDIT = {"context_probs": [1.0], "mean_rewards": [[0.0, 1.0]], "reward_noise_std": 0.5}
TINY = a3c.A3CConfig(
    total_timesteps=4 * 8 * 64,
    num_workers=3,
    num_envs=4,
    num_steps=8,
    staleness=2,
    learning_rate=3e-2,
    anneal_lr=False,
    hidden=(16,),
)


@functools.cache
def _bandit_run():
    env, params = pgjax.envs.make("OneStepMDP", **BANDIT)
    trainer_ = a3c.make_train(TINY, env, params)
    state, metrics = jax.jit(jax.vmap(trainer_))(jax.random.split(jax.random.key(0), 2))
    return env, params, state, metrics


def test_two_seeds_train_under_jit_vmap_with_finite_metrics():
    _, _, _, metrics = _bandit_run()
    for key, values in metrics.items():
        values = np.asarray(values)
        assert values.shape == (2, TINY.num_updates), key
        assert np.isfinite(values).all(), key
    u = np.arange(TINY.num_updates)
    np.testing.assert_array_equal(metrics["worker"], np.broadcast_to(u % 3, (2, u.size)))
    np.testing.assert_array_equal(
        metrics["staleness"], np.broadcast_to(np.minimum(u, 2), (2, u.size))
    )


def test_learns_the_better_arm_of_a_bandit():
    env, params, state, metrics = _bandit_run()
    model = networks.for_env(env, params, TINY)
    for seed in range(2):
        head, _ = model.apply(jax.tree.map(lambda x, s=seed: x[s], state.params), jnp.ones((1, 1)))
        assert float(jax.nn.softmax(head.logits)[0, 1]) > 0.9, seed
    returns = np.asarray(metrics["episode_return"])
    assert (returns[:, -4:].mean(axis=1) > returns[:, :4].mean(axis=1) + 0.2).all()


def test_ring_buffer_hands_out_the_version_of_exactly_k_updates_ago():
    for staleness in (0, 1, 4):
        history = jnp.zeros((staleness + 1,))  # every slot holds version 0 at first
        for version in range(12):
            history = a3c.push_version(history, jnp.asarray(float(version)), version)
            stale = a3c.stale_version(history, version, staleness)
            assert float(stale) == max(version - staleness, 0), (staleness, version)


def _cartpole_config(staleness):
    return a3c.A3CConfig(
        total_timesteps=2 * 4 * 7,
        num_workers=2,
        num_envs=2,
        num_steps=4,
        staleness=staleness,
        hidden=(8,),
        learning_rate=1e-2,
    )


@pytest.mark.parametrize("staleness", [0, 3])
def test_gradient_of_stale_parameters_is_applied_to_the_current_ones(staleness):
    config = _cartpole_config(staleness)
    env, env_params = pgjax.envs.make("CartPole-v1")
    trainer_ = a3c.make_train(config, env, env_params)
    model = networks.for_env(env, env_params, config)
    tx = optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm),
        optax.adam(optax.linear_schedule(config.learning_rate, 0.0, config.num_updates), eps=1e-5),
    )
    run_rollout = rollout.make_rollout(env, env_params, model.apply, config.num_steps)

    @jax.jit
    def expected(state, acting_params, opt_state):
        """A2C's step: the gradient at `acting_params` on the worker's own rollout."""
        worker = state.carry.update % config.num_workers
        _, rollout_key = jax.random.split(state.key)
        worker_env = jax.tree.map(lambda x: x[worker], state.env)
        _, tr, _ = run_rollout(acting_params, worker_env, rollout_key)
        grads = jax.grad(
            lambda p: a2c.loss(model, config, p, tr, a2c.advantages_of(config, tr))[0]
        )(acting_params)
        updates, opt_state = tx.update(grads, opt_state, state.params)
        return jax.tree.map(jnp.add, state.params, updates), opt_state

    update = jax.jit(trainer_.update)
    state = jax.jit(trainer_.init)(jax.random.key(3))  # as `pgjax train` makes it: one program
    opt_state = tx.init(state.params)
    versions = [state.params]
    for u in range(trainer_.num_updates):
        acting = versions[max(u - staleness, 0)]
        want, opt_state = expected(state, acting, opt_state)
        new_state, metrics = update(state)
        assert int(metrics["staleness"]) == min(u, staleness)
        jax.tree.map(
            lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
            new_state.params,
            want,
        )
        # only the worker that took its turn stepped its environments
        worker = u % config.num_workers
        other = jax.tree.map(lambda x, w=worker: x[1 - w], (state.env.obs, new_state.env.obs))
        np.testing.assert_array_equal(*other)
        assert not np.array_equal(state.env.obs[worker], new_state.env.obs[worker])
        state = new_state
        versions.append(state.params)
    if staleness:  # the versions differ, so the check above tells stale from current
        assert not np.allclose(
            jax.tree.leaves(versions[-1])[0], jax.tree.leaves(versions[-1 - staleness])[0]
        )


def test_one_worker_without_staleness_is_a2c():
    env, env_params = pgjax.envs.make("CartPole-v1")
    config = _cartpole_config(0)
    a3c_config = dataclasses.replace(config, num_workers=1)
    a2c_config = a2c.A2CConfig(
        **{f.name: getattr(config, f.name) for f in dataclasses.fields(a2c.A2CConfig)}
    )
    a3c_trainer = a3c.make_train(a3c_config, env, env_params)
    a2c_trainer = a2c.make_train(a2c_config, env, env_params)
    state = jax.jit(a3c_trainer.init)(jax.random.key(4))  # one program, not op by op
    a2c_state = state._replace(env=jax.tree.map(lambda x: x[0], state.env), carry=())
    new_state, metrics = jax.jit(a3c_trainer.update)(state)
    a2c_new_state, a2c_metrics = jax.jit(a2c_trainer.update)(a2c_state)
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7),
        new_state.params,
        a2c_new_state.params,
    )
    for key in ("loss", "policy_loss", "value_loss", "entropy", "grad_norm"):
        np.testing.assert_allclose(metrics[key], a2c_metrics[key], rtol=1e-6, err_msg=key)


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("staleness", -1, "A3CConfig.staleness must be an int ≥ 0"),
        ("num_workers", 0, "A3CConfig.num_workers must be a positive int"),
        ("advantage", "td", "A3CConfig.advantage must be one of"),
    ],
)
def test_bad_config_values_raise_naming_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        a3c.A3CConfig(**{field: value})
