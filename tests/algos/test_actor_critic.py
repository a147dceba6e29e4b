"""The actor-critic variants: QAC, advantage and TD actor-critic, MC / TD(0) / k-step
critics, batch and online, under jit(vmap); the linear TD(0) critic against numpy."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax.algos import actor_critic, networks, rollout

Config = functools.partial(
    actor_critic.ActorCriticVariantConfig,
    total_timesteps=1600,
    num_envs=4,
    learning_rate=0.05,
    critic_learning_rate=0.1,
    network="linear",
    value_critic="linear",
)

# four trainers cover every actor weight, critic target, value critic and mode
VARIANTS = {
    "qac-td0-online": Config(actor_weight="q", num_steps=1),
    "advantage-kstep-batch": Config(
        actor_weight="advantage", critic_target="n_step", n=2, num_steps=4
    ),
    "td-td0-online": Config(actor_weight="td_error", num_steps=1),
    "td-mc-batch-mlp": Config(
        actor_weight="td_error",
        critic_target="mc",
        num_steps=2,
        value_critic="model",
        network="mlp",
        hidden=(4,),
    ),
}


def _bandit():
    return pgjax.envs.make(
        "OneStepMDP", context_probs=[1.0], mean_rewards=[[0.0, 1.0]], reward_noise_std=0.5
    )


@functools.cache
def _run(name):
    env, params = _bandit()
    trainer = actor_critic.make_train(VARIANTS[name], env, params)
    state, metrics = jax.jit(jax.vmap(trainer))(jax.random.split(jax.random.key(0), 2))
    return env, params, trainer, state, metrics


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_two_seeds_train_with_finite_metrics(name):
    config = VARIANTS[name]
    _, _, trainer, state, metrics = _run(name)
    expected = {
        "episode_return",
        "episode_length",
        "episodes",
        "actor_loss",
        "entropy",
        "loss",
        "grad_norm",
    }
    if config.uses_q:
        expected |= {"q_critic_loss", "q_critic_abs_error"}
    if config.uses_v:
        expected |= {"v_critic_loss", "v_critic_abs_error"}
    assert set(metrics) == expected
    for key, values in metrics.items():
        values = np.asarray(values)
        assert values.shape == (2, trainer.num_updates), key
        assert np.isfinite(values).all(), key  # one-step episodes end every update
    for weights in jax.tree.leaves(state.carry):
        assert np.isfinite(np.asarray(weights)).all()


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_learns_the_better_arm_of_a_bandit(name):
    env, params, _, state, metrics = _run(name)
    model = networks.for_env(env, params, VARIANTS[name])
    for seed in range(2):
        head, _ = model.apply(jax.tree.map(lambda x, s=seed: x[s], state.params), jnp.ones((1, 1)))
        p_better = float(jax.nn.softmax(head.logits)[0, 1])
        assert p_better > 0.9, (name, seed, p_better)
    # mean reward 0.5 under the uniform initial policy, → 1 on the better arm
    assert (np.asarray(metrics["episode_return"])[:, -10:].mean(axis=1) > 0.8).all()


def test_q_critic_learns_the_arm_means():
    *_, state, metrics = _run("qac-td0-online")
    w = np.asarray(state.carry["q"]).reshape(2, 2, 2)  # [seed, ψ = (s, 1), action]
    q = w.sum(axis=1)  # Q(s = 1, a) = ψᵀW[:, a] with ψ = [1, 1]
    np.testing.assert_allclose(q[:, 1], 1.0, atol=0.15)  # the arm it plays ever more often
    assert np.asarray(metrics["q_critic_abs_error"])[:, -10:].mean() < 0.6  # ≈ noise, 0.4


def test_linear_td0_q_critic_matches_a_numpy_loop():
    """SARSA's TD(0) on φ(s, a) = e_a ⊗ [s, 1] with a time-limit cut and a termination."""
    rng = np.random.default_rng(0)
    steps, envs, dim, num_actions, gamma, beta = 4, 2, 3, 2, 0.9, 0.1
    obs = rng.normal(size=(steps, envs, dim)).astype(np.float32)
    next_obs = np.concatenate([obs[1:], rng.normal(size=(1, envs, dim))]).astype(np.float32)
    terminated = np.zeros((steps, envs), bool)
    truncated = np.zeros((steps, envs), bool)
    terminated[1, 0] = True
    truncated[2, 1] = True
    next_obs[2, 1] = rng.normal(size=dim)  # the true final observation, not obs[3, 1]
    actions = rng.integers(0, num_actions, (steps, envs))
    sampled = rng.integers(0, num_actions, (steps, envs))
    rewards = rng.normal(size=(steps, envs)).astype(np.float32)
    w = rng.normal(size=(dim + 1) * num_actions).astype(np.float32)
    tr = rollout.Transition(
        jnp.asarray(obs),
        jnp.asarray(actions),
        jnp.asarray(rewards),
        jnp.asarray(terminated),
        jnp.asarray(truncated),
        jnp.zeros((steps, envs)),
        jnp.zeros((steps, envs)),
        jnp.zeros((steps, envs)),
        jnp.asarray(next_obs),
    )
    config = actor_critic.ActorCriticVariantConfig(
        actor_weight="q", gamma=gamma, critic_learning_rate=beta
    )
    step = jax.jit(actor_critic.linear_q_step, static_argnums=(0, 4))  # one compile, not
    new_w, q, targets = step(
        config,
        jnp.asarray(w),
        tr,
        jnp.asarray(sampled),  # op by op
        num_actions,
        jnp.ones((steps, envs), bool),
    )

    def phi(s, a):
        features = np.zeros((dim + 1, num_actions))
        features[:, a] = np.append(s, 1.0)
        return features.ravel()

    expected, deltas = w.astype(np.float64).copy(), []
    for t in range(steps):
        for n in range(envs):
            inside = t + 1 < steps and not (terminated[t, n] or truncated[t, n])
            next_action = actions[t + 1, n] if inside else sampled[t, n]
            bootstrap = 0.0 if terminated[t, n] else gamma * phi(next_obs[t, n], next_action) @ w
            delta = rewards[t, n] + bootstrap - phi(obs[t, n], actions[t, n]) @ w
            deltas.append(delta)
            expected += beta / (steps * envs) * delta * phi(obs[t, n], actions[t, n])
    np.testing.assert_allclose(np.asarray(targets - q).ravel(), deltas, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(new_w), expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "fields,message",
    [
        ({"critic_target": "mc", "num_steps": 1}, "critic_target must be 'td0' or 'n_step'"),
        ({"critic_target": "n_step", "n": 3, "num_steps": 1}, "n must be 1 online"),
        ({"actor_weight": "reinforce"}, "actor_weight must be one of"),
        ({"critic_target": "lambda"}, "critic_target must be one of"),
        ({"value_critic": "tabular"}, "value_critic must be one of"),
        ({"critic_learning_rate": 0.0}, "critic_learning_rate must be > 0"),
        ({"n": 0}, "n must be a positive int"),
    ],
)
def test_bad_config_combinations_raise(fields, message):
    with pytest.raises(ValueError, match=message):
        actor_critic.ActorCriticVariantConfig(**fields)


def test_q_critics_need_discrete_actions():
    env, params = pgjax.envs.make("Pendulum-v1")
    with pytest.raises(ValueError, match="discrete actions"):
        actor_critic.make_train(
            actor_critic.ActorCriticVariantConfig(actor_weight="q"), env, params
        )
