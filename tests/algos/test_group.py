"""The group loop (GRPO and its presets): its loss is the pgjax estimators' on the batch
it sampled, a group's completions share their prompt, and its updates run under
jit(vmap) with finite metrics."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pgjax
from pgjax.algos import group, networks, rollout
from pgjax.envs import ReversalTask, TokenGeneration
from pgjax.runs import registry

TASK = ReversalTask(num_symbols=2, prompt_length=2, max_length=4)
ENV = TokenGeneration(TASK)
PARAMS = ENV.default_params
GROUP_SIZE, PROMPTS = 4, 3
# the whole-episode rollout: the task's max_length, the env's time limit
STEPS = TASK.max_length
TINY = dict(
    total_timesteps=3 * PROMPTS * GROUP_SIZE * STEPS,
    num_envs=PROMPTS * GROUP_SIZE,
    group_size=GROUP_SIZE,
    max_episode_steps=STEPS,
    hidden=(8,),
    learning_rate=0.05,
)
CONFIG = group.GRPOConfig(**TINY)
PROMPT_FEATURES = TASK.prompt_length * TASK.num_symbols


@functools.cache
def _sampled():
    """One batch of the loop's sampler with an initial policy (a wide one, so that the
    completions' lengths and rewards vary), and that policy's parameters."""
    model = networks.policy_for_env(ENV, PARAMS, "mlp", (8,), "tanh")
    params = model.init(jax.random.key(1), jnp.zeros((1,) + ENV.observation_space(PARAMS).shape))
    params = jax.tree.map(lambda x: 40.0 * x, params)  # logits of a few units: varied play
    sampler = rollout.episodes(
        ENV,
        PARAMS,
        lambda p, obs: (model.apply(p, obs), jnp.zeros(obs.shape[:-1])),
        CONFIG.num_envs,
        STEPS,
        GROUP_SIZE,
    )
    _, batch, _ = jax.jit(sampler.collect)(params, None, jax.random.key(2))
    return model, params, batch


def test_a_groups_completions_share_their_prompt_and_only_theirs():
    _, _, batch = _sampled()
    prompts = np.asarray(batch.transitions.obs[0, :, :PROMPT_FEATURES]).reshape(
        PROMPTS, GROUP_SIZE, -1
    )
    assert np.all(prompts == prompts[:, :1])
    # the groups' prompts are drawn independently: here not all alike
    assert len({tuple(row) for row in prompts[:, 0]}) > 1
    # and the completions within a group are sampled independently
    tokens = np.asarray(batch.transitions.action[:, :GROUP_SIZE]).T
    assert len({tuple(row) for row in tokens}) > 1


def _independent_inputs(cfg, model, params, batch):
    """The estimator inputs assembled from the rollout by hand: the token-last log-probs
    and mask, each completion's reward and the group advantages from pgjax."""
    tr, mask = batch.transitions, np.asarray(batch.mask)
    rewards = np.asarray(tr.reward)
    per_completion = np.array([rewards[mask[:, n], n].sum() for n in range(mask.shape[1])])
    advantages = pgjax.group_advantages(
        jnp.asarray(per_completion.reshape(PROMPTS, GROUP_SIZE), jnp.float32),
        baseline=cfg.baseline,
        scale=cfg.scale,
        std=cfg.std,
        epsilon=cfg.advantage_epsilon,
    )
    log_probs = networks.log_prob(model.apply(params, tr.obs), tr.action).T  # [N, L]
    return log_probs, jnp.asarray(mask.T), advantages.reshape(-1), per_completion


PRESET_NAMES = sorted(group.PRESETS)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_the_loss_optimised_is_the_pgjax_estimator_on_the_same_batch(name):
    model, params, batch = _sampled()
    cfg = group.PRESETS[name](**TINY, kl_estimator="k3")
    # the KL's reference: another policy than the one that sampled
    reference = jax.tree.map(lambda x: 0.5 * x, params)
    ref_log_probs = networks.log_prob(
        model.apply(reference, batch.transitions.obs), batch.transitions.action
    )
    completions, rewards = group.completions_of(cfg, batch, ref_log_probs)
    # evaluated at parameters moved away from those that sampled, so the ratio is not 1
    moved = jax.tree.map(lambda x: 0.9 * x, params)
    got, info = group.loss(model, cfg, moved, completions)

    log_probs, mask, _, per_completion = _independent_inputs(cfg, model, moved, batch)
    old_log_probs, _, advantages, _ = _independent_inputs(cfg, model, params, batch)
    np.testing.assert_allclose(rewards, per_completion, rtol=1e-6)
    pg = pgjax.clipped_sequence_loss(
        log_probs,
        old_log_probs,
        advantages,
        mask=mask,
        aggregation=cfg.aggregation,
        epsilon_low=cfg.clip_epsilon,
        epsilon_high=cfg.clip_epsilon_high,
        ratio=cfg.ratio,
    )
    kl = pgjax.kl_estimate(log_probs, ref_log_probs.T, estimator="k3")
    kl = pgjax.aggregate_tokens(kl, mask=mask, aggregation=cfg.aggregation)
    np.testing.assert_allclose(info["policy_loss"], pg, rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(info["kl"], kl, rtol=2e-5)
    np.testing.assert_allclose(got, pg + cfg.kl_coef * kl, rtol=2e-5, atol=1e-6)


def test_without_a_clip_the_loss_is_the_plain_sequence_loss():
    model, params, batch = _sampled()
    cfg = dataclasses.replace(CONFIG, clip_epsilon=None, update_epochs=1)
    completions, _ = group.completions_of(cfg, batch, None)
    got, info = group.loss(model, cfg, params, completions)
    log_probs, mask, advantages, _ = _independent_inputs(cfg, model, params, batch)
    expected = pgjax.sequence_policy_gradient_loss(
        log_probs, advantages, mask=mask, aggregation=cfg.aggregation
    )
    np.testing.assert_allclose(got, expected, rtol=2e-5, atol=1e-6)
    assert "kl" not in info


def test_a_few_updates_under_jit_vmap_are_finite_and_learn_the_metrics_they_report():
    cfg = dataclasses.replace(
        CONFIG, kl_estimator="k2", dual_clip=3.0, aggregation="token_mean", num_minibatches=2
    )
    trainer = group.make_train(cfg, ENV, PARAMS)
    assert (trainer.num_updates, trainer.steps_per_update) == (3, cfg.num_envs * STEPS)
    assert not trainer.policy.has_critic
    state, metrics = jax.jit(jax.vmap(trainer))(jax.random.split(jax.random.key(3), 2))
    always = {k: v for k, v in metrics.items() if k != "length_below_group_mean"}
    for name, values in always.items():
        assert np.asarray(values).shape == (2, 3) and np.isfinite(values).all(), name
    lengths = np.asarray(metrics["episode_length"])
    assert np.all((lengths >= 1) & (lengths <= STEPS))
    np.testing.assert_allclose(metrics["transitions"], lengths * cfg.num_envs, rtol=1e-6)
    np.testing.assert_array_equal(metrics["episodes"], cfg.num_envs)
    # the initial policy is kept as the KL's reference
    initial = jax.vmap(trainer.init)(jax.random.split(jax.random.key(3), 2)).params
    for before, carried in zip(jax.tree.leaves(initial), jax.tree.leaves(state.carry), strict=True):
        np.testing.assert_array_equal(before, carried)


def test_the_presets_are_the_loops_config_with_their_papers_defaults():
    assert set(group.PRESETS) == {"grpo", *registry.PRESETS}
    for name, algorithm in registry.PRESETS.items():
        assert algorithm.make_train is registry.get("grpo").make_train
        assert registry.get(name).config_class is group.PRESETS[name]
    drgrpo, rloo = group.DrGRPOConfig(), group.RLOOConfig()
    assert (drgrpo.scale, drgrpo.aggregation) == ("none", "constant")
    assert (rloo.baseline, rloo.scale, rloo.aggregation) == (
        "leave_one_out",
        "none",
        "sequence_sum",
    )
    assert group.DAPOConfig().clip_epsilon_high == 0.28
    assert group.GSPOConfig().ratio == "sequence"
    # a preset's saved config rebuilds as that preset
    saved = registry.config_as_dict(group.RLOOConfig(group_size=4))
    assert registry.config_from_dict("rloo", saved) == group.RLOOConfig(group_size=4)
    with pytest.raises(ValueError, match="unknown algorithm 'drgpro' \\(did you mean 'drgrpo'"):
        registry.get("drgpro")


@pytest.mark.parametrize(
    "fields, message",
    [
        (dict(group_size=3), "GRPOConfig.group_size must be an int ≥ 2 dividing num_envs = 64"),
        (dict(group_size=1), "GRPOConfig.group_size must be an int ≥ 2 dividing num_envs"),
        (dict(num_minibatches=3), "GRPOConfig.num_minibatches must be a divisor of num_envs"),
        (dict(clip_epsilon=None), "GRPOConfig.clip_epsilon must be a number when update_epochs"),
        (dict(dual_clip=1.0), "GRPOConfig.dual_clip must be None or > 1, got 1.0"),
        (dict(kl_estimator="k4"), "GRPOConfig.kl_estimator must be None or one of"),
    ],
)
def test_bad_settings_are_refused_in_one_line_naming_the_field(fields, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        group.GRPOConfig(**fields)
