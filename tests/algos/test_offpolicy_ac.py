"""Off-policy actor-critic: jit(vmap) over seeds, a bandit, the target, true successors."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnax.environments.classic_control import cartpole

import pgjax
from pgjax.algos import networks, offpolicy_ac, rollout

NUM_SEEDS = 2
LOSSES = ("policy_loss", "value_loss", "entropy", "q_mean", "grad_norm", "critic_grad_norm")


def _bandit():  # one context; action 1 is better
    return pgjax.envs.make(
        "OneStepMDP", context_probs=[1.0], mean_rewards=[[0.0, 1.0]], reward_noise_std=0.5
    )


def _config(actor_update):
    return offpolicy_ac.OffPolicyACConfig(
        total_timesteps=1536,
        num_envs=4,
        num_steps=4,
        buffer_size=512,
        learning_starts=64,
        gradient_steps=1,
        minibatch_size=32,
        learning_rate=3e-3,
        critic_learning_rate=1e-2,
        tau=0.05,
        actor_update=actor_update,
        hidden=(16,),
    )


@functools.cache
def _bandit_run(actor_update):
    env, params = _bandit()
    config = _config(actor_update)
    trainer = offpolicy_ac.make_train(config, env, params)
    keys = jax.random.split(jax.random.key(0), NUM_SEEDS)
    state, metrics = jax.jit(jax.vmap(trainer))(keys)
    return config, state, jax.tree.map(np.asarray, metrics)


@pytest.mark.parametrize("actor_update", ["expected", "importance"])
def test_two_seeds_train_under_jit_vmap_with_finite_metrics(actor_update):
    config, _, metrics = _bandit_run(actor_update)
    warm = metrics["buffer_size"] < config.learning_starts
    assert warm[:, 0].all() and not warm[:, -1].any()
    for key, values in metrics.items():
        assert values.shape == (NUM_SEEDS, config.num_updates), key
        if key in LOSSES:  # NaN exactly while the buffer warms up, finite after
            assert np.isnan(values[warm]).all() and np.isfinite(values[~warm]).all(), key
        else:
            assert np.isfinite(values).all(), key
    assert (metrics["episodes"] == config.batch_size).all()  # every bandit step ends one
    assert set(LOSSES) < set(metrics)


@pytest.mark.parametrize("actor_update", ["expected", "importance"])
def test_learns_the_better_arm_of_a_bandit(actor_update):
    config, state, metrics = _bandit_run(actor_update)
    actor = networks.PolicyNet(2, True, "mlp", config.hidden, config.activation)
    critic = networks.QNetwork(2, config.hidden, config.activation)
    obs = jnp.ones((1, 1))  # the one context's observation
    for seed in range(NUM_SEEDS):
        pick = functools.partial(lambda s, x: x[s], seed)
        p_better = float(
            jax.nn.softmax(actor.apply(jax.tree.map(pick, state.actor_params), obs).logits)[0, 1]
        )
        assert p_better > 0.9, (actor_update, seed, p_better)
        # one-step episodes: Q(s, a) is the mean reward of a, 0 and 1 (the worse arm is
        # rarely taken once the policy prefers the better one, so its Q is only ranked)
        q = np.asarray(critic.apply(jax.tree.map(pick, state.critic_params), obs))[0]
        assert abs(q[1] - 1.0) < 0.2 and q[1] - q[0] > 0.5, (actor_update, seed, q)
    returns = metrics["episode_return"]
    # mean reward rises from ≈ 0.5 (uniform) towards 1; SE of a 4-update mean ≈ 0.06
    assert (returns[:, -4:].mean(axis=1) > returns[:, :4].mean(axis=1) + 0.3).all()


def test_expected_sarsa_targets_match_a_numpy_reference():
    reward = np.array([1.0, -0.5, 0.0, 2.0], np.float32)
    terminated = np.array([0.0, 1.0, 0.0, 0.0], np.float32)
    next_logits = np.array(
        [[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [5.0, -1.0, 0.5], [-2.0, 0.0, 2.0]], np.float32
    )
    next_q = np.array(
        [[1.0, 2.0, 3.0], [10.0, 10.0, 10.0], [0.5, -4.0, 1.0], [3.0, 0.0, -1.0]], np.float32
    )
    gamma = 0.9
    probs = np.exp(next_logits) / np.exp(next_logits).sum(-1, keepdims=True)
    expected = reward + gamma * (1 - terminated) * (probs * next_q).sum(-1)
    np.testing.assert_allclose(expected[[0, 1]], [1.0 + 0.9 * 2.0, -0.5], rtol=1e-6)
    targets = jax.jit(offpolicy_ac.expected_sarsa_targets)(
        reward, terminated, next_logits, next_q, gamma
    )
    np.testing.assert_allclose(targets, expected, rtol=1e-6)


def test_buffer_transitions_hold_the_true_successor_at_time_limits():
    env, params = pgjax.envs.make("CartPole-v1", max_steps_in_episode=3)
    num_envs, num_steps = 2, 8
    config = offpolicy_ac.OffPolicyACConfig(num_envs=num_envs, num_steps=num_steps, hidden=(4,))
    trainer = offpolicy_ac.make_train(config, env, params)
    state = jax.jit(trainer.init)(jax.random.key(3))  # one program, not op by op
    actor = networks.PolicyNet(2, True, "mlp", config.hidden, config.activation)
    collect = jax.jit(rollout.make_replay_rollout(env, params, actor, num_steps))
    _, flat, _ = collect(state.actor_params, state.env, jax.random.key(4))
    tr = jax.tree.map(lambda x: np.asarray(x).reshape((num_steps, num_envs) + x.shape[1:]), flat)
    # episodes of 3 steps that never terminate this early: steps 2 and 5 are time limits
    assert not tr.terminated.any()
    cut = np.zeros((num_steps,), bool)
    cut[[2, 5]] = True
    np.testing.assert_array_equal(tr.next_obs[:-1][~cut[:-1]], tr.obs[1:][~cut[:-1]])
    step_env = jax.jit(env.step_env)  # the four steps below one program, not op by op
    for t in (2, 5):
        for n in range(num_envs):
            x, x_dot, theta, theta_dot = (jnp.asarray(v) for v in tr.obs[t, n])
            env_state = cartpole.EnvState(
                time=2, x=x, x_dot=x_dot, theta=theta, theta_dot=theta_dot
            )
            true_next, *_ = step_env(jax.random.key(0), env_state, tr.action[t, n], params)
            np.testing.assert_allclose(tr.next_obs[t, n], true_next, rtol=1e-5)
            assert not np.allclose(tr.next_obs[t, n], tr.obs[t + 1, n])  # not the reset state


def test_continuous_actions_are_refused():
    env, params = pgjax.envs.make("Pendulum-v1")
    with pytest.raises(ValueError, match="discrete action spaces only"):
        offpolicy_ac.make_train(offpolicy_ac.OffPolicyACConfig(), env, params)


@pytest.mark.parametrize(
    "overrides,message",
    [
        ({"tau": 1.5}, "OffPolicyACConfig.tau must be in"),
        ({"actor_update": "sampled"}, "OffPolicyACConfig.actor_update must be one of"),
        ({"learning_starts": 10**6}, "OffPolicyACConfig.learning_starts must be an int in"),
        (
            {"buffer_size": 8, "learning_starts": 0},
            "OffPolicyACConfig.buffer_size must be at least one rollout",
        ),
        ({"gradient_steps": 0}, "OffPolicyACConfig.gradient_steps must be a positive int"),
    ],
)
def test_bad_config_values_raise_naming_the_field(overrides, message):
    with pytest.raises(ValueError, match=message):
        offpolicy_ac.OffPolicyACConfig(**overrides)
