"""Gradient estimators on any gymnax environment, for a large-sample reference.

Where no exact MDP exists (CartPole-v1, …) the reference gradient is the mean of very
many samples (Ilyas et al. 2020, "A Closer Look at Deep Policy Gradients": the cosine
similarity of n-sample estimates to a gradient from millions of samples, as n grows).
A :class:`SampledProblem` is an environment with one of pgjax's actor-critic networks
(:func:`pgjax.algos.networks.for_env`) at given parameters θ; an estimate from n
state-action samples is a rollout of ``num_envs`` vmapped environments for n/num_envs
steps (gymnax auto-resets, truncation-correct bootstraps from the critic at time
limits and at the rollout's end), and the gradient of the surrogate

    L(θ) = (1/n) Σₜ sg(wₜ) log πθ(aₜ|sₜ)   (pgjax.policy_gradient_loss, sign flipped)

with respect to the policy's parameters, for the weights wₜ of each estimator:

=====================  ==========================================================
``reward_to_go``       Gₜ, bootstrapped from V at cuts
``gae(λ)``             GAE(γ, λ) with the network's V (λ = 0: the TD(0) δ)
``n_step(k)``          k-step advantages with the network's V
``normalized_gae``     GAE(γ, 0.95) standardised over the batch (as PPO uses it)
=====================  ==========================================================

All of them share one rollout per repeat (a :class:`~pgjax.variance.Family`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

import pgjax
from pgjax.algos import networks, rollout
from pgjax.variance._statistics import Family


class SampledProblem(NamedTuple):
    env: Any
    env_params: Any
    model: Any  # a flax actor-critic: obs -> (head, value)
    gamma: float
    num_envs: int


def sampled_problem(name: str, *, network: str = "mlp", hidden=(64, 64), gamma: float = 0.99,
                    num_envs: int = 16, **overrides) -> SampledProblem:
    env, env_params = pgjax.envs.make(name, **overrides)
    action_dim, discrete = networks.action_space_of(env, env_params)
    model = (networks.LinearActorCritic(action_dim, discrete) if network == "linear"
             else networks.MLPActorCritic(action_dim, discrete, tuple(hidden)))
    return SampledProblem(env, env_params, model, gamma, num_envs)


def init_params(problem: SampledProblem, key) -> Any:
    """Network parameters as flax initialises them (a random, untrained policy)."""
    obs = jnp.zeros(problem.env.observation_space(problem.env_params).shape)
    return problem.model.init(key, obs)


def _rules(n_steps, lambdas) -> dict:
    def gae(lam):
        return lambda tr, g: pgjax.gae(tr.reward, tr.value, tr.next_value, tr.terminated,
                                       tr.truncated, g, lam)

    def n_step(k):
        return lambda tr, g: pgjax.n_step_advantages(tr.reward, tr.value, tr.next_value,
                                                     tr.terminated, tr.truncated, g, k)

    return {
        "reward_to_go": lambda tr, g: pgjax.discounted_returns(
            tr.reward, tr.terminated, tr.truncated, g, tr.next_value),
        **{f"gae({lam:g})": gae(lam) for lam in lambdas},
        **{f"n_step({k})": n_step(k) for k in n_steps},
        "normalized_gae": lambda tr, g: pgjax.normalize_advantages(gae(0.95)(tr, g)),
    }


def names(n_steps=(1, 8), lambdas=(0.0, 0.95, 1.0)) -> list[str]:
    return list(_rules(n_steps, lambdas))


def estimators(problem: SampledProblem, chosen=None, *, n_steps=(1, 8),
               lambdas=(0.0, 0.95, 1.0)) -> dict:
    """``{"sampled": Family}`` of the `chosen` estimators (default all of :func:`names`).

    An estimate from n samples takes n // num_envs steps of each of the `num_envs`
    environments (n must be a multiple of num_envs), from freshly reset environments.
    """
    rules = _rules(n_steps, lambdas)
    chosen = list(rules) if chosen is None else list(chosen)
    unknown = [name for name in chosen if name not in rules]
    if unknown:
        raise ValueError(f"estimators: unknown {unknown}; choose from {list(rules)}")
    rules = {name: rules[name] for name in chosen}

    def estimate(key, params, n):
        if n % problem.num_envs:
            raise ValueError(f"the number of samples must be a multiple of num_envs = "
                             f"{problem.num_envs}, got {n}")
        reset_key, rollout_key = jax.random.split(key)
        start = rollout.reset(reset_key, problem.env, problem.env_params, problem.num_envs)
        run = rollout.make_rollout(problem.env, problem.env_params, problem.model.apply,
                                   n // problem.num_envs)
        _, tr, _ = run(params, start, rollout_key)

        def surrogate(p, weights):
            head, _ = problem.model.apply(p, tr.obs)
            return -pgjax.policy_gradient_loss(networks.log_prob(head, tr.action), weights)

        return {name: jax.grad(surrogate)(params, rule(tr, problem.gamma))
                for name, rule in rules.items()}

    return {"sampled": Family(estimate, tuple(chosen))}
