"""Trust region policy optimisation, TRPO (Schulman et al. 2015), as one compiled loop.

Each update: a rollout of ``num_steps`` steps in ``num_envs`` vmapped environments
(truncation-correct bootstraps), GAE(γ, λ) advantages Âₜ (normalised), then one policy
step that maximises the importance-sampled surrogate inside a KL trust region, ::

    max_θ'  L(θ') = mean_t[πθ'(aₜ|sₜ)/πθ(aₜ|sₜ) Âₜ] + c_H · mean_t H[πθ'(·|sₜ)]
    s.t.    KL(θ, θ') = mean_t KL(πθ(·|sₜ) ‖ πθ'(·|sₜ)) ≤ δ,

solved by :func:`pgjax.trpo_step`: the natural-gradient direction (F + λI)⁻¹∇L by
conjugate gradient on Fisher-vector products (the Hessian-vector products of the mean
KL at θ' = θ), scaled to the model's boundary ½ΔᵀFΔ = δ, then a backtracking line
search that accepts the first candidate with KL ≤ δ and L(θ') > L(θ). The critic V_φ
is then fitted by ``value_epochs`` Adam epochs of ½(V_φ(sₜ) − (Âₜ + V(sₜ)))² over
``value_minibatches`` shuffled minibatches.

Policy and critic are the two roles of one :class:`~pgjax.algos.networks.ActorCritic`
(separate torsos): the TRPO step sees only the policy's parameters
(:class:`~pgjax.algos.networks.ActorCriticParams`), and the critic's Adam is an
``optax.multi_transform`` that leaves the policy's untouched. The KL
is the closed form of :func:`kl_divergence`: for categorical heads Σₐ p(a)(log p(a) − log q(a)),
for diagonal Gaussians Σₖ [log σ′ₖ − log σₖ + (σₖ² + (μₖ − μ′ₖ)²) / (2σ′ₖ²) − ½].

Reference: Schulman, Levine, Moritz, Jordan & Abbeel (2015), "Trust Region Policy
Optimization", §6 and appendix C; Schulman et al. (2016), "High-Dimensional Continuous
Control Using Generalized Advantage Estimation" (GAE with TRPO; λ = 0.97).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple, cast

import jax
import jax.numpy as jnp
import optax

import pgjax
from pgjax.algos import config, learner, networks, rollout
from pgjax.algos.trainer import Trainer

if TYPE_CHECKING:
    from gymnax.environments import environment


@config.define(
    num_envs=8,
    num_steps=256,
    learning_rate=1e-3,
    anneal_lr=False,
    gae_lambda=0.97,
    ent_coef=0.0,
    max_grad_norm=1.0,
)
class TRPOConfig(
    config.Rollout, config.Network, config.Optimizer, config.Discounting, config.LossWeights
):
    """TRPO's settings. The optimiser part is the critic's Adam; ``vf_coef`` is unused
    (the critic has its own optimiser), and there is no shared torso: a critic step would
    move the policy outside the trust region."""

    max_kl: float = config.declare(0.01, config.positive)
    damping: float = config.declare(0.1, config.nonnegative)
    cg_iters: int = config.declare(10, config.positive_int)
    backtrack_ratio: float = config.declare(0.8, config.open_interval(0, 1))
    line_search_steps: int = config.declare(10, config.positive_int)
    value_epochs: int = config.declare(5, config.positive_int)
    value_minibatches: int = config.declare(4, config.positive_int)

    shared_torso = False  # read by networks.for_env; not a field

    def validate(self) -> None:
        config.require(
            self.batch_size % self.value_minibatches == 0,
            self,
            "value_minibatches",
            f"a divisor of num_envs × num_steps = {self.batch_size}",
        )


def kl_divergence(p: networks.Head, q: networks.Head) -> jax.Array:
    """KL(p ‖ q) of two heads of the same kind, ``[*batch]`` (closed form)."""
    if isinstance(p, networks.Categorical):
        q = cast(networks.Categorical, q)  # a head of p's kind
        log_p = jax.nn.log_softmax(p.logits, axis=-1)
        log_q = jax.nn.log_softmax(q.logits, axis=-1)
        return jnp.sum(jnp.exp(log_p) * (log_p - log_q), axis=-1)
    q = cast(networks.DiagonalGaussian, q)
    variance_ratio = jnp.exp(2 * (p.log_std - q.log_std))
    mean_term = jnp.square(p.mean - q.mean) * jnp.exp(-2 * q.log_std)
    return jnp.sum(q.log_std - p.log_std + 0.5 * (variance_ratio + mean_term) - 0.5, axis=-1)


class ValueBatch(NamedTuple):
    """The rows the critic is fitted on, ``[B, ...]`` (B = num_envs × num_steps, or a
    minibatch's B/M)."""

    obs: jax.Array  # sₜ, [B, *obs_shape]
    value_target: jax.Array  # Âₜ + V(sₜ), [B]


def critic_optimizer(cfg: TRPOConfig, num_updates: int) -> optax.GradientTransformation:
    """The critic's Adam on the value's parameters; the policy's are left as they are."""

    def labels(params):
        roles = networks.ActorCriticParams.of(params)
        return networks.ActorCriticParams(
            jax.tree.map(lambda _: "policy", roles.policy),
            jax.tree.map(lambda _: "value", roles.value),
        ).merged()

    steps = num_updates * cfg.value_epochs * cfg.value_minibatches
    return optax.multi_transform(
        {"value": cfg.optimizer(steps), "policy": optax.set_to_zero()}, labels
    )


def make_train(
    cfg: TRPOConfig, env: environment.Environment, env_params: environment.EnvParams
) -> Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for TRPO on `env`."""
    model = networks.for_env(env, env_params, cfg)
    policy = networks.policy_for_env(env, env_params, cfg.network, cfg.hidden, cfg.activation)
    tx = critic_optimizer(cfg, cfg.num_updates)

    def policy_step(params, obs, actions, advantages):
        roles = networks.ActorCriticParams.of(params)
        old_head = jax.lax.stop_gradient(policy.apply({"params": roles.policy}, obs))
        old_log_probs = networks.log_prob(old_head, actions)

        def surrogate(actor):
            head = policy.apply({"params": actor}, obs)
            ratio = jnp.exp(networks.log_prob(head, actions) - old_log_probs)
            return jnp.mean(ratio * advantages) + cfg.ent_coef * jnp.mean(networks.entropy(head))

        def mean_kl(actor):
            return jnp.mean(kl_divergence(old_head, policy.apply({"params": actor}, obs)))

        actor, info = pgjax.trpo_step(
            surrogate,
            mean_kl,
            roles.policy,
            max_kl=cfg.max_kl,
            damping=cfg.damping,
            cg_iters=cfg.cg_iters,
            backtrack_ratio=cfg.backtrack_ratio,
            line_search_steps=cfg.line_search_steps,
        )
        metrics = {
            "kl": info.kl,
            "step_fraction": info.step_fraction,
            "backtracks": info.backtracks,
            "surrogate_improvement": info.improvement,
            "expected_improvement": info.expected_improvement,
            "grad_norm": optax.tree_utils.tree_norm(jax.grad(surrogate)(roles.policy)),
            "entropy": jnp.mean(networks.entropy(old_head)),
        }
        return roles._replace(policy=actor).merged(), metrics

    def value_loss(params, batch: ValueBatch):
        return pgjax.value_loss(model.apply(params, batch.obs)[1], batch.value_target), None

    value_step = learner.gradient_step(value_loss, tx)

    def learn(state: learner.LearnerState, batch: rollout.Batch, critic_key):
        tr = batch.transitions
        advantages = pgjax.gae(
            tr.reward,
            tr.value,
            tr.next_value,
            terminated=tr.terminated,
            truncated=tr.truncated,
            gamma=cfg.gamma,
            lambda_=cfg.gae_lambda,
        )
        targets = advantages + tr.value
        if cfg.normalize_advantages:
            advantages = pgjax.normalize_advantages(advantages)
        obs, actions, advantages, targets = jax.tree.map(
            lambda x: x.reshape((cfg.batch_size,) + x.shape[2:]),
            (tr.obs, tr.action, advantages, targets),
        )
        params, policy_metrics = policy_step(state.params, obs, actions, advantages)
        params, opt_state, info = learner.shuffled_epochs(
            value_step,
            params,
            state.opt_state,
            ValueBatch(obs, targets),
            critic_key,
            epochs=cfg.value_epochs,
            num_minibatches=cfg.value_minibatches,
        )
        return (
            params,
            opt_state,
            state.carry,
            {**policy_metrics, "value_loss": jnp.mean(info["loss"])},
        )

    sampler = rollout.continuing(env, env_params, model.apply, cfg.num_envs, cfg.num_steps)
    return learner.on_policy(
        env, env_params, model, tx, sampler, learn, num_updates=cfg.num_updates, learn_keys=1
    )
