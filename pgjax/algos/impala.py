"""IMPALA (Espeholt et al. 2018): actors behind the learner, corrected by V-trace.

Actors act with parameters some updates old; the learner differentiates at its *current*
parameters and corrects for the gap with V-trace. The actors are simulated exactly as
:mod:`pgjax.algos.a3c` simulates its workers: ``num_workers`` workers, each with its own
``num_envs`` environments, take turns (worker w = u mod W at update u), and the worker of
update u acts with θ_{u−k}, k = min(u, staleness), from the same ring buffer of parameter
versions (:func:`~pgjax.algos.a3c.push_version`, :func:`~pgjax.algos.a3c.stale_version`).
Unlike A3C, which differentiates at θ_{u−k}, the learner takes the gradient at θ_u on that
worker's rollout (xₛ, aₛ, rₛ, xₛ₊₁) of the behaviour policy μ = π_{θ_{u−k}}::

    wₛ = π_θu(aₛ|xₛ) / μ(aₛ|xₛ)     (log π recomputed; log μ as the actor stored it)
    vₛ, Aₛ = pgjax.vtrace_advantages(log π_θu, log μ, r, V_θu(x), V_θu(x′); ρ̄, c̄, ρ̄_pg, λ)
    L = −mean_s Aₛ log π_θ(aₛ|xₛ) + c_v · mean_s ½(V_θ(xₛ) − vₛ)² − c_H · H[π_θ],
    θ_{u+1} = θ_u + Adam(∇θ L at θ_u),

with vₛ the V-trace target (traces cₛ = λ min(c̄, wₛ), TD errors weighted by min(ρ̄, wₛ)),
Aₛ = min(ρ̄_pg, wₛ)(rₛ + γ v̂ₛ₊₁ − V(xₛ)) its policy-gradient advantage (Espeholt et al.,
section 4), both under stop_gradient (Aₛ normalised over the batch when
``normalize_advantages``, as A2C's advantages are); V_θu(x′) is the current critic at
the true successor (gymnax's final observation at a time-limit cut), and terminations
and cuts are apart.
``correction="none"`` is the same loop without the correction: A2C's loss and its GAE or
n-step advantages (:mod:`pgjax.algos.a2c`) at θ_u, with the current critic's values, on
the stale actors' data and no ratios. At ``staleness=0`` every ratio is 1 and V-trace's
Aₛ and vₛ − V(xₛ) are GAE(γ, λ)'s advantages, so the two corrections give the same step.

The config adds V-trace's ρ̄ (``rho_bar``), c̄ (``c_bar``) and the policy gradient's ρ̄_pg
(``pg_rho_bar``) to A3C's; λ of the traces is ``gae_lambda``, the λ the uncorrected loop's
GAE uses, so the two loops compare at one λ. The metrics add the mean importance ratio
w̄ (``importance_ratio``; its expectation under μ is 1 whatever the gap), the fraction of
steps with wₛ > ρ̄ (``rho_clipped``), KL(μ ‖ π_θu) estimated as mean (wₛ − 1 − log wₛ),
unbiased and never negative (``behaviour_kl``; Schulman 2020, "Approximating KL
Divergence", k3), the staleness k and the worker, whatever the correction (under
``"none"`` they measure the gap it leaves uncorrected).

Reference: Espeholt et al. (2018), "IMPALA: Scalable Distributed Deep-RL with Importance
Weighted Actor-Learner Architectures", sections 3-4 (the paper's actors send whole
trajectories through a queue; here the lag is a fixed number of updates).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp

import pgjax
from pgjax._typing import PyTree
from pgjax.algos import a2c, a3c, config, learner, networks, rollout
from pgjax.algos.trainer import Trainer

if TYPE_CHECKING:
    from gymnax.environments import environment

CORRECTIONS = ("vtrace", "none")


@config.define()
class IMPALAConfig(a3c.A3CConfig):
    """A3C's settings plus the correction, V-trace's ρ̄, c̄ and the policy gradient's ρ̄_pg;
    ``gae_lambda`` is the traces' λ."""

    correction: str = config.declare("vtrace", config.one_of(*CORRECTIONS))
    rho_bar: float = config.declare(1.0, config.positive)
    c_bar: float = config.declare(1.0, config.positive)
    pg_rho_bar: float = config.declare(1.0, config.positive)

    def validate(self) -> None:
        if self.correction == "vtrace":
            config.require(
                self.advantage == "gae",
                self,
                "advantage",
                "'gae' under correction='vtrace' (V-trace's traces are λ-weighted; "
                "n-step advantages are for correction='none')",
            )


class LearnerInputs(NamedTuple):
    """What the learner builds from one worker's rollout at the current θ_u."""

    log_probs: jax.Array  # log π_θu(aₛ|xₛ), [T, N]
    values: jax.Array  # V_θu(xₛ)
    next_values: jax.Array  # V_θu(xₛ₊₁) of the true successor
    advantages: jax.Array  # the policy gradient's weights
    value_targets: jax.Array  # the critic's targets


def learner_inputs(
    model: networks.ActorCritic, cfg: IMPALAConfig, params: PyTree, tr: rollout.Transition
) -> LearnerInputs:
    """The learner's inputs at θ = `params` for one worker's rollout `tr`.

    Args:
      model: the loop's actor-critic.
      cfg: the loop's config (its correction, γ, λ = ``gae_lambda``, ρ̄, c̄, ρ̄_pg).
      params: the current parameters θ_u.
      tr: the rollout, ``[T, N]``, acted by μ; ``tr.log_prob`` is log μ(aₛ|xₛ).

    Returns:
      :class:`LearnerInputs`: log π_θ(aₛ|xₛ), V_θ(xₛ), V_θ(xₛ₊₁) of the true successor,
      and under ``"vtrace"`` V-trace's policy-gradient advantages and targets vₛ; under
      ``"none"`` A2C's advantages Âₛ (GAE or n-step) of these values and Âₛ + V_θ(xₛ).
    """
    head, values = model.apply(params, tr.obs)
    _, next_values = model.apply(params, tr.next_obs)
    log_probs = networks.log_prob(head, tr.action)
    if cfg.correction == "none":
        advantages = a2c.advantages_of(cfg, tr._replace(value=values, next_value=next_values))
        return LearnerInputs(log_probs, values, next_values, advantages, advantages + values)
    corrected = pgjax.vtrace_advantages(
        log_probs,
        tr.log_prob,
        tr.reward,
        values,
        next_values,
        terminated=tr.terminated,
        truncated=tr.truncated,
        gamma=cfg.gamma,
        lambda_=cfg.gae_lambda,
        rho_bar=cfg.rho_bar,
        c_bar=cfg.c_bar,
        pg_rho_bar=cfg.pg_rho_bar,
    )
    return LearnerInputs(log_probs, values, next_values, corrected.pg_advantages, corrected.targets)


def make_train(
    cfg: IMPALAConfig, env: environment.Environment, env_params: environment.EnvParams
) -> Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for simulated IMPALA on `env`."""
    model = networks.for_env(env, env_params, cfg)
    tx = cfg.optimizer(cfg.num_updates)
    step = a2c.gradient_step(model, cfg, tx)
    actors = a3c.workers(cfg, env, env_params, model)

    def learn(state: learner.LearnerState, batch: rollout.Batch):
        tr, versions = batch.transitions, state.carry
        inputs = learner_inputs(model, cfg, state.params, tr)
        stepped = step(state.params, state.opt_state, tr, inputs.advantages, inputs.value_targets)
        log_ratio = inputs.log_probs - tr.log_prob
        ratio = jnp.exp(log_ratio)
        metrics = {
            **stepped.metrics(),
            **actors.metrics(versions),
            "importance_ratio": jnp.mean(ratio),
            "rho_clipped": jnp.mean(ratio > cfg.rho_bar),
            "behaviour_kl": jnp.mean(ratio - 1 - log_ratio),
        }
        return stepped.params, stepped.opt_state, actors.advance(versions), metrics

    return actors.trainer(env, env_params, model, tx, learn, cfg.num_updates)
