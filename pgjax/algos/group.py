"""Group-baseline policy gradients without a critic: GRPO, Dr. GRPO, RLOO, DAPO and GSPO
as the settings of one loop.

Each update draws ``num_envs / group_size`` prompts (start states) and samples
``group_size`` = G completions (whole episodes) of each: the G environments of a group
are reset with one key (:func:`pgjax.algos.rollout.reset`), so they share the prompt.
A completion's reward R is its undiscounted return, the verifiable reward at its end on
:class:`~pgjax.envs.TokenGeneration`. Then, with the sequences token-last (``[n, L]``,
rows the completions, masked after each one ends)::

    A_i = (R_i − b_i) / (σ + ε)                     pgjax.group_advantages
    L(θ) = −agg_t,i( min(ρ A_i, clip(ρ) A_i) )      pgjax.clipped_sequence_loss
           + β · agg_t,i( k_it(θ) )                 pgjax.kl_estimate to the initial policy,
                                                    pgjax.aggregate_tokens

with ``baseline`` b (the group's mean, the leave-one-out mean, or none), ``scale`` σ
(none, the group's or the batch's standard deviation), ``aggregation`` agg (GRPO's
per-sequence token mean, Dr. GRPO's token sum over a constant, DAPO's token mean over
the batch, or the sequence sum), the ratio ρ per token or GSPO's per sequence, and the
KL estimator k (k1, k2, k3 or none). ``update_epochs × num_minibatches`` Adam steps per
update on shuffled minibatches of completions, the ratio against the policy that
sampled them; with ``clip_epsilon=None`` one step on the plain sequence loss
(``pgjax.sequence_policy_gradient_loss``).

Presets (:data:`PRESETS`, each a config of this loop with other defaults, trained as
``pgjax train NAME``; ``--set`` changes any field):

==========  ================================================================================
``grpo``    mean baseline, group std (sample), per-sequence token mean, clip 0.2 (Shao et al.
            2024, DeepSeekMath; β = 0 as TRL's default: ``kl_estimator=k3, kl_coef=0.04`` is
            the paper's penalty)
``drgrpo``  mean baseline, no std, token sum / (sequences · max length) (Liu et al. 2025,
            "Understanding R1-Zero-Like Training": both GRPO normalisations bias the gradient)
``rloo``    leave-one-out mean, no std, sequence sum (Kool et al. 2019; Ahmadian et al. 2024)
``dapo``    mean baseline, group std, token mean over the batch, clip [0.8, 1.28] (Yu et al.
            2025; its dynamic sampling and overlong shaping are not here)
``gspo``    as grpo with GSPO's sequence ratio, clip [1 − 3e-4, 1 + 4e-4] (Zheng et al. 2025)
==========  ================================================================================

The policy has no critic (``Policy.has_critic`` is False); each update's rollout runs
to the environment's time limit (``TokenGeneration``'s is the task's ``max_length``), or
to ``max_episode_steps`` if smaller. ::

    env, env_params = pgjax.envs.make("TokenReversal")
    trainer = make_train(PRESETS["drgrpo"](), env, env_params)
    state, metrics = jax.jit(jax.vmap(trainer))(jax.random.split(key, 8))
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp

import pgjax
from pgjax._typing import PyTree
from pgjax.algos import config, learner, networks, rollout
from pgjax.algos.trainer import Trainer

if TYPE_CHECKING:
    from gymnax.environments import environment

RATIOS = ("token", "sequence")
STDS = ("population", "sample")


# the dual clip's c: a real number above 1 (Ye et al. 2020), a leaf like the other ε
above_one = config.Check(
    lambda v: isinstance(v, int | float) and not isinstance(v, bool) and v > 1, "> 1"
)


@config.define(num_envs=64, learning_rate=1e-3, anneal_lr=False, max_grad_norm=1.0)
class GRPOConfig(config.Episodes, config.Network, config.Optimizer):
    """The group loop's settings; its defaults are GRPO's (the module docstring), the
    other presets change them (:data:`PRESETS`). ``num_envs`` counts completions, G ×
    the prompts of an update."""

    group_size: int = config.declare(8, config.positive_int)  # G
    baseline: str = config.declare("mean", config.one_of(*pgjax.GROUP_BASELINES))
    scale: str = config.declare("group_std", config.one_of(*pgjax.GROUP_SCALES))
    std: str = config.declare("sample", config.one_of(*STDS))
    advantage_epsilon: float = config.declare(1e-6, config.positive)  # ε added to σ
    aggregation: str = config.declare("sequence_mean", config.one_of(*pgjax.SEQUENCE_AGGREGATIONS))
    update_epochs: int = config.declare(2, config.positive_int)
    num_minibatches: int = config.declare(1, config.positive_int)
    clip_epsilon: float | None = config.declare(0.2, config.optional(config.open_interval(0, 1)))
    clip_epsilon_high: float | None = config.declare(None, config.optional(config.positive))
    dual_clip: float | None = config.declare(None, config.optional(above_one))
    ratio: str = config.declare("token", config.one_of(*RATIOS))
    kl_estimator: str | None = config.declare(
        None, config.optional(config.one_of(*pgjax.KL_ESTIMATORS))
    )
    kl_coef: float = config.declare(0.04, config.nonnegative)  # β, with a kl_estimator

    def validate(self) -> None:
        config.require(
            self.group_size >= 2 and self.num_envs % self.group_size == 0,
            self,
            "group_size",
            f"an int ≥ 2 dividing num_envs = {self.num_envs}",
        )
        config.require(
            self.num_envs % self.num_minibatches == 0,
            self,
            "num_minibatches",
            f"a divisor of num_envs = {self.num_envs} (minibatches of completions)",
        )
        if self.clip_epsilon is None:
            config.require(
                self.update_epochs == 1 and self.num_minibatches == 1,
                self,
                "clip_epsilon",
                "a number when update_epochs or num_minibatches is above 1 (the steps "
                "after the first are off-policy)",
            )


@config.define(scale="none", aggregation="constant")
class DrGRPOConfig(GRPOConfig):
    """Dr. GRPO (Liu et al. 2025): no std scale, token sum over a constant."""


@config.define(baseline="leave_one_out", scale="none", aggregation="sequence_sum")
class RLOOConfig(GRPOConfig):
    """RLOO (Kool et al. 2019; Ahmadian et al. 2024): the leave-one-out baseline, no
    scale, each completion's log-probability summed."""


@config.define(aggregation="token_mean", clip_epsilon_high=0.28)
class DAPOConfig(GRPOConfig):
    """DAPO (Yu et al. 2025): the token mean over the batch, the clip raised above."""


@config.define(ratio="sequence", clip_epsilon=3e-4, clip_epsilon_high=4e-4)
class GSPOConfig(GRPOConfig):
    """GSPO (Zheng et al. 2025): the length-normalised sequence ratio, clipped tightly."""


PRESETS: dict[str, type[GRPOConfig]] = {
    "grpo": GRPOConfig,
    "drgrpo": DrGRPOConfig,
    "rloo": RLOOConfig,
    "dapo": DAPOConfig,
    "gspo": GSPOConfig,
}


class Completions(NamedTuple):
    """The completions a loss reads, token-last: every leaf ``[n, L, ...]`` or ``[n]``
    (n completions of L tokens; a minibatch holds some of the rows)."""

    obs: jax.Array  # the observation before each token, [n, L, *obs_shape]
    tokens: jax.Array  # the token emitted (the action), [n, L]
    mask: jax.Array  # bool [n, L]: the tokens of the completion (its episode's steps)
    old_log_prob: jax.Array  # log π_old of each token under the policy that sampled it
    ref_log_prob: jax.Array | None  # log π_ref under the initial policy (with a KL term)
    advantage: jax.Array  # A_i of the completion, [n]


def completions_of(
    cfg: GRPOConfig, batch: rollout.Batch, ref_log_prob: jax.Array | None
) -> tuple[Completions, jax.Array]:
    """The rollout ``[T, N]`` as token-last completions with their group advantages, and
    each completion's reward R (its return), ``[N]``."""
    tr, mask = batch.transitions, batch.mask
    assert mask is not None  # the episode sampler always masks
    rewards = jnp.sum(jnp.where(mask, tr.reward, 0.0), axis=0)
    advantages = pgjax.group_advantages(
        rewards.reshape(-1, cfg.group_size),
        baseline=cfg.baseline,
        scale=cfg.scale,
        std=cfg.std,
        epsilon=cfg.advantage_epsilon,
    ).reshape(-1)
    token_last = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), (tr.obs, tr.action, mask))
    obs, tokens, mask = token_last
    ref = None if ref_log_prob is None else ref_log_prob.T
    return Completions(obs, tokens, mask, tr.log_prob.T, ref, advantages), rewards


def policy_loss(cfg: GRPOConfig, log_probs: jax.Array, batch: Completions) -> jax.Array:
    """The sequence loss of the config: clipped against ``old_log_prob``, or the plain
    one with ``clip_epsilon=None``."""
    if cfg.clip_epsilon is None:
        return pgjax.sequence_policy_gradient_loss(
            log_probs, batch.advantage, mask=batch.mask, aggregation=cfg.aggregation
        )
    return pgjax.clipped_sequence_loss(
        log_probs,
        batch.old_log_prob,
        batch.advantage,
        mask=batch.mask,
        aggregation=cfg.aggregation,
        epsilon_low=cfg.clip_epsilon,
        epsilon_high=cfg.clip_epsilon_high,
        dual_clip=cfg.dual_clip,
        ratio=cfg.ratio,
    )


def loss(
    model: networks.PolicyNet, cfg: GRPOConfig, params: PyTree, batch: Completions
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L = the sequence loss + β · the KL estimate to the initial policy, aggregated as
    the policy loss is (GRPO's per-token ℓ + β·k, reduced once): ``(loss, info)``."""
    head = model.apply(params, batch.obs)
    log_probs = networks.log_prob(head, batch.tokens)
    pg = policy_loss(cfg, log_probs, batch)
    info = {
        "policy_loss": pg,
        "entropy": pgjax.masked_mean(networks.entropy(head), mask=batch.mask),
        "approx_kl": pgjax.approx_kl(log_probs, batch.old_log_prob, mask=batch.mask),
    }
    if cfg.kl_estimator is None:
        return pg, info
    assert batch.ref_log_prob is not None
    estimate = pgjax.kl_estimate(log_probs, batch.ref_log_prob, estimator=cfg.kl_estimator)
    info["kl"] = pgjax.aggregate_tokens(estimate, mask=batch.mask, aggregation=cfg.aggregation)
    return pg + cfg.kl_coef * info["kl"], info


def group_metrics(cfg: GRPOConfig, rewards: jax.Array, lengths: jax.Array) -> dict[str, jax.Array]:
    """``equal_reward_groups``: the fraction of groups whose rewards are all equal (their
    mean-baseline advantages are 0: no signal); ``length_below_group_mean``: the mean
    length of the completions rewarded below their group's mean (negative advantage under
    every mean baseline: in a 0/1 task the wrong answers of mixed groups), NaN if none."""
    grouped = rewards.reshape(-1, cfg.group_size)
    below = (grouped < jnp.mean(grouped, axis=-1, keepdims=True)).reshape(-1)
    count = jnp.sum(below)
    return {
        "equal_reward_groups": jnp.mean(jnp.all(grouped == grouped[:, :1], axis=-1)),
        "length_below_group_mean": jnp.where(
            count > 0, jnp.sum(jnp.where(below, lengths, 0.0)) / jnp.maximum(count, 1), jnp.nan
        ),
    }


def make_train(
    cfg: GRPOConfig, env: environment.Environment, env_params: environment.EnvParams
) -> Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for the group loop of `cfg` on `env`
    (discrete actions)."""
    num_steps = rollout.max_episode_steps(env_params, cfg.max_episode_steps)
    batch_size = cfg.num_envs * num_steps
    config.require(
        cfg.total_timesteps >= batch_size,
        cfg,
        "total_timesteps",
        f"at least one batch of completions, num_envs × rollout length = {batch_size}",
    )
    num_updates = cfg.total_timesteps // batch_size
    model = networks.policy_for_env(env, env_params, cfg.network, cfg.hidden, cfg.activation)
    tx = cfg.optimizer(num_updates * cfg.update_epochs * cfg.num_minibatches)
    step = learner.gradient_step(lambda params, batch: loss(model, cfg, params, batch), tx)

    def act(params, obs):  # no critic: the rollout's values are zeros, compiled away
        return model.apply(params, obs), jnp.zeros(obs.shape[:-1])

    def learn(state: learner.LearnerState, batch: rollout.Batch, epoch_key):
        ref = None
        if cfg.kl_estimator is not None:  # the carry holds the initial policy's parameters
            ref = networks.log_prob(
                model.apply(state.carry, batch.transitions.obs), batch.transitions.action
            )
        completions, rewards = completions_of(cfg, batch, ref)
        params, opt_state, info = learner.shuffled_epochs(
            step,
            state.params,
            state.opt_state,
            completions,
            epoch_key,
            epochs=cfg.update_epochs,
            num_minibatches=cfg.num_minibatches,
        )
        lengths = jnp.sum(completions.mask, axis=1).astype(jnp.float32)
        metrics = {
            **jax.tree.map(jnp.mean, info),
            **group_metrics(cfg, rewards, lengths),
            "transitions": jnp.sum(lengths),
        }
        return params, opt_state, state.carry, metrics

    sampler = rollout.episodes(env, env_params, act, cfg.num_envs, num_steps, cfg.group_size)
    return learner.on_policy(
        env,
        env_params,
        model,
        tx,
        sampler,
        learn,
        num_updates=num_updates,
        learn_keys=1,
        init_carry=lambda params: params if cfg.kl_estimator is not None else (),
        has_critic=False,
    )
