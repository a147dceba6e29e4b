"""TRPO: seeds under jit(vmap), learning on a bandit, the KL bound of every accepted step."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax.algos import networks, rollout, trpo

BANDIT = {"context_probs": [1.0], "mean_rewards": [[0.0, 1.0]], "reward_noise_std": 0.5}
TINY = trpo.TRPOConfig(
    total_timesteps=4 * 32 * 30,
    num_envs=4,
    num_steps=32,
    max_kl=0.05,
    hidden=(16,),
    value_minibatches=2,
    value_epochs=2,
)


@functools.cache
def _bandit_run():
    env, params = pgjax.envs.make("OneStepMDP", **BANDIT)
    trainer = trpo.make_train(TINY, env, params)
    state, metrics = jax.jit(jax.vmap(trainer))(jax.random.split(jax.random.key(0), 2))
    return env, params, state, metrics


def test_two_seeds_train_under_jit_vmap_with_finite_metrics():
    _, _, _, metrics = _bandit_run()
    for key in (
        "episode_return",
        "kl",
        "step_fraction",
        "backtracks",
        "surrogate_improvement",
        "value_loss",
        "entropy",
        "grad_norm",
    ):
        values = np.asarray(metrics[key])
        assert values.shape == (2, TINY.num_updates), key
        assert np.isfinite(values).all(), key
    assert (np.asarray(metrics["step_fraction"]) > 0).mean() > 0.5  # steps are taken


def test_learns_the_better_arm_of_a_bandit():
    env, params, state, metrics = _bandit_run()
    model = networks.for_env(env, params, TINY)
    for seed in range(2):
        head, _ = model.apply(jax.tree.map(lambda x, s=seed: x[s], state.params), jnp.ones((1, 1)))
        assert float(jax.nn.softmax(head.logits)[0, 1]) > 0.9, seed
    returns = np.asarray(metrics["episode_return"])
    assert (returns[:, -4:].mean(axis=1) > returns[:, :4].mean(axis=1) + 0.2).all()


def _numpy_kl(old_head, new_head):
    """Mean KL(old ‖ new) in float64, from probabilities / moments (not trpo.kl_divergence)."""
    if isinstance(old_head, networks.Categorical):
        p = np.asarray(jax.nn.softmax(old_head.logits), np.float64)
        q = np.asarray(jax.nn.softmax(new_head.logits), np.float64)
        return float(np.mean(np.sum(p * np.log(p / q), axis=-1)))
    m0, m1 = (np.asarray(h.mean, np.float64) for h in (old_head, new_head))
    v0, v1 = (np.exp(2 * np.asarray(h.log_std, np.float64)) for h in (old_head, new_head))
    return float(np.mean(np.sum(0.5 * (np.log(v1 / v0) + (v0 + (m0 - m1) ** 2) / v1 - 1), -1)))


@functools.cache
def _replayed_update(env_name):
    """A small TRPO and a jitted ``state -> (state, metrics, old head, new head)`` whose
    heads are the policy before and after the update on the update's own batch."""
    env, env_params = pgjax.envs.make(env_name)
    config = trpo.TRPOConfig(
        total_timesteps=4 * 32 * 5,
        num_envs=4,
        num_steps=32,
        max_kl=0.02,
        hidden=(8,),
        damping=0.01,
        value_epochs=1,
        value_minibatches=1,
    )
    trainer = trpo.make_train(config, env, env_params)
    model = networks.for_env(env, env_params, config)
    run_rollout = rollout.make_rollout(env, env_params, model.apply, config.num_steps)

    @jax.jit
    def update_and_heads(state):
        # the batch replayed: the same params, envs and rollout key as inside the update
        _, rollout_key, _ = jax.random.split(state.key, 3)
        _, tr, _ = run_rollout(state.params, state.env, rollout_key)
        new_state, metrics = trainer.update(state)
        return (
            new_state,
            metrics,
            model.apply(state.params, tr.obs)[0],
            model.apply(new_state.params, tr.obs)[0],
        )

    return config, trainer, update_and_heads


def test_every_accepted_step_of_the_bandit_runs_satisfies_the_kl_bound():
    _, _, _, metrics = _bandit_run()
    kl, accepted = np.asarray(metrics["kl"]), np.asarray(metrics["step_fraction"]) > 0
    assert (kl <= TINY.max_kl).all()
    assert (kl[accepted] > 0).all() and (kl[~accepted] == 0).all()


def test_every_accepted_step_satisfies_the_kl_bound_recomputed_from_the_params():
    config, trainer, update_and_heads = _replayed_update("Pendulum-v1")
    state = jax.jit(trainer.init)(jax.random.key(1))  # as `pgjax train` makes it: one program
    accepted = 0
    for _ in range(trainer.num_updates):
        state, metrics, old_head, new_head = update_and_heads(state)
        kl = _numpy_kl(old_head, new_head)
        assert float(metrics["kl"]) <= config.max_kl
        assert kl <= config.max_kl * (1 + 1e-4), kl
        np.testing.assert_allclose(kl, float(metrics["kl"]), rtol=1e-3, atol=1e-7)
        if float(metrics["step_fraction"]) > 0:
            accepted += 1
            assert kl > 0
            assert float(metrics["surrogate_improvement"]) > 0
    assert accepted >= trainer.num_updates // 2


@pytest.mark.parametrize(
    "head_class,make",
    [
        (networks.Categorical, lambda k: networks.Categorical(jax.random.normal(k, (3,)))),
        (
            networks.DiagonalGaussian,
            lambda k: networks.DiagonalGaussian(*jax.random.normal(k, (2, 2)) * 0.5),
        ),
    ],
)
def test_closed_form_kl_matches_a_monte_carlo_estimate(head_class, make):
    @jax.jit  # the heads, the estimate and both closed forms one program, not op by op
    def kls():
        p, q = make(jax.random.key(2)), make(jax.random.key(3))
        many_p, many_q = (
            jax.tree.map(lambda x: jnp.broadcast_to(x, (200_000,) + x.shape), h) for h in (p, q)
        )
        samples = networks.sample(jax.random.key(4), many_p)
        estimate = jnp.mean(networks.log_prob(many_p, samples) - networks.log_prob(many_q, samples))
        return trpo.kl_divergence(p, q), estimate, trpo.kl_divergence(p, p)

    exact, estimate, kl_to_itself = kls()
    assert float(exact) > 0.01
    np.testing.assert_allclose(float(exact), float(estimate), rtol=0.05)
    np.testing.assert_allclose(float(kl_to_itself), 0.0, atol=1e-6)


@pytest.mark.parametrize("network", ["mlp", "linear"])
def test_policy_and_critic_parameters_are_split_cleanly(network):
    env, env_params = pgjax.envs.make("Pendulum-v1")
    config = trpo.TRPOConfig(
        total_timesteps=256, num_envs=2, num_steps=128, hidden=(8,), network=network
    )
    model = networks.for_env(env, env_params, config)
    obs = jax.random.normal(jax.random.key(5), (6, 3))
    params = jax.jit(model.init)(jax.random.key(6), obs)  # one program, not op by op
    actor, critic = networks.ActorCriticParams.of(params)
    assert actor and critic
    assert networks.ActorCriticParams(actor, critic).merged() == params

    def value_of(a, c):
        return jnp.sum(model.apply(networks.ActorCriticParams(a, c).merged(), obs)[1])

    def mean_of(a, c):
        return jnp.sum(model.apply(networks.ActorCriticParams(a, c).merged(), obs)[0].mean)

    @jax.jit  # the four gradients one program, not op by op
    def gradients(a, c):
        return (
            jax.grad(value_of)(a, c),
            jax.grad(mean_of, argnums=1)(a, c),
            jax.grad(value_of, argnums=1)(a, c),
            jax.grad(mean_of)(a, c),
        )

    value_by_actor, mean_by_critic, value_by_critic, mean_by_actor = gradients(actor, critic)
    # V depends on the critic's entries only, π on the actor's only
    assert _abs_sum(value_by_actor) == 0
    assert _abs_sum(mean_by_critic) == 0
    assert _abs_sum(value_by_critic) > 0
    assert _abs_sum(mean_by_actor) > 0


def _abs_sum(tree):
    """Σ|x| over a pytree's leaves (in numpy: no program to compile per leaf shape)."""
    return float(sum(np.sum(np.abs(np.asarray(x, np.float64))) for x in jax.tree.leaves(tree)))


def test_critic_optimizer_leaves_the_actor_alone_and_trpo_moves_it():
    config, trainer, update_and_heads = _replayed_update("Pendulum-v1")
    state = jax.jit(trainer.init)(jax.random.key(7))  # one program, not op by op
    tx = trpo.critic_optimizer(config, trainer.num_updates)

    @jax.jit  # one program, not op by op
    def updates_of(params):
        return tx.update(jax.tree.map(jnp.ones_like, params), tx.init(params), params)[0]

    updates = updates_of(state.params)
    actor_updates, critic_updates = networks.ActorCriticParams.of(updates)
    assert _abs_sum(actor_updates) == 0 and _abs_sum(critic_updates) > 0

    new_state, metrics, _, _ = update_and_heads(state)
    (actor, critic), (new_actor, new_critic) = map(
        networks.ActorCriticParams.of, (state.params, new_state.params)
    )
    assert float(metrics["step_fraction"]) > 0
    assert _abs_sum(jax.tree.map(np.subtract, new_actor, actor)) > 0
    assert _abs_sum(jax.tree.map(np.subtract, new_critic, critic)) > 0


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("max_kl", 0.0, "TRPOConfig.max_kl must be > 0"),
        ("backtrack_ratio", 1.0, "backtrack_ratio must be in"),
        ("value_minibatches", 3, "a divisor of"),
        ("cg_iters", 0, "cg_iters must be a positive int"),
    ],
)
def test_bad_config_values_raise_naming_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        trpo.TRPOConfig(**{field: value})


def test_trpo_has_no_shared_torso_to_set():
    with pytest.raises(TypeError, match="shared_torso"):
        trpo.TRPOConfig(shared_torso=True)
