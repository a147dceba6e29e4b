"""The actor-critic family — QAC, advantage and TD actor-critic — as one loop.

Every variant follows ∇θJ ≈ mean over the batch of Ψₜ ∇θ log πθ(aₜ|sₜ) with the actor
weight Ψₜ chosen by ``actor_weight`` (Sutton et al. 1999; Silver, UCL RL course (2015),
lecture 7 "Policy Gradient": "Q Actor-Critic", "Advantage Actor-Critic", "TD Actor-
Critic"):

- ``"q"`` (QAC): Ψₜ = Q_w(sₜ, aₜ), a linear critic Q_w(s, a) = φ(s, a)ᵀw on the features
  φ(s, a) = e_a ⊗ [s, 1] of the linear :class:`~pgjax.algos.networks.PolicyNet`;
- ``"advantage"``: Ψₜ = Q_w(sₜ, aₜ) − V(sₜ), separate Q and V critics;
- ``"td_error"``: Ψₜ = yₜ − V(sₜ) with the V critic's own target yₜ, one critic only. For
  TD(0) targets this is δₜ = rₜ + γV(sₜ₊₁) − V(sₜ), an unbiased sample of A^π(sₜ, aₜ)
  when V = V^π; for k-step targets the k-step advantage, for Monte-Carlo Gₜ − V(sₜ).

The critics learn from the targets of ``critic_target`` (Silver, UCL RL course (2015),
lecture 7 "Policy Gradient": "critic at different time-scales"): ``"td0"`` yₜ = rₜ + γ
X(sₜ₊₁), ``"n_step"`` the k-step return Σᵢ<ₖ γⁱ rₜ₊ᵢ + γᵏ X(sₜ₊ₖ), ``"mc"`` the return
Gₜ of a whole episode, where X is V(s) for the V critic and Q_w(s, a') for the Q critic,
a' the action taken next (SARSA). A linear critic takes the semi-gradient step κ ← κ + β
· mean_t (yₜ − ψₜᵀκ) ψₜ (:func:`pgjax.linear_critic_update`; with these targets it is
exactly ``linear_td0_update`` / ``linear_n_step_update`` / ``linear_mc_update``). The
course notes' Algorithm 3 ("Simple QAC") writes w ← w − βδψ; the TD step that reduces
the error is w ← w + βδφ, as here. V is either linear, V_κ(s) = [s, 1]ᵀκ
(``value_critic="linear"``), or the network's value head regressed on yₜ by the actor's
optimiser (``"model"``, weight ``vf_coef``).

Online (``num_steps = 1``) is the textbook one-step actor-critic: every env acts once,
then critic and actor update from that step. Batch (``num_steps > 1``) updates once from a
rollout of ``num_steps`` steps per env; with ``critic_target="mc"`` the rollout is one whole
episode per env (:func:`~pgjax.algos.rollout.make_episode_rollout`, ``num_steps`` capping
its length), so Monte-Carlo cannot be online. Actor and critics are evaluated at the
incoming parameters (the critic's update does not feed this update's actor weight). The
actor steps with Adam (``learning_rate``), the linear critics with plain SGD
(``critic_learning_rate`` β).

Truncation: at a time-limit cut every target bootstraps from the true final observation
s_final (gymnax's ``final_observation``), for Q with Q_w(s_final, a'), a' ∼ π(· | s_final)
sampled from the current policy — the action the agent would have taken there. The same
fresh sample stands in for the next action at the rollout's last step (in online mode:
every step), where the action taken next is not yet known; elsewhere a' is the action the
rollout took. A termination bootstraps nothing.

References: the UCLA course notes, week 5 "Policy Optimization I: Policy Gradient and
Actor-Critic" ("Action-Value Actor-Critic" with Algorithm 3 "Simple QAC", "Advantage
Actor-Critic", "Critic/Actors at Different Time-Scales"); Sutton & Barto (2018), 13.5;
Sutton, McAllester, Singh & Mansour (1999).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from gymnax.environments import environment, spaces

import pgjax
from pgjax.algos import config, learner, networks, rollout
from pgjax.algos.trainer import Trainer

ACTOR_WEIGHTS = ("q", "advantage", "td_error")
CRITIC_TARGETS = ("td0", "n_step", "mc")
VALUE_CRITICS = ("linear", "model")


@config.define(
    num_envs=16,
    num_steps=1,
    learning_rate=1e-3,
    anneal_lr=False,
    ent_coef=0.0,
    max_grad_norm=1.0,
    normalize_advantages=False,
    hidden=(32,),
)
class ActorCriticVariantConfig(
    config.Rollout, config.ActorCriticNetwork, config.Optimizer, config.LossWeights
):
    """Which actor weight, critic targets and update schedule (module docstring).

    ``num_steps = 1`` is online, larger is batch; with ``critic_target="mc"``
    ``num_steps`` caps the whole-episode rollout (the env's time limit if smaller).
    ``vf_coef`` weighs the value head's loss for ``value_critic="model"``; ``n`` is the k
    of ``critic_target="n_step"``. The defaults are the online TD actor-critic with a
    one-layer MLP and its V head.
    """

    gamma: float = config.declare(0.99, config.unit_interval)
    actor_weight: str = config.declare("td_error", config.one_of(*ACTOR_WEIGHTS))
    critic_target: str = config.declare("td0", config.one_of(*CRITIC_TARGETS))
    n: int = config.declare(5, config.positive_int)
    value_critic: str = config.declare("model", config.one_of(*VALUE_CRITICS))
    critic_learning_rate: float = config.declare(0.01, config.positive)

    def validate(self) -> None:
        config.require(
            not (self.online and self.critic_target == "mc"),
            self,
            "critic_target",
            "'td0' or 'n_step' online (num_steps = 1): Monte-Carlo targets need "
            "whole episodes, set num_steps to the episode length for batch MC",
        )
        config.require(
            not (self.online and self.critic_target == "n_step" and self.n > 1),
            self,
            "n",
            "1 online (num_steps = 1): a one-step rollout has no k-step "
            "returns, use batch mode (num_steps > 1)",
        )

    @property
    def online(self) -> bool:
        return self.num_steps == 1

    @property
    def uses_q(self) -> bool:
        return self.actor_weight in ("q", "advantage")

    @property
    def uses_v(self) -> bool:
        return self.actor_weight in ("advantage", "td_error")


def action_features(psi: jax.Array, actions: jax.Array, num_actions: int) -> jax.Array:
    """φ(s, a) = e_a ⊗ ψ(s), ``[*batch, (d + 1)·A]`` in the order of the linear PolicyNet's θ
    flattened: φ(s, a)ᵀw = ψ(s)ᵀ W[:, a] for W = w reshaped to ``[d + 1, A]``."""
    one_hot = jax.nn.one_hot(actions, num_actions, dtype=psi.dtype)
    return (psi[..., :, None] * one_hot[..., None, :]).reshape(psi.shape[:-1] + (-1,))


def next_actions(
    actions: jax.Array, terminated: jax.Array, truncated: jax.Array, sampled: jax.Array
) -> jax.Array:
    """a'ₜ for Q_w(sₜ₊₁, a'ₜ): the action taken at t + 1 inside an episode, else `sampled`.

    ``[T, N]``. Where the episode ends at t, aₜ₊₁ belongs to the next episode's first
    state, and at the last step it is not in the batch: there a'ₜ is `sampled`, drawn
    from π(· | sₜ₊₁) at the true successor (a termination ignores it).
    """
    done = terminated | truncated
    taken = jnp.concatenate([actions[1:], sampled[-1:]], axis=0)
    inside = jnp.concatenate([~done[:-1], jnp.zeros_like(done[-1:])], axis=0)
    return jnp.where(inside, taken, sampled)


def critic_targets(
    cfg: ActorCriticVariantConfig, tr: rollout.Transition, next_values: jax.Array
) -> jax.Array:
    """yₜ of ``cfg.critic_target`` from X(sₜ₊₁) of the true successors, ``[T, N]``."""
    if cfg.critic_target == "mc":
        return pgjax.discounted_returns(
            tr.reward,
            next_values,
            terminated=tr.terminated,
            truncated=tr.truncated,
            gamma=cfg.gamma,
        )
    n = cfg.n if cfg.critic_target == "n_step" else 1
    return pgjax.n_step_returns(
        tr.reward,
        next_values,
        terminated=tr.terminated,
        truncated=tr.truncated,
        gamma=cfg.gamma,
        n=n,
    )


def linear_v_step(
    cfg: ActorCriticVariantConfig, kappa: jax.Array, tr: rollout.Transition, mask: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The V critic's step κ ← κ + β · mean (yₜ − ψ(sₜ)ᵀκ) ψ(sₜ): ``(κ', V(sₜ), yₜ)``,
    ψ(s) = [s, 1]."""
    psi = networks.with_bias(tr.obs)
    values = psi @ kappa
    targets = critic_targets(cfg, tr, networks.with_bias(tr.next_obs) @ kappa)
    new = pgjax.linear_critic_update(
        kappa, psi, targets, step_size=cfg.critic_learning_rate, mask=mask
    )
    return new, values, targets


def linear_q_step(
    cfg: ActorCriticVariantConfig,
    w: jax.Array,
    tr: rollout.Transition,
    sampled: jax.Array,
    num_actions: int,
    mask: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The Q critic's step w ← w + β · mean (yₜ − φ(sₜ, aₜ)ᵀw) φ(sₜ, aₜ): ``(w', Q, yₜ)``.

    For TD(0), yₜ − Q_w(sₜ, aₜ) = δₜ = rₜ + γQ_w(sₜ₊₁, a'ₜ) − Q_w(sₜ, aₜ) with a'ₜ from
    :func:`next_actions` (`sampled` ∼ π(· | sₜ₊₁) where the next action is not the taken one).
    """
    phi = action_features(networks.with_bias(tr.obs), tr.action, num_actions)
    next_phi = action_features(
        networks.with_bias(tr.next_obs),
        next_actions(tr.action, tr.terminated, tr.truncated, sampled),
        num_actions,
    )
    q = phi @ w
    targets = critic_targets(cfg, tr, next_phi @ w)
    new = pgjax.linear_critic_update(w, phi, targets, step_size=cfg.critic_learning_rate, mask=mask)
    return new, q, targets


def critic_metrics(
    targets: jax.Array, estimates: jax.Array, mask: jax.Array | None, name: str
) -> dict[str, jax.Array]:
    """½ mean squared and mean absolute error of a critic (the mean of ``|δ|`` for TD(0))."""
    errors = targets - estimates
    return {
        f"{name}_critic_loss": pgjax.masked_mean(0.5 * errors**2, mask=mask),
        f"{name}_critic_abs_error": pgjax.masked_mean(jnp.abs(errors), mask=mask),
    }


def make_train(
    cfg: ActorCriticVariantConfig, env: environment.Environment, env_params: environment.EnvParams
) -> Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for the variant `cfg` names."""
    space = env.action_space(env_params)
    discrete = isinstance(space, spaces.Discrete)
    if cfg.uses_q and not discrete:
        raise ValueError(
            f"ActorCriticVariantConfig.actor_weight={cfg.actor_weight!r} needs "
            f"a Q critic on e_a ⊗ [s, 1], i.e. discrete actions, got {space}"
        )
    obs_shape = env.observation_space(env_params).shape
    linear_critic = cfg.uses_q or (cfg.uses_v and cfg.value_critic == "linear")
    if linear_critic and len(obs_shape) != 1:
        raise ValueError(f"the linear critics need flat observations, got shape {obs_shape}")
    feature_dim = obs_shape[0] + 1
    num_actions = space.n if discrete else 0
    model = networks.for_env(env, env_params, cfg)
    if cfg.critic_target == "mc":
        sampler = rollout.episodes(
            env,
            env_params,
            model.apply,
            cfg.num_envs,
            rollout.max_episode_steps(env_params, cfg.num_steps),
        )
    else:
        sampler = rollout.continuing(env, env_params, model.apply, cfg.num_envs, cfg.num_steps)
    num_updates = max(1, cfg.total_timesteps // sampler.steps_per_update)
    tx = cfg.optimizer(num_updates)

    def loss(params, tr, actor_weights, v_targets, mask):
        head, value = model.apply(params, tr.obs)
        if cfg.normalize_advantages:
            actor_weights = pgjax.normalize_advantages(actor_weights, mask=mask)
        actor_loss = pgjax.policy_gradient_loss(
            networks.log_prob(head, tr.action), actor_weights, mask=mask
        )
        entropy = pgjax.masked_mean(networks.entropy(head), mask=mask)
        total = actor_loss - cfg.ent_coef * entropy
        info = {"actor_loss": actor_loss, "entropy": entropy}
        if v_targets is not None:
            total = total + cfg.vf_coef * pgjax.value_loss(value, v_targets, mask=mask)
            info |= critic_metrics(v_targets, value, mask, "v")
        return total, info

    step = learner.gradient_step(loss, tx)

    def init_carry(params):
        critics = {}
        if cfg.uses_q:
            critics["q"] = jnp.zeros((feature_dim * num_actions,))
        if cfg.uses_v and cfg.value_critic == "linear":
            critics["v"] = jnp.zeros((feature_dim,))
        return critics

    def learn(state: learner.LearnerState, batch: rollout.Batch, action_key):
        tr = batch.transitions
        mask = jnp.ones_like(tr.terminated) if batch.mask is None else batch.mask
        critics: dict[str, jax.Array] = {}
        metrics: dict[str, jax.Array] = {}
        model_v_targets = None
        if cfg.uses_v:
            if cfg.value_critic == "linear":
                critics["v"], values, v_targets = linear_v_step(cfg, state.carry["v"], tr, mask)
                metrics |= critic_metrics(v_targets, values, mask, "v")
            else:
                values = tr.value
                v_targets = model_v_targets = critic_targets(cfg, tr, tr.next_value)
        if cfg.uses_q:
            next_head, _ = model.apply(state.params, tr.next_obs)
            sampled = networks.sample(action_key, next_head)
            critics["q"], q, q_targets = linear_q_step(
                cfg, state.carry["q"], tr, sampled, num_actions, mask
            )
            metrics |= critic_metrics(q_targets, q, mask, "q")
        if cfg.actor_weight == "q":
            actor_weights = q
        elif cfg.actor_weight == "advantage":
            actor_weights = q - values
        else:
            actor_weights = v_targets - values
        stepped = step(state.params, state.opt_state, tr, actor_weights, model_v_targets, mask)
        return stepped.params, stepped.opt_state, critics, {**stepped.metrics(), **metrics}

    return learner.on_policy(
        env,
        env_params,
        model,
        tx,
        sampler,
        learn,
        num_updates=num_updates,
        learn_keys=1,
        init_carry=init_carry,
    )
