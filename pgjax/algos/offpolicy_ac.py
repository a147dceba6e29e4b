"""Off-policy actor-critic with an on-device replay buffer (discrete actions).

The off-policy actor-critic of "Reinforcement Learning: Theories & Applications",
lecture 5 "Policy Gradient" ("The off-policy AC"): act with the current policy, store
every transition (s, a, r, s′) in a buffer 𝓡, and learn from minibatches of old
transitions drawn from it. It is an :func:`pgjax.algos.learner.off_policy` learner: each
update collects ``num_envs × num_steps`` transitions, adds them to a
:mod:`pgjax.algos.replay` buffer, then takes ``gradient_steps`` steps, each on a fresh
uniform minibatch:

- critic: a Q network Q_φ(s, ·) with one output per action, regressed on the expected
  SARSA target (a′ integrated out under the current policy, not sampled)::

      y = r + γ (1 − terminated) Σₐ′ πθ(a′|s′) Q_φ̄(s′, a′),
      L(φ) = mean ½ (Q_φ(s, a) − y)²,

  with a target network φ̄ ← τφ + (1 − τ)φ̄ (Polyak averaging) after every step. s′ is
  the true successor: at a time-limit cut it is gymnax's final observation, not the
  auto-reset one, and only ``terminated`` stops the bootstrap.
- actor, ``actor_update="expected"``: maximise, over the buffer's states s, ::

      J(θ) = mean_s [Σₐ πθ(a|s) Q_φ(s, a) + c_H H(πθ(·|s))],
      ∇θJ = mean_s Σₐ ∇θπθ(a|s) Q_φ(s, a) + c_H ∇θH,

  the all-actions gradient: the action is integrated out, so no importance weight is
  needed for it (the states still come from old policies' visitation, the usual
  off-policy approximation of Degris et al. 2012).
- actor, ``actor_update="importance"``: the sampled-action form on the stored action and
  its behavior log-probability log β(a|s) (recorded when it was taken), ::

      ∇θJ ≈ mean ρ̄ ∇θ log πθ(a|s) (Q_φ(s, a) − Σₐ′ πθ(a′|s) Q_φ(s, a′)) + c_H ∇θH,
      ρ̄ = min(ρ_max, πθ(a|s) / β(a|s)),

  the off-policy actor-critic gradient of Degris, White & Sutton (2012) with the
  truncated ratio of ACER/V-trace (``max_ratio``), and the policy's value as baseline.

Each step is the critic's, then the actor's at the stepped critic, then the target's:
:func:`pgjax.algos.learner.critic_actor_step`, :mod:`pgjax.algos.dpg`'s step too. No
gradient step is taken until the buffer holds ``learning_starts`` transitions; the
losses of those updates are NaN (no value, like the return of an update in which no
episode ended). Continuous action spaces are not supported (Σₐ′ needs a finite action
set). References: the lecture above; Degris, White & Sutton (2012), "Off-Policy
Actor-Critic"; Lillicrap et al. (2016) for Polyak-averaged target networks; van Seijen
et al. (2009) for expected SARSA.
"""

from __future__ import annotations

from typing import Any, NamedTuple, cast

import jax
import jax.numpy as jnp
from gymnax.environments import environment, spaces

import pgjax
from pgjax.algos import config, learner, networks, replay, rollout, trainer


# The parts are listed last-field-first (config.py): the fields keep the places saved
# runs have them in, gamma between critic_learning_rate and tau.
@config.define(
    total_timesteps=200_000, num_steps=4, learning_rate=3e-4, anneal_lr=False, max_grad_norm=10.0
)
class OffPolicyACConfig(
    config.TargetNetworks,
    config.Discount,
    config.Replay,
    config.Rollout,
    config.Network,
    config.Optimizer,
):
    """Settings of the off-policy actor-critic (validated on creation).

    Each update takes ``num_envs × num_steps`` env steps, then ``gradient_steps``
    minibatch steps of ``minibatch_size`` transitions from a buffer of the newest
    ``buffer_size``. The optimiser part is the actor's; the critic's Adam has its own
    ``critic_learning_rate`` and the same clipping. ``tau`` is the Polyak step of the
    target critic.
    """

    ent_coef: float = config.declare(0.0, config.nonnegative)
    actor_update: str = config.declare("expected", config.one_of("expected", "importance"))
    max_ratio: float = config.declare(10.0, config.positive)  # ρ_max of "importance"


class OffPolicyACState(NamedTuple):
    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    actor_opt_state: Any
    critic_opt_state: Any
    buffer: replay.ReplayBuffer
    env: rollout.EnvState
    key: jax.Array


def expected_sarsa_targets(
    reward: jax.Array,
    terminated: jax.Array,
    next_logits: jax.Array,
    next_q: jax.Array,
    gamma: float | jax.Array,
) -> jax.Array:
    """y = r + γ (1 − terminated) Σₐ′ π(a′ | s′) Q(s′, a′), ``[*batch]``, under stop_gradient.

    `next_logits` and `next_q` are ``[*batch, A]``: the policy's logits and the target
    critic's action values at the true successor s′.
    """
    next_value = jnp.sum(jax.nn.softmax(next_logits) * next_q, axis=-1)
    return jax.lax.stop_gradient(reward + gamma * (1.0 - terminated) * next_value)


def make_train(
    cfg: OffPolicyACConfig, env: environment.Environment, env_params: environment.EnvParams
) -> trainer.Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for the off-policy actor-critic on `env`."""
    space = env.action_space(env_params)
    if not isinstance(space, spaces.Discrete):
        raise ValueError(
            "offpolicy_ac supports discrete action spaces only (the critic has "
            f"one output per action), got {type(space).__name__}"
        )
    actor = networks.policy_for_env(env, env_params, cfg.network, cfg.hidden, cfg.activation)
    critic = networks.QNetwork(
        space.n, tuple(cfg.hidden), cfg.activation, networks.observation_ndim(env, env_params)
    )
    actor_tx = cfg.optimizer(cfg.num_updates * cfg.gradient_steps)
    critic_tx = config.adam(cfg.critic_learning_rate, cfg.max_grad_norm)

    def critic_loss(critic_params, target_params, actor_params, batch: rollout.ReplayTransition):
        next_logits = cast(networks.Categorical, actor.apply(actor_params, batch.next_obs)).logits
        next_q = critic.apply(target_params, batch.next_obs)
        targets = expected_sarsa_targets(
            batch.reward, batch.terminated, next_logits, next_q, cfg.gamma
        )
        q = critic.apply(critic_params, batch.obs)
        q_taken = jnp.take_along_axis(q, batch.action[:, None], axis=-1)[:, 0]
        return pgjax.value_loss(q_taken, targets), jnp.mean(q_taken)

    def actor_loss(actor_params, critic_params, batch: rollout.ReplayTransition):
        head = cast(networks.Categorical, actor.apply(actor_params, batch.obs))  # Discrete
        q = jax.lax.stop_gradient(critic.apply(critic_params, batch.obs))
        probs = jax.nn.softmax(head.logits)
        entropy = jnp.mean(networks.entropy(head))
        if cfg.actor_update == "expected":
            policy_loss = -jnp.mean(jnp.sum(probs * q, axis=-1))
        else:
            log_probs = networks.log_prob(head, batch.action)
            ratios = pgjax.truncated_ratios(log_probs, batch.log_prob, rho_bar=cfg.max_ratio).rhos
            q_taken = jnp.take_along_axis(q, batch.action[:, None], axis=-1)[:, 0]
            advantages = q_taken - jnp.sum(jax.lax.stop_gradient(probs) * q, axis=-1)
            policy_loss = pgjax.policy_gradient_loss(log_probs, ratios * advantages)
        return policy_loss - cfg.ent_coef * entropy, (policy_loss, entropy)

    step = learner.critic_actor_step(
        critic_loss,
        critic_tx,
        actor_loss,
        actor_tx,
        tau=cfg.tau,
        online_of=lambda actor, critic: critic,
    )

    def gradient_step(state: OffPolicyACState, batch: rollout.ReplayTransition):
        stepped = step(state, state.target_critic_params, batch)
        policy_loss, entropy = stepped.actor.aux
        metrics = {
            "policy_loss": policy_loss,
            "value_loss": stepped.critic.loss,
            "entropy": entropy,
            "q_mean": stepped.critic.aux,
            "grad_norm": stepped.actor.grad_norm,
            "critic_grad_norm": stepped.critic.grad_norm,
        }
        return stepped.applied_to(state)._replace(target_critic_params=stepped.targets), metrics

    def init(actor_key, critic_key, env_state: rollout.EnvState, buffer, key):
        actor_params = actor.init(actor_key, env_state.obs)
        critic_params = critic.init(critic_key, env_state.obs)
        return OffPolicyACState(
            actor_params,
            critic_params,
            critic_params,
            actor_tx.init(actor_params),
            critic_tx.init(critic_params),
            buffer,
            env_state,
            key,
        )

    return learner.off_policy(cfg, env, env_params, actor, init, gradient_step)
