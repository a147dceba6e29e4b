"""Synchronous advantage actor-critic, A2C (Mnih et al. 2016, the synchronous variant).

``num_envs`` parallel actors step in lockstep for ``num_steps`` steps; one gradient step
then follows the batch actor-critic (Silver, UCL RL course (2015), lecture 7 "Policy
Gradient"; Sutton & Barto 2018, §13.5)::

    ∇θJ ≈ mean over the batch of ∇θ log πθ(aₜ|sₜ) Âₜ,  critic fitted to Âₜ + V(sₜ),

with Âₜ either GAE(γ, λ) (λ = 1: the n-step return to the end of the rollout minus
V(sₜ), the original A2C target) or fixed n-step advantages. Every target is
truncation-correct (bootstrapped from the true final observation at time limits).
Loss L = L_PG + c_v · L_V − c_H · H[πθ], Adam with global-norm clipping. The defaults
are 8 envs × 5 steps, lr 7e-4 annealed, no entropy bonus, λ = 1 (their results on
CartPole-v1: benchmarks/README.md).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import optax

import pgjax
from pgjax._typing import PyTree
from pgjax.algos import config, learner, networks, rollout
from pgjax.algos.trainer import Trainer

if TYPE_CHECKING:
    from gymnax.environments import environment


@config.define(
    num_envs=8,
    num_steps=5,
    learning_rate=7e-4,
    gae_lambda=1.0,
    ent_coef=0.0,
    normalize_advantages=False,
)
class A2CConfig(
    config.Rollout,
    config.ActorCriticNetwork,
    config.Optimizer,
    config.Discounting,
    config.LossWeights,
):
    """A2C's settings, with the defaults of the module docstring."""

    advantage: str = config.declare("gae", config.one_of("gae", "n_step"))
    n: int = config.declare(5, config.positive_int)  # for advantage="n_step"


def advantages_of(cfg: A2CConfig, tr: rollout.Transition) -> jax.Array:
    """A2C's advantages: GAE(γ, λ) or n-step, truncation-correct."""
    if cfg.advantage == "gae":
        return pgjax.gae(
            tr.reward,
            tr.value,
            tr.next_value,
            terminated=tr.terminated,
            truncated=tr.truncated,
            gamma=cfg.gamma,
            lambda_=cfg.gae_lambda,
        )
    return pgjax.n_step_advantages(
        tr.reward,
        tr.value,
        tr.next_value,
        terminated=tr.terminated,
        truncated=tr.truncated,
        gamma=cfg.gamma,
        n=cfg.n,
    )


def loss(
    model: networks.ActorCritic,
    cfg: A2CConfig,
    params: PyTree,
    tr: rollout.Transition,
    advantages: jax.Array,
    value_targets: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """A2C's L = L_PG + c_v · L_V − c_H · H on one rollout: ``(loss, info)``.

    L_PG weighs log πθ(aₜ|sₜ) by `advantages` (normalised if the config says so); L_V
    fits Vθ(sₜ) to `value_targets`, by default ``advantages + tr.value`` (IMPALA passes
    its V-trace targets and policy-gradient advantages instead).
    """
    head, value = model.apply(params, tr.obs)
    log_probs = networks.log_prob(head, tr.action)
    weights = pgjax.normalize_advantages(advantages) if cfg.normalize_advantages else advantages
    policy_loss = pgjax.policy_gradient_loss(log_probs, weights)
    if value_targets is None:
        value_targets = advantages + tr.value
    v_loss = pgjax.value_loss(value, value_targets)
    entropy = jnp.mean(networks.entropy(head))
    total = policy_loss + cfg.vf_coef * v_loss - cfg.ent_coef * entropy
    return total, {"policy_loss": policy_loss, "value_loss": v_loss, "entropy": entropy}


def gradient_step(
    model: networks.ActorCritic, cfg: A2CConfig, tx: optax.GradientTransformation
) -> Callable[..., learner.Stepped]:
    """The step on :func:`loss`: ``(params, opt_state, transitions, advantages[,
    value_targets][, at=])``."""
    return learner.gradient_step(functools.partial(loss, model, cfg), tx)


def make_train(
    cfg: A2CConfig, env: environment.Environment, env_params: environment.EnvParams
) -> Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for A2C on `env`."""
    model = networks.for_env(env, env_params, cfg)
    tx = cfg.optimizer(cfg.num_updates)
    step = gradient_step(model, cfg, tx)

    def learn(state: learner.LearnerState, batch: rollout.Batch):
        tr = batch.transitions
        stepped = step(state.params, state.opt_state, tr, advantages_of(cfg, tr))
        return stepped.params, stepped.opt_state, state.carry, stepped.metrics()

    sampler = rollout.continuing(env, env_params, model.apply, cfg.num_envs, cfg.num_steps)
    return learner.on_policy(
        env, env_params, model, tx, sampler, learn, num_updates=cfg.num_updates
    )
