"""REINFORCE (Williams 1992) and vanilla policy gradient with a least-squares baseline.

Each update samples ``num_envs`` fresh episodes, run whole (:func:`rollout.make_episode_rollout`:
to the env's time limit, or to ``max_episode_steps`` if smaller, where a still running
episode is cut), and takes one Adam step on the Monte-Carlo policy gradient::

    ∇θJ ≈ (1/Σᵢ Tᵢ) Σᵢ Σₜ wₜ ∇θ log πθ(aₜⁱ|sₜⁱ) (Gₜⁱ − b(sₜⁱ)),

the mean over the valid steps of all episodes, with

- ``returns="reward_to_go"``: Gₜ = Σₖ₌ₜ γᵏ⁻ᵗ rₖ (causality), or ``"episode"``: the whole
  return R(τ) for every step (∇log p(τ) R(τ), Silver, UCL RL course (2015), lecture 7
  "Policy Gradient");
- ``discount_weighting``: wₜ = γᵗ, Sutton & Barto's episodic REINFORCE (13.3), unbiased for
  the discounted start-state objective J₁; otherwise wₜ = 1 (the usual practice);
- ``baseline``: b = 0 (``"none"``); the batch's mean return (``"mean"``); the critic head
  V(s) (``"learned"``), trained on the same batch by ½(V(sₜ) − Gₜ)², the policy term using
  V under stop_gradient (REINFORCE with baseline, Sutton & Barto 13.4); or
  ``"least_squares"``: b(s) = ψ(s, t)ᵀw re-fitted in closed form every iteration, the
  "vanilla policy gradient" of the Berkeley/Abbeel lectures (Duan et al. 2016's linear
  feature baseline).

The least-squares baseline uses ψ(s, t) = [s, s², τ, τ², τ³, 1] with τ = t / T (T the
rollout length): s² lets a linear fit express values that depend on ``|s|`` (CartPole's
value is symmetric in the pole angle), and the cubic in τ the shape of the return-to-go
over a finite horizon (≈ (1 − γ^(T−t))/(1 − γ) for a policy that survives), which no
function of s alone can. Each iteration computes Âₜ = Gₜ − ψₜᵀw with the previous
iteration's w — independent of this batch's actions, so the estimate stays unbiased —
and then re-fits w to this batch by the ridge-regularised normal equations over the
valid steps, (ΨᵀMΨ/n + λI) w = ΨᵀMG/n (M the mask, n = Σ M, λ = ``ridge``).

Optional advantage normalisation (over the valid steps) and an entropy bonus −c_H·H[π]
complete the loss. ``steps_per_update`` is num_envs × rollout length, the simulated
steps: the steps an env takes after its episode ended are simulated and masked out of
every estimate; the metric ``transitions`` counts the real ones of each update.

References: Williams (1992); Sutton & Barto (2018), 13.3–13.4; Abbeel / Berkeley CS 294
lectures, "Vanilla Policy Gradient Algorithm with Baseline"; Duan, Chen, Houthooft,
Schulman & Abbeel (2016), "Benchmarking Deep RL for Continuous Control" (rllab's
LinearFeatureBaseline).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

import pgjax
from pgjax._batching import unbatched_under_vmap
from pgjax._typing import PyTree
from pgjax.algos import config, learner, networks, rollout
from pgjax.algos.trainer import Trainer

if TYPE_CHECKING:
    from gymnax.environments import environment

RETURNS = ("reward_to_go", "episode")
BASELINES = ("none", "mean", "learned", "least_squares")


@config.define(
    learning_rate=3e-3,
    anneal_lr=False,
    max_grad_norm=None,
    normalize_advantages=False,
    ent_coef=0.0,
)
class ReinforceConfig(
    config.Episodes, config.ActorCriticNetwork, config.Optimizer, config.LossWeights
):
    """REINFORCE's settings (see the module docstring): 8 whole episodes an update, Adam
    at 3e-3, reward-to-go, the learned baseline, no clipping. The rollout length is the
    env's time limit (capped by ``max_episode_steps``), so :func:`make_train` checks the
    budget once the env is known."""

    gamma: float = config.declare(0.99, config.unit_interval)
    returns: str = config.declare("reward_to_go", config.one_of(*RETURNS))
    discount_weighting: bool = config.declare(False, config.boolean)
    baseline: str = config.declare("learned", config.one_of(*BASELINES))
    ridge: float = config.declare(1e-3, config.nonnegative)  # λ of the least-squares baseline


def baseline_features(obs: jax.Array) -> jax.Array:
    """ψ(s, t) = [s, s², τ, τ², τ³, 1] with τ = t / T, for time-major obs ``[T, N, ...]``."""
    steps = obs.shape[0]
    s = obs.reshape(obs.shape[:2] + (-1,)).astype(jnp.float32)
    tau = jnp.broadcast_to(
        (jnp.arange(steps, dtype=jnp.float32) / steps)[:, None, None], s.shape[:2] + (1,)
    )
    return jnp.concatenate([s, s**2, tau, tau**2, tau**3, jnp.ones_like(tau)], axis=-1)


def fit_least_squares_baseline(
    features: jax.Array, returns: jax.Array, mask: jax.Array, ridge: float
) -> jax.Array:
    """w = argmin Σₜ mₜ(ψₜᵀw − Gₜ)²/n + λ‖w‖², n = Σₜ mₜ, by the normal equations.

    `features` ``[*batch, K]``, `returns` and `mask` ``[*batch]``; returns w, ``[K]``.
    """
    weight = mask.astype(features.dtype)
    count = jnp.maximum(jnp.sum(weight), 1.0)
    weighted = features * weight[..., None]
    gram = jnp.einsum("...k,...l->kl", weighted, features) / count
    moment = jnp.einsum("...k,...->k", weighted, returns) / count
    regularised = gram + ridge * jnp.eye(features.shape[-1], dtype=features.dtype)
    # solved per seed under vmap: a batched LAPACK Cholesky can deadlock XLA:CPU
    # (pgjax/_batching.py); the fit is not differentiated
    return unbatched_under_vmap(_solve_positive_definite)(regularised, moment)


def _solve_positive_definite(matrix: jax.Array, vector: jax.Array) -> jax.Array:
    return jax.scipy.linalg.solve(matrix, vector, assume_a="pos")


def returns_of(config: ReinforceConfig, tr: rollout.Transition) -> jax.Array:
    """Gₜ (``"reward_to_go"``) or R(τ) (``"episode"``), plain Monte-Carlo, ``[T, N]``."""
    estimator = (
        pgjax.discounted_returns if config.returns == "reward_to_go" else pgjax.episode_returns
    )
    return estimator(
        tr.reward, terminated=tr.terminated, truncated=tr.truncated, gamma=config.gamma
    )


def policy_weights(
    config: ReinforceConfig, tr: rollout.Transition, mask: jax.Array, advantages: jax.Array
) -> jax.Array:
    """Ψₜ of the policy term: the advantages (normalised over `mask` if asked), × γᵗ if asked."""
    weights = (
        pgjax.normalize_advantages(advantages, mask=mask)
        if config.normalize_advantages
        else advantages
    )
    if config.discount_weighting:
        weights = weights * pgjax.discount_weights(
            terminated=tr.terminated, truncated=tr.truncated, gamma=config.gamma
        )
    return weights


def baseline_of(
    cfg: ReinforceConfig,
    tr: rollout.Transition,
    mask: jax.Array,
    returns: jax.Array,
    weights: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """``(b, w')``: the baseline of every step, and the least-squares weights refitted to
    this batch (the incoming `weights` for the other baselines)."""
    if cfg.baseline == "least_squares":
        features = baseline_features(tr.obs)
        return features @ weights, fit_least_squares_baseline(features, returns, mask, cfg.ridge)
    if cfg.baseline == "learned":
        return tr.value, weights  # V(sₜ) of the current parameters, a constant here
    if cfg.baseline == "mean":
        return pgjax.mean_baseline(returns, mask=mask), weights
    return jnp.zeros_like(returns), weights


def loss(
    model: networks.ActorCritic,
    cfg: ReinforceConfig,
    params: PyTree,
    tr: rollout.Transition,
    mask: jax.Array,
    weights: jax.Array,
    returns: jax.Array,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """−mean over `mask` of Ψₜ log π(aₜ|sₜ) − c_H · H (+ c_v · L_V with the learned
    baseline, regressed on `returns`): ``(loss, info)``."""
    head, value = model.apply(params, tr.obs)
    log_probs = networks.log_prob(head, tr.action)
    policy_loss = pgjax.policy_gradient_loss(log_probs, weights, mask=mask)
    entropy = pgjax.masked_mean(networks.entropy(head), mask=mask)
    total = policy_loss - cfg.ent_coef * entropy
    info = {"policy_loss": policy_loss, "entropy": entropy}
    if cfg.baseline == "learned":
        info["value_loss"] = pgjax.value_loss(value, returns, mask=mask)
        total = total + cfg.vf_coef * info["value_loss"]
    return total, info


def make_train(
    cfg: ReinforceConfig, env: environment.Environment, env_params: environment.EnvParams
) -> Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for REINFORCE / vanilla PG on `env`."""
    num_steps = rollout.max_episode_steps(env_params, cfg.max_episode_steps)
    batch_size = cfg.num_envs * num_steps
    config.require(
        cfg.total_timesteps >= batch_size,
        cfg,
        "total_timesteps",
        f"at least one batch of episodes, num_envs × rollout length = {batch_size}",
    )
    num_updates = cfg.total_timesteps // batch_size
    model = networks.for_env(env, env_params, cfg)
    tx = cfg.optimizer(num_updates)
    step = learner.gradient_step(lambda params, *batch: loss(model, cfg, params, *batch), tx)
    obs_shape = env.observation_space(env_params).shape
    num_features = baseline_features(jnp.zeros((1, 1) + obs_shape)).shape[-1]

    def learn(state: learner.LearnerState, batch: rollout.Batch):
        tr, mask = batch.transitions, batch.mask
        assert mask is not None  # the episode sampler always masks
        returns = returns_of(cfg, tr)
        baseline, baseline_weights = baseline_of(cfg, tr, mask, returns, state.carry)
        advantages = returns - baseline
        weights = policy_weights(cfg, tr, mask, advantages)
        stepped = step(state.params, state.opt_state, tr, mask, weights, returns)
        metrics = {
            **stepped.metrics(),
            "baseline_mse": pgjax.masked_mean(jnp.square(advantages), mask=mask),
            "transitions": jnp.sum(mask).astype(jnp.float32),
        }
        return stepped.params, stepped.opt_state, baseline_weights, metrics

    sampler = rollout.episodes(env, env_params, model.apply, cfg.num_envs, num_steps)
    return learner.on_policy(
        env,
        env_params,
        model,
        tx,
        sampler,
        learn,
        num_updates=num_updates,
        init_carry=lambda params: jnp.zeros(num_features),
    )
