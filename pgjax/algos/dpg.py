"""Deterministic policy gradient with a replayed Q critic (DDPG), continuous actions.

A deterministic actor μθ(s) acts with Gaussian exploration noise, every transition
(s, a, r, s′) goes to an on-device replay buffer (:mod:`pgjax.algos.replay`), and each
update, once the buffer holds ``learning_starts`` transitions, takes ``gradient_steps``
steps, each on a fresh uniform minibatch — an :func:`pgjax.algos.learner.off_policy`
learner, like :mod:`pgjax.algos.offpolicy_ac`, with its own losses:

- critic Q_φ(s, a), regressed on the target of the target networks φ̄, θ̄::

      y = r + γ (1 − terminated) Q_φ̄(s′, μθ̄(s′)),   L(φ) = mean ½ (Q_φ(s, a) − y)²,

  s′ the true successor (gymnax's final observation at a time-limit cut, so only
  ``terminated`` stops the bootstrap, as in :mod:`pgjax.algos.offpolicy_ac`);
- actor, the deterministic policy gradient (Silver et al. 2014, theorem 1)::

      ∇θJ ≈ mean_s ∇θμθ(s) ∇ₐQ_φ(s, a)|ₐ₌μθ(s),

  as the loss of :func:`pgjax.estimators.pathwise.deterministic_policy_gradient_loss`,
  ∇ₐQ from ``jax.grad`` of the critic (just updated), held constant;
- targets φ̄ ← τφ + (1 − τ)φ̄, θ̄ ← τθ + (1 − τ)θ̄ (Polyak averaging);

the three in that order: :func:`pgjax.algos.learner.critic_actor_step`, the step
:mod:`pgjax.algos.offpolicy_ac` takes too.

The actor (:class:`~pgjax.algos.networks.DeterministicActor`) is an MLP whose output is
squashed into the action Box by tanh, μ = c + h ⊙ tanh(x) (c, h the Box's centre and
half-width), or with ``network="linear"`` the linear policy μθ(s) = [s, 1]ᵀθ (Silver et
al. 2014's, and the optimal form on linear-quadratic problems). Its head is a
:class:`~pgjax.algos.networks.DiagonalGaussian` with mean μθ(s) and the fixed exploration
σ = ``exploration_noise`` × h (h = 1 for an unbounded Box), so acting samples
a = μθ(s) + σε, the buffer stores that action as the env received it (Pendulum-v1 and
MountainCarContinuous-v0 clip it to their Box; the critic learns Q of the action given
either way), and ``pgjax eval --deterministic`` acts with μθ(s). The Box's bounds are
read as real ones: on pgjax's LQG, whose bound (100) is nominal, the MLP squashes to
±100 and σ is 10 unless ``exploration_noise`` is set to match. The critic is
:class:`~pgjax.algos.networks.ActionValueNet`, an MLP on [s, a]. Actor and critic
share the network part's widths and activation; the optimiser part is the actor's, the
critic's Adam has its own ``critic_learning_rate`` and the same clipping.

Metrics per update: the completed episodes' ``episode_return``, ``episode_length`` and
``episodes``; ``buffer_size``; and, as means over the update's gradient steps,
``q_policy`` (mean Q_φ(s, μθ(s)) on the minibatch: what the actor ascends),
``value_loss``, ``q_mean`` (mean Q_φ(s, a) of the stored actions), ``grad_norm`` (the
actor's ‖∇θL‖) and ``critic_grad_norm`` — NaN before ``learning_starts``, when no step
is taken.

References: Silver, Lever, Heess, Degris, Wierstra & Riedmiller (2014), "Deterministic
Policy Gradient Algorithms"; Lillicrap et al. (2016), "Continuous control with deep
reinforcement learning" (DDPG: replay, target networks, exploration noise); Fujimoto,
van Hoof & Meger (2018), "Addressing Function Approximation Error in Actor-Critic
Methods" (the re-tuned DDPG whose settings the defaults follow).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from gymnax.environments import environment, spaces

import pgjax
from pgjax.algos import config, learner, networks, replay, rollout, trainer
from pgjax.estimators import pathwise


# The parts are listed last-field-first (config.py): the fields keep the places saved
# runs have them in, gamma between critic_learning_rate and tau.
@config.define(
    total_timesteps=20_000,
    num_envs=4,
    num_steps=1,
    learning_rate=1e-3,
    anneal_lr=False,
    max_grad_norm=None,
    activation="relu",
    buffer_size=100_000,
    minibatch_size=256,
    tau=0.005,
)
class DPGConfig(
    config.TargetNetworks,
    config.Discount,
    config.Replay,
    config.Rollout,
    config.Network,
    config.Optimizer,
):
    """DDPG's settings (see the module docstring). Each update takes ``num_envs ×
    num_steps`` env steps, then ``gradient_steps`` minibatch steps of ``minibatch_size``
    transitions from a buffer of the newest ``buffer_size``; ``tau`` is the Polyak step
    of both targets.

    The defaults are close to the re-tuned DDPG of Fujimoto, van Hoof & Meger (2018):
    Adam at 1e-3 for both networks, unclipped, ReLU, τ = 0.005, Gaussian exploration
    with σ = 0.1 of the half-range, one gradient step per env step — on (64, 64)
    networks, small enough for a CPU. They learn Pendulum-v1 in about 8 000 of their
    20 000 steps."""

    # σ of the exploration noise, a fraction of the Box's half-width
    exploration_noise: float = config.declare(
        0.1, config.nonnegative, static="the noise scale σ is computed in numpy, a constant"
    )


def actor_for_env(
    env: environment.Environment, env_params: environment.EnvParams, cfg: DPGConfig
) -> networks.DeterministicActor:
    """The :class:`~pgjax.algos.networks.DeterministicActor` of `cfg` for `env`'s Box
    action space."""
    space = env.action_space(env_params)
    shape = (int(np.prod(space.shape)),)
    low = np.broadcast_to(np.asarray(space.low, np.float64), shape)
    high = np.broadcast_to(np.asarray(space.high, np.float64), shape)
    half_width = np.where(np.isfinite(high - low), (high - low) / 2, 1.0)
    std = np.maximum(cfg.exploration_noise * half_width, 1e-6)  # log σ finite at σ = 0
    return networks.DeterministicActor(
        shape[0],
        tuple(low.tolist()),
        tuple(high.tolist()),
        tuple(std.tolist()),
        cfg.network,
        tuple(cfg.hidden),
        cfg.activation,
        networks.observation_ndim(env, env_params),
    )


def critic_targets(
    reward: jax.Array, terminated: jax.Array, next_q: jax.Array, gamma: float | jax.Array
) -> jax.Array:
    """y = r + γ (1 − terminated) Q̄(s′, μ̄(s′)), ``[*batch]``, under stop_gradient."""
    return jax.lax.stop_gradient(reward + gamma * (1.0 - terminated) * next_q)


class Targets(NamedTuple):
    actor: Any  # θ̄
    critic: Any  # φ̄


def make_losses(
    actor: networks.DeterministicActor, critic: networks.ActionValueNet, gamma: float
) -> tuple[Callable, Callable]:
    """``(critic_loss, actor_loss)`` on a minibatch of
    :class:`~pgjax.algos.rollout.ReplayTransition` s, in the signatures of
    :func:`pgjax.algos.learner.critic_actor_step`:

    - ``critic_loss(φ, targets, θ, batch) -> (L(φ), (mean Q_φ(s, a), y))``, y from the
      target networks alone (θ, the current actor, is not used);
    - ``actor_loss(θ, φ, batch) -> (L(θ), mean Q_φ(s, μθ(s)))``, whose θ-gradient is
      minus the deterministic policy gradient.
    """

    def critic_loss(critic_params, targets: Targets, actor_params, batch: rollout.ReplayTransition):
        del actor_params  # DDPG's target acts with the target actor θ̄
        next_action = actor.apply(targets.actor, batch.next_obs).mean
        next_q = critic.apply(targets.critic, batch.next_obs, next_action)
        y = critic_targets(batch.reward, batch.terminated, next_q, gamma)
        q = critic.apply(critic_params, batch.obs, batch.action)
        return pgjax.value_loss(q, y), (jnp.mean(q), y)

    def actor_loss(actor_params, critic_params, batch: rollout.ReplayTransition):
        obs = batch.obs
        action = actor.apply(actor_params, obs).mean  # μθ(s), [B, A]
        q_sum, dq_da = jax.value_and_grad(lambda a: jnp.sum(critic.apply(critic_params, obs, a)))(
            action
        )
        loss = pathwise.deterministic_policy_gradient_loss(action, dq_da)
        return loss, jax.lax.stop_gradient(q_sum) / obs.shape[0]

    return critic_loss, actor_loss


class DPGState(NamedTuple):
    actor_params: Any
    critic_params: Any
    targets: Targets
    actor_opt_state: Any
    critic_opt_state: Any
    buffer: replay.ReplayBuffer
    env: rollout.EnvState
    key: jax.Array


def make_train(
    cfg: DPGConfig, env: environment.Environment, env_params: environment.EnvParams
) -> trainer.Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for DDPG on `env`."""
    if not isinstance(env.action_space(env_params), spaces.Box):
        raise ValueError(
            "dpg supports continuous (Box) action spaces only, got "
            f"{type(env.action_space(env_params)).__name__}"
        )
    actor = actor_for_env(env, env_params, cfg)
    critic = networks.ActionValueNet(
        tuple(cfg.hidden), cfg.activation, networks.observation_ndim(env, env_params)
    )
    actor_tx = cfg.optimizer(cfg.num_updates * cfg.gradient_steps)
    critic_tx = config.adam(cfg.critic_learning_rate, cfg.max_grad_norm)
    critic_loss, actor_loss = make_losses(actor, critic, cfg.gamma)
    step = learner.critic_actor_step(
        critic_loss, critic_tx, actor_loss, actor_tx, tau=cfg.tau, online_of=Targets
    )

    def gradient_step(state: DPGState, batch: rollout.ReplayTransition):
        stepped = step(state, state.targets, batch)
        metrics = {
            "q_policy": stepped.actor.aux,
            "value_loss": stepped.critic.loss,
            "q_mean": stepped.critic.aux[0],
            "grad_norm": stepped.actor.grad_norm,
            "critic_grad_norm": stepped.critic.grad_norm,
        }
        return stepped.applied_to(state)._replace(targets=stepped.targets), metrics

    def init(actor_key, critic_key, env_state: rollout.EnvState, buffer, key):
        action = jnp.zeros((cfg.num_envs, actor.action_dim), jnp.float32)
        actor_params = actor.init(actor_key, env_state.obs)
        critic_params = critic.init(critic_key, env_state.obs, action)
        return DPGState(
            actor_params,
            critic_params,
            Targets(actor_params, critic_params),
            actor_tx.init(actor_params),
            critic_tx.init(critic_params),
            buffer,
            env_state,
            key,
        )

    return learner.off_policy(cfg, env, env_params, actor, init, gradient_step)
