"""Proximal policy optimisation (Schulman et al. 2017) as one compiled training loop.

Each update: a rollout of ``num_steps`` steps in ``num_envs`` vmapped environments
(truncation-correct: the bootstrap of a time-limit cut uses the true final
observation), GAE(γ, λ) targets, then ``update_epochs`` passes over ``num_minibatches``
shuffled minibatches minimising::

    L = L_clip(θ) + c_v · L_V(θ) − c_H · H[πθ]

with the clipped surrogate, the (optionally clipped) value loss and the entropy bonus of
:mod:`pgjax.estimators.losses`. Adam with global-norm clipping, the learning rate
optionally annealed linearly to 0. Defaults are the PureJaxRL CartPole configuration.

Minibatches (``shuffle``): ``"batch"`` (the default, PureJaxRL's) shuffles all
``num_envs × num_steps`` transitions together and cuts the permutation into
``num_minibatches`` pieces. ``"per_env"`` shuffles each environment's ``num_steps``
transitions on their own and gives every minibatch ``num_steps / num_minibatches`` of
each environment's: the same data per epoch, each minibatch stratified over the envs.
Sharded over an envs mesh axis (:mod:`pgjax.algos.layout`), ``"per_env"`` keeps every
device's minibatch rows on that device, so the update is data-parallel — each device
differentiates its share and the gradients are all-reduced — where ``"batch"`` has
XLA gather the whole rollout onto every device and repeat the update there. ::

    trainer = make_train(PPOConfig(), env, env_params)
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


@config.define()
class PPOConfig(
    config.Rollout,
    config.ActorCriticNetwork,
    config.Optimizer,
    config.Discounting,
    config.LossWeights,
):
    """PPO's settings; the defaults of every part are PureJaxRL's CartPole configuration."""

    update_epochs: int = config.declare(4, config.positive_int)
    num_minibatches: int = config.declare(4, config.positive_int)
    clip_eps: float = config.declare(0.2, config.positive)
    clip_value: bool = config.declare(True, config.boolean)
    shuffle: str = config.declare("batch", config.one_of("batch", "per_env"))

    def validate(self) -> None:
        config.require(
            self.batch_size % self.num_minibatches == 0,
            self,
            "num_minibatches",
            f"a divisor of num_envs × num_steps = {self.batch_size}",
        )
        if self.shuffle == "per_env":
            config.require(
                self.num_steps % self.num_minibatches == 0,
                self,
                "num_minibatches",
                f"a divisor of num_steps = {self.num_steps} with shuffle='per_env'",
            )


class Minibatch(NamedTuple):
    """The rows PPO learns from: :func:`minibatch_data` gives the rollout's, every leaf
    ``[T, N, ...]``, and each minibatch cut from them holds ``[B/M, ...]`` (or
    ``[T/M, N, ...]`` per env); ``*batch`` below is either leading shape."""

    obs: jax.Array  # sₜ, [*batch, *obs_shape]
    action: jax.Array  # aₜ, [*batch] ints or [*batch, K] floats
    old_log_prob: jax.Array  # log π_old(aₜ|sₜ) of the policy that acted, [*batch]
    old_value: jax.Array  # V_old(sₜ) of the critic that acted, [*batch]
    advantage: jax.Array  # GAE(γ, λ) Âₜ, [*batch]
    value_target: jax.Array  # Âₜ + V_old(sₜ), [*batch]


def loss(
    model: networks.ActorCritic, cfg: PPOConfig, params: PyTree, batch: Minibatch
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L = L_clip + c_v · L_V − c_H · H on one minibatch: ``(loss, info)``."""
    head, value = model.apply(params, batch.obs)
    log_probs = networks.log_prob(head, batch.action)
    advantages = batch.advantage
    if cfg.normalize_advantages:
        advantages = pgjax.normalize_advantages(advantages)
    policy_loss = pgjax.ppo_clip_loss(
        log_probs, batch.old_log_prob, advantages, clip_epsilon=cfg.clip_eps
    )
    v_loss = pgjax.value_loss(
        value,
        batch.value_target,
        old_values=batch.old_value if cfg.clip_value else None,
        clip_epsilon=cfg.clip_eps if cfg.clip_value else None,
    )
    entropy = jnp.mean(networks.entropy(head))
    total = policy_loss + cfg.vf_coef * v_loss - cfg.ent_coef * entropy
    return total, {
        "policy_loss": policy_loss,
        "value_loss": v_loss,
        "entropy": entropy,
        "approx_kl": pgjax.approx_kl(log_probs, batch.old_log_prob),
        "clip_fraction": pgjax.clip_fraction(
            log_probs, batch.old_log_prob, clip_epsilon=cfg.clip_eps
        ),
    }


def minibatch_data(cfg: PPOConfig, tr: rollout.Transition) -> Minibatch:
    """What the minibatches are cut from, each leaf ``[T, N, ...]``: the rollout's
    observations, actions, old log-probabilities and values, the GAE(γ, λ) advantages Âₜ
    and the value targets Âₜ + V(sₜ)."""
    advantages = pgjax.gae(
        tr.reward,
        tr.value,
        tr.next_value,
        terminated=tr.terminated,
        truncated=tr.truncated,
        gamma=cfg.gamma,
        lambda_=cfg.gae_lambda,
    )
    return Minibatch(
        obs=tr.obs,
        action=tr.action,
        old_log_prob=tr.log_prob,
        old_value=tr.value,
        advantage=advantages,
        value_target=advantages + tr.value,
    )


def make_train(
    cfg: PPOConfig, env: environment.Environment, env_params: environment.EnvParams
) -> Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for PPO on `env`."""
    model = networks.for_env(env, env_params, cfg)
    tx = cfg.optimizer(cfg.num_updates * cfg.update_epochs * cfg.num_minibatches)
    step = learner.gradient_step(lambda params, batch: loss(model, cfg, params, batch), tx)

    def learn(state: learner.LearnerState, batch: rollout.Batch, epoch_key):
        data = minibatch_data(cfg, batch.transitions)
        if cfg.shuffle == "batch":
            data = jax.tree.map(lambda x: x.reshape((cfg.batch_size,) + x.shape[2:]), data)
        params, opt_state, info = learner.shuffled_epochs(
            step,
            state.params,
            state.opt_state,
            data,
            epoch_key,
            epochs=cfg.update_epochs,
            num_minibatches=cfg.num_minibatches,
            per_env=cfg.shuffle == "per_env",
        )
        return params, opt_state, state.carry, jax.tree.map(jnp.mean, info)

    sampler = rollout.continuing(env, env_params, model.apply, cfg.num_envs, cfg.num_steps)
    return learner.on_policy(
        env, env_params, model, tx, sampler, learn, num_updates=cfg.num_updates, learn_keys=1
    )
