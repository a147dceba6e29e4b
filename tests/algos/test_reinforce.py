"""REINFORCE / vanilla PG: jit(vmap) over seeds, a bandit, the least-squares fit, masking."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax.algos import networks, reinforce, rollout

BASELINES = ("learned", "least_squares")


def _bandit():
    return pgjax.envs.make(
        "OneStepMDP", context_probs=[1.0], mean_rewards=[[0.0, 1.0]], reward_noise_std=0.5
    )


@functools.cache
def _bandit_run(baseline):
    env, params = _bandit()
    # the time limit is 2 steps: every episode ends at step 0, step 1 is simulated and masked
    config = reinforce.ReinforceConfig(
        total_timesteps=16 * 2 * 150,
        num_envs=16,
        learning_rate=3e-2,
        baseline=baseline,
        hidden=(16,),
    )
    trainer = reinforce.make_train(config, env, params)
    state, metrics = jax.jit(jax.vmap(trainer))(jax.random.split(jax.random.key(0), 2))
    return env, params, config, trainer, state, metrics


@pytest.mark.parametrize("baseline", BASELINES)
def test_two_seeds_train_under_jit_vmap_with_finite_metrics(baseline):
    _, _, config, trainer, _, metrics = _bandit_run(baseline)
    assert trainer.num_updates == 150 and trainer.steps_per_update == 32
    for key, values in metrics.items():
        values = np.asarray(values)
        assert values.shape == (2, trainer.num_updates), key
        assert np.isfinite(values).all(), key
    # one kept episode per env, one valid step each: the second simulated step is masked
    np.testing.assert_array_equal(metrics["episodes"], config.num_envs)
    np.testing.assert_array_equal(metrics["transitions"], config.num_envs)


@pytest.mark.parametrize("baseline", BASELINES)
def test_learns_the_better_arm_of_a_bandit(baseline):
    env, params, config, _, state, metrics = _bandit_run(baseline)
    model = networks.for_env(env, params, config)
    for seed in range(2):
        seed_params = jax.tree.map(lambda x, s=seed: x[s], state.params)
        head, _ = model.apply(seed_params, jnp.ones((1, 1)))
        assert float(jax.nn.softmax(head.logits)[0, 1]) > 0.9, (baseline, seed)
    returns = np.asarray(metrics["episode_return"])
    # uniform play earns 0.5, π(better) > 0.9 at least 0.9; SE of a 10-update mean ≈ 0.04
    assert (returns[:, -10:].mean(axis=1) > 0.85).all()
    if baseline == "least_squares":
        # the carried w is the fit to the last batch: one state (ψ = [1, 1, 0, 0, 0, 1] at
        # t = 0), so b = that batch's mean reward, up to the ridge's ≈ 0.03% shrinkage
        w = np.asarray(state.carry)
        features = np.asarray(reinforce.baseline_features(jnp.ones((2, 1, 1))))[0, 0]
        np.testing.assert_allclose(w @ features, returns[:, -1], atol=2e-3)


@pytest.mark.parametrize("ridge", [0.0, 0.3])
def test_least_squares_fit_equals_numpy_lstsq_on_the_masked_steps(ridge):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(12, 5, 3)).astype(np.float32)
    returns = rng.normal(size=(12, 5)).astype(np.float32) * 10
    mask = rng.random((12, 5)) < 0.6
    # one program each, shared by both ridges (ridge is traced), not op by op
    features = np.asarray(jax.jit(reinforce.baseline_features)(jnp.asarray(obs)))
    assert features.shape == (12, 5, 3 + 3 + 3 + 1)
    np.testing.assert_allclose(
        features[4, 2],
        [*obs[4, 2], *obs[4, 2] ** 2, 4 / 12, (4 / 12) ** 2, (4 / 12) ** 3, 1],
        rtol=1e-6,
    )
    w = jax.jit(reinforce.fit_least_squares_baseline)(
        jnp.asarray(features), jnp.asarray(returns), jnp.asarray(mask), ridge
    )
    n = mask.sum()
    design = np.concatenate([features[mask] / np.sqrt(n), np.sqrt(ridge) * np.eye(10)])
    target = np.concatenate([returns[mask] / np.sqrt(n), np.zeros(10)])
    expected = np.linalg.lstsq(design.astype(np.float64), target, rcond=None)[0]
    np.testing.assert_allclose(np.asarray(w), expected, rtol=2e-3, atol=2e-3)


def _episode_reference_gradient(tr, gamma, theta, returns_kind):
    """−∇L from each env's first episode alone, in numpy: Σ γᵗ Gₜ ∇log π / Σ lengths."""
    obs, action = np.asarray(tr.obs, np.float64), np.asarray(tr.action)
    reward = np.asarray(tr.reward, np.float64)
    done = np.asarray(tr.terminated | tr.truncated)
    total, steps = np.zeros_like(theta), 0
    for n in range(obs.shape[1]):
        ends = np.nonzero(done[:, n])[0]
        length = ends[0] + 1 if len(ends) else obs.shape[0]
        r = reward[:length, n]
        to_go = np.array([np.sum(gamma ** np.arange(length - t) * r[t:]) for t in range(length)])
        g = np.full(length, to_go[0]) if returns_kind == "episode" else to_go
        for t in range(length):
            phi = np.append(obs[t, n], 1.0)
            logits = phi @ theta
            pi = np.exp(logits - logits.max())
            pi /= pi.sum()
            score = np.outer(phi, np.eye(theta.shape[1])[action[t, n]] - pi)
            total += gamma**t * g[t] * score
        steps += length
    return total / steps


@functools.cache
def _cartpole_episodes():
    """A batch of 6 episodes of a random linear policy, time limit 30: some end early."""
    env, params = pgjax.envs.make("CartPole-v1", max_steps_in_episode=30)
    model = networks.for_env(env, params, reinforce.ReinforceConfig(network="linear"))
    theta = np.asarray(jax.random.normal(jax.random.key(5), (5, 2))) * 0.3
    net = {
        "params": {
            "policy": {"theta": jnp.asarray(theta, jnp.float32)},
            "value": {"kappa": jnp.zeros(5)},
        }
    }
    run = jax.jit(rollout.make_episode_rollout(env, params, model.apply, 6, 30))
    return model, theta, net, run(net, jax.random.key(6))[0]


@pytest.mark.parametrize("returns_kind", ["reward_to_go", "episode"])
def test_batch_gradient_equals_the_gradient_of_each_whole_episode_alone(returns_kind):
    config = reinforce.ReinforceConfig(
        network="linear", gamma=0.9, discount_weighting=True, baseline="none", returns=returns_kind
    )
    model, theta, net, batch = _cartpole_episodes()
    tr, mask = batch.transitions, batch.mask
    assert not np.asarray(mask).all()  # some episodes end early, auto-reset steps follow

    @jax.jit  # one compilation for the returns, the weights and the gradient
    def gradient(net, tr, mask):
        returns = reinforce.returns_of(config, tr)
        weights = reinforce.policy_weights(config, tr, mask, returns)
        return jax.grad(lambda p: reinforce.loss(model, config, p, tr, mask, weights, returns)[0])(
            net
        )

    grads = gradient(net, tr, mask)
    expected = _episode_reference_gradient(tr, config.gamma, theta, returns_kind)
    np.testing.assert_allclose(
        -np.asarray(networks.by_role(grads).policy.theta), expected, rtol=1e-4, atol=1e-5
    )


@pytest.mark.parametrize(
    "field,value,message",
    [
        ("baseline", "critic", "ReinforceConfig.baseline must be one of"),
        ("returns", "gae", "ReinforceConfig.returns must be one of"),
        ("max_episode_steps", 0, "max_episode_steps must be None or a positive int"),
        ("ridge", -1.0, "ReinforceConfig.ridge must be ≥ 0"),
        ("max_grad_norm", 0.0, "ReinforceConfig.max_grad_norm must be None or > 0"),
    ],
)
def test_bad_config_values_raise_naming_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        reinforce.ReinforceConfig(**{field: value})


def test_too_few_timesteps_for_one_batch_of_episodes_raise():
    env, params = pgjax.envs.make("CartPole-v1")
    config = reinforce.ReinforceConfig(total_timesteps=1000, num_envs=4, max_episode_steps=300)
    with pytest.raises(ValueError, match="ReinforceConfig.total_timesteps must be at least"):
        reinforce.make_train(config, env, params)
