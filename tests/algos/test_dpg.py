"""DDPG: the Trainer contract, the critic's target and the actor's gradient against plain
numpy (the networks evaluated from their weights, in float64), the evaluable policy."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax.algos import dpg, networks, rollout

NUM_SEEDS = 2
# 2 updates of 2 envs × 4 steps: the 1st warms up (buffer < 16), the 2nd takes steps
CONFIG = dpg.DPGConfig(
    total_timesteps=16,
    num_envs=2,
    num_steps=4,
    buffer_size=64,
    learning_starts=16,
    minibatch_size=8,
    gradient_steps=2,
    hidden=(8,),
)
GAMMA = 0.9
# the metrics of the gradient steps: NaN while the buffer warms up
LOSSES = ("q_policy", "value_loss", "q_mean", "grad_norm", "critic_grad_norm")


@functools.cache
def _pendulum():
    return pgjax.envs.make("Pendulum-v1")


@functools.cache
def _seeds_run():
    """Two seeds trained as ``pgjax train`` trains them (pgjax.runs.checkpoint): the
    initial states from one program, then chunks of ``trainer.run`` under jit(vmap), here
    of one update each (one program to compile): ``(trainer, start, (state, metrics))``."""
    trainer = dpg.make_train(CONFIG, *_pendulum())
    start = jax.jit(jax.vmap(trainer.init))(jax.random.split(jax.random.key(0), NUM_SEEDS))
    chunk = jax.jit(jax.vmap(lambda state: trainer.run(state, 1)))
    first, first_metrics = chunk(start)
    state, last_metrics = chunk(first)
    return (
        trainer,
        start,
        (state, jax.tree.map(lambda a, b: np.concatenate([a, b], 1), first_metrics, last_metrics)),
    )


def test_two_seeds_train_under_jit_vmap_with_nan_losses_while_warming_up():
    trainer, start, (state, metrics) = _seeds_run()
    assert trainer.num_updates == 2 and trainer.steps_per_update == 8
    warm = metrics["buffer_size"] < CONFIG.learning_starts
    np.testing.assert_array_equal(warm, np.arange(2)[None].repeat(NUM_SEEDS, 0) < 1)
    for name, values in metrics.items():
        assert values.shape == (NUM_SEEDS, 2), name
        if name in LOSSES:
            assert np.isnan(values[warm]).all() and np.isfinite(values[~warm]).all(), name
        elif name not in ("episode_return", "episode_length"):  # no 200-step episode ends
            assert np.isfinite(values).all(), name
    assert (metrics["episodes"] == 0).all()
    assert set(LOSSES) < set(metrics)
    # two Polyak steps θ̄ ← τθ + (1 − τ)θ̄ from θ̄ = θ₀: θ̄ − θ₀ = τ(θ₂ − θ₀) + (1 − τ)τ(θ₁ − θ₀),
    # and Adam's first step moves each parameter by less than its learning rate α, so
    # ‖θ̄ − θ₀‖ ≤ τ(‖θ₂ − θ₀‖ + α√P) leaf by leaf; and the targets did move
    for trained, target, initial, rate in (
        (
            state.critic_params,
            state.targets.critic,
            start.critic_params,
            CONFIG.critic_learning_rate,
        ),
        (state.actor_params, state.targets.actor, start.actor_params, CONFIG.learning_rate),
    ):
        for a, b, c in zip(*map(jax.tree.leaves, (trained, target, initial)), strict=True):
            a, b, c = (np.asarray(x, np.float64) for x in (a, b, c))
            followed, moved = np.linalg.norm(b - c), np.linalg.norm(a - c)
            bound = CONFIG.tau * (moved + rate * np.sqrt(a.size))
            assert 0 < followed <= bound * (1 + 1e-4), (followed, bound)


def test_the_saved_policy_acts_greedily_with_the_actor_inside_the_action_box():
    trainer, _, (state, _) = _seeds_run()
    params = jax.tree.map(lambda x: x[0], trainer.policy.params_of(state))
    obs = jnp.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 8.0], [0.0, 1.0, -1e4]])  # one far outside
    head = trainer.policy.head(params, obs)
    actor = dpg.actor_for_env(*_pendulum(), CONFIG)
    np.testing.assert_array_equal(networks.greedy(head), actor.apply(params, obs).mean)
    assert (np.abs(networks.greedy(head)) <= 2.0).all()  # Pendulum's torque limit
    np.testing.assert_allclose(np.exp(head.log_std), CONFIG.exploration_noise * 2.0, rtol=1e-6)


def _dense_layers(view):
    """A numpy MLP's layers, (kernel, bias) in float64: the hidden layers in order, then
    out, of a :class:`~pgjax.algos.networks.PolicyParams` or ``ValueParams`` view."""
    return [
        (np.asarray(layer.kernel, np.float64), np.asarray(layer.bias, np.float64))
        for layer in (*view.hidden, view.out)
    ]


def _numpy_mlp(layers, x):
    for kernel, bias in layers[:-1]:
        x = np.maximum(x @ kernel + bias, 0.0)  # relu, the config's activation
    kernel, bias = layers[-1]
    return x @ kernel + bias


def _numpy_actor(layers, obs):
    return 2.0 * np.tanh(_numpy_mlp(layers, obs))  # Pendulum's Box is [-2, 2]


def _numpy_critic(layers, obs, action):
    return _numpy_mlp(layers, np.concatenate([obs, action], -1))[..., 0]


@functools.cache
def _networks_and_batch():
    cfg = CONFIG
    actor = dpg.actor_for_env(*_pendulum(), cfg)
    critic = networks.ActionValueNet(cfg.hidden, cfg.activation)
    rng = np.random.default_rng(0)
    size = 6
    obs, next_obs = (rng.normal(size=(size, 3)).astype(np.float32) for _ in range(2))
    batch = rollout.ReplayTransition(
        obs,
        rng.uniform(-2, 2, (size, 1)).astype(np.float32),
        rng.normal(size=size).astype(np.float32),
        np.array([0, 1, 0, 0, 1, 0], np.float32),
        next_obs,
        np.zeros(size, np.float32),
    )
    keys = jax.random.split(jax.random.key(1), 4)
    init_actor = jax.jit(actor.init)  # one program per network, not op by op
    init_critic = jax.jit(critic.init)
    params = [
        init_critic(key, obs, batch.action) if net is critic else init_actor(key, obs)
        for net, key in zip([actor, critic, actor, critic], keys, strict=True)
    ]
    return actor, critic, batch, params


def test_the_critic_target_uses_the_target_networks_at_the_true_successor():
    actor, critic, batch, (actor_params, critic_params, target_actor, target_critic) = (
        _networks_and_batch()
    )
    critic_loss, _ = dpg.make_losses(actor, critic, GAMMA)
    loss, (q_mean, targets) = jax.jit(critic_loss)(
        critic_params, dpg.Targets(target_actor, target_critic), actor_params, batch
    )
    b = jax.tree.map(lambda x: np.asarray(x, np.float64), batch)
    next_action = _numpy_actor(_dense_layers(networks.PolicyParams.of(target_actor)), b.next_obs)
    next_q = _numpy_critic(
        _dense_layers(networks.ValueParams.of(target_critic)), b.next_obs, next_action
    )
    expected = b.reward + GAMMA * (1.0 - b.terminated) * next_q
    np.testing.assert_allclose(targets, expected, rtol=1e-5, atol=1e-6)
    terminal = b.terminated == 1
    np.testing.assert_allclose(np.asarray(targets)[terminal], b.reward[terminal], rtol=1e-6)
    q = _numpy_critic(_dense_layers(networks.ValueParams.of(critic_params)), b.obs, b.action)
    np.testing.assert_allclose(q_mean, q.mean(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(loss, 0.5 * np.mean((q - expected) ** 2), rtol=1e-5)


def test_the_actor_gradient_is_minus_the_deterministic_policy_gradient():
    actor, critic, batch, (actor_params, critic_params, _, _) = _networks_and_batch()
    # the actor starts near 0 (its output gain is 0.01): spread it so tanh bends
    actor_params = jax.tree.map(lambda x: 30.0 * x, actor_params)
    _, actor_loss = dpg.make_losses(actor, critic, GAMMA)
    grads = jax.jit(jax.grad(lambda p: actor_loss(p, critic_params, batch)[0]))(actor_params)
    # ∇θ mean_s Q(s, μθ(s)) = mean_s ∇θμθ(s) ∇ₐQ(s, a)|ₐ₌μθ(s) (the chain rule), by central
    # differences of the numpy networks in float64 (truncation error O(h²) ≈ 1e-10)
    leaves, tree = jax.tree.flatten(actor_params)
    sizes = np.cumsum([leaf.size for leaf in leaves])[:-1]
    flat = np.concatenate([np.ravel(np.asarray(leaf, np.float64)) for leaf in leaves])
    critic_layers = _dense_layers(networks.ValueParams.of(critic_params))
    obs = np.asarray(batch.obs, np.float64)

    def mean_q(theta):  # float64 throughout: the parameters unflattened by numpy
        params = jax.tree.unflatten(
            tree,
            [
                part.reshape(leaf.shape)
                for part, leaf in zip(np.split(theta, sizes), leaves, strict=True)
            ],
        )
        return _numpy_critic(
            critic_layers, obs, _numpy_actor(_dense_layers(networks.PolicyParams.of(params)), obs)
        ).mean()

    h = 1e-5
    dpg_gradient = np.array(
        [(mean_q(flat + h * e) - mean_q(flat - h * e)) / (2 * h) for e in np.eye(flat.size)]
    )
    got = np.concatenate([np.ravel(leaf) for leaf in jax.tree.leaves(grads)])
    assert np.linalg.norm(dpg_gradient) > 1e-2
    np.testing.assert_allclose(
        -got, dpg_gradient, rtol=1e-4, atol=1e-5 * np.abs(dpg_gradient).max()
    )


def test_the_linear_actor_is_linear_and_unsquashed():
    cfg = dpg.DPGConfig(network="linear")
    actor = dpg.actor_for_env(*_pendulum(), cfg)
    params = actor.init(jax.random.key(0), jnp.zeros((1, 3)))
    assert jax.tree.map(jnp.shape, params) == {"params": {"theta": (4, 1)}}
    theta = jax.random.normal(jax.random.key(1), (4, 1))
    params = {"params": {"theta": theta}}
    obs = jnp.array([[1.0, 2.0, 30.0]])
    np.testing.assert_allclose(
        actor.apply(params, obs).mean, np.concatenate([obs, [[1.0]]], 1) @ theta, rtol=1e-6
    )


def test_refuses_discrete_actions():
    env, params = pgjax.envs.make("CartPole-v1")
    with pytest.raises(ValueError, match="continuous"):
        dpg.make_train(CONFIG, env, params)


@pytest.mark.parametrize(
    "overrides,message",
    [
        ({"tau": 1.5}, "DPGConfig.tau must be in"),
        ({"exploration_noise": -0.1}, "DPGConfig.exploration_noise must be ≥ 0"),
        ({"learning_starts": 10**6}, "DPGConfig.learning_starts must be an int in"),
        (
            {"buffer_size": 2, "learning_starts": 0, "num_envs": 4},
            "DPGConfig.buffer_size must be at least one rollout",
        ),
    ],
)
def test_bad_config_values_raise_naming_the_field(overrides, message):
    with pytest.raises(ValueError, match=message):
        dpg.DPGConfig(**overrides)
