"""Analytic policy gradient: backpropagation through a differentiable environment.

Each update resets ``num_envs`` environments and unrolls them for H steps (the env's
time limit, or ``max_episode_steps`` if smaller) through gymnax's pure transition
``env.step_env``, with a Gaussian policy reparameterized as::

    aₜ = μθ(sₜ) + σθ(sₜ) ⊙ εₜ,   εₜ ~ N(0, I),   sₜ₊₁, rₜ = f(sₜ, aₜ; ξₜ),

the noise εₜ and the env's per-step PRNG keys ξₜ drawn before the unroll and held fixed.
The return is then a differentiable function of θ, and one Adam step (after global-norm
clipping) ascends the pathwise gradient of the mean discounted return::

    ∇θJ ≈ (1/N) Σᵢ ∇θ Σₜ γᵗ rₜⁱ(θ),

computed by :func:`pgjax.estimators.pathwise.pathwise_gradient` — reverse-mode through
the policy, the rewards and the dynamics' Jacobians ∂f/∂s, ∂f/∂a. ``truncation = k``
holds the state constant every k steps, so no gradient path crosses more than k
transitions (truncated backpropagation through time; Parmas et al. 2018 and Suh et al.
2022, §3, on why the full gradient explodes over long or chaotic horizons);
``dynamics_gradient=False`` cuts ∂f/∂s and ∂r/∂s everywhere, keeping ∂f/∂a, ∂r/∂a and
the policy's own ∂μ/∂s (on Pendulum-v1, whose reward is a function of the state before
the step and of the torque, that leaves only the torque's cost). The environment must
support transition gradients (gymnax's ``with_transition_gradients()``: Pendulum-v1,
MountainCarContinuous-v0, the misc control tasks, pgjax's LQG), unless
``dynamics_gradient`` is off.

An environment that terminates inside the horizon (MountainCarContinuous-v0 at the
goal) is not reset: its later rewards are masked out, and the metric ``transitions``
counts the steps that really happened. Continuous action spaces only. Metrics per update:
``episode_return`` (the mean undiscounted return of the unrolls, each a whole episode or
its first H steps), ``discounted_return`` (the objective J), ``grad_norm`` (‖∇θJ‖
before clipping), ``policy_std`` (the mean σ), ``episode_length``, ``episodes`` and
``transitions``. ::

    trainer = make_train(APGConfig(), *pgjax.envs.make("Pendulum-v1"))
    state, metrics = jax.jit(jax.vmap(trainer))(jax.random.split(key, 4))

References: Freeman et al. (2021), "Brax — A Differentiable Physics Engine for Large
Scale Rigid Body Simulation" (its APG); Suh, Simchowitz, Zhang & Tedrake (2022), "Do
Differentiable Simulators Give Better Policy Gradients?"; Parmas, Rasmussen, Peters &
Doya (2018), "PIPPS: Flexible Model-Based Policy Search Robust to the Curse of Chaos";
Mohamed, Rosca, Figurnov & Mnih (2020), "Monte Carlo Gradient Estimation in Machine
Learning", §5 (pathwise).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple, cast

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from gymnax.environments import environment, spaces

from pgjax._typing import PyTree
from pgjax.algos import config, layout, networks, rollout, trainer
from pgjax.estimators import pathwise


@config.define(
    total_timesteps=3_200_000,
    num_envs=64,
    max_episode_steps=50,
    learning_rate=3e-3,
    anneal_lr=False,
    max_grad_norm=1.0,
)
class APGConfig(config.Episodes, config.Network, config.Optimizer):
    """APG's settings (see the module docstring). Each update unrolls ``num_envs`` fresh
    episodes for H steps, the env's time limit or ``max_episode_steps`` if smaller (the
    horizon), and takes one step of the optimiser part's Adam.

    The defaults learn Pendulum-v1's swing-up (a greedy return of about −140 over its
    200-step episodes, 1000 updates): short unrolls from random starts (H = 50) with full
    backpropagation, clipped at ‖∇‖ = 1. Over Pendulum's whole 200 steps the full
    gradient explodes (‖∇‖ ~ 10⁴) and truncated ones (``truncation`` 10–25) stay stuck
    near −1000. With H below the episode, ``episode_return`` is the return of the
    H-step unroll."""

    gamma: float = config.declare(0.99, config.unit_interval)
    truncation: int | None = config.declare(None, config.optional(config.positive_int))
    dynamics_gradient: bool = config.declare(True, config.boolean)


class APGState(NamedTuple):
    params: Any  # the PolicyNet's parameters
    opt_state: Any
    key: jax.Array


class Unroll(NamedTuple):
    """The state the policy and the transition see, every field ``[N, ...]``."""

    env_state: Any
    obs: jax.Array
    alive: jax.Array  # float 1 until the env's episode terminates, then 0
    length: jax.Array  # float: the transitions that really happened so far


def make_step(
    env: environment.Environment, env_params: environment.EnvParams
) -> Callable[[Unroll, jax.Array, jax.Array], tuple[Unroll, jax.Array]]:
    """``step(unroll, action, key) -> (unroll, reward)`` over ``[N]`` environments:
    ``env.step_env`` vmapped, rewards after a termination masked to 0 (no reset)."""
    step_envs = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))

    def step(state: Unroll, action, key):
        obs, env_state, reward, terminated, _ = step_envs(key, state.env_state, action, env_params)
        reward = state.alive * reward.astype(jnp.float32)
        alive = state.alive * (1.0 - terminated.astype(jnp.float32))
        length = state.length + state.alive
        return layout.shard_envs(Unroll(env_state, obs, alive, length)), reward

    return step


def differentiable(
    env: environment.Environment, env_params: environment.EnvParams, cfg: APGConfig
) -> environment.Environment:
    """`env` with gymnax's transition gradients on; ValueError when it has discrete actions,
    or has no differentiable transition and ``cfg.dynamics_gradient`` asks for one."""
    if isinstance(env.action_space(env_params), spaces.Discrete):
        raise ValueError(
            "apg supports continuous action spaces only (the action is "
            "reparameterized), got a Discrete one"
        )
    if env.supports_transition_gradients:
        return env.with_transition_gradients()
    if cfg.dynamics_gradient:
        raise ValueError(
            f"apg: {env.name} does not support transition gradients "
            "(gymnax's with_transition_gradients); train it with "
            "dynamics_gradient=False, or choose a differentiable env"
        )
    return env


def make_gradient(
    cfg: APGConfig,
    env: environment.Environment,
    env_params: environment.EnvParams,
    actor: nn.Module,
) -> Callable[[PyTree, jax.Array], tuple[PyTree, pathwise.Rollout]]:
    """``gradient(params, key) -> (∇θJ, rollout)``: the pathwise gradient of the mean
    discounted return of ``num_envs`` fresh unrolls of H steps (`env` differentiable:
    :func:`differentiable`), and the :class:`~pgjax.estimators.pathwise.Rollout`, whose
    final state is an :class:`Unroll`."""
    horizon = rollout.max_episode_steps(env_params, cfg.max_episode_steps)
    action_dim, _ = networks.action_space_of(env, env_params)
    step = make_step(env, env_params)

    def policy(params, state: Unroll):
        head = cast(networks.DiagonalGaussian, actor.apply(params, state.obs))  # Box actions
        return head.mean, jnp.exp(head.log_std)

    def gradient(params, key):
        reset_key, noise_key, env_key = jax.random.split(key, 3)
        start = rollout.reset(reset_key, env, env_params, cfg.num_envs)
        start = Unroll(
            start.env_state,
            start.obs,
            jnp.ones((cfg.num_envs,), jnp.float32),
            jnp.zeros((cfg.num_envs,), jnp.float32),
        )
        noise = jax.random.normal(noise_key, (horizon, cfg.num_envs, action_dim))
        env_keys = jax.random.split(env_key, (horizon, cfg.num_envs))
        return pathwise.pathwise_gradient(
            policy,
            step,
            params,
            start,
            noise,
            env_keys,
            gamma=cfg.gamma,
            truncation=cfg.truncation,
            dynamics_gradient=cfg.dynamics_gradient,
        )

    return gradient


def make_train(
    cfg: APGConfig, env: environment.Environment, env_params: environment.EnvParams
) -> trainer.Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for APG on `env`."""
    env = differentiable(env, env_params, cfg)
    horizon = rollout.max_episode_steps(env_params, cfg.max_episode_steps)
    batch_size = cfg.num_envs * horizon
    config.require(
        cfg.total_timesteps >= batch_size,
        cfg,
        "total_timesteps",
        f"at least one update, num_envs × horizon = {batch_size}",
    )
    config.require(
        cfg.truncation is None or cfg.truncation <= horizon,
        cfg,
        "truncation",
        f"None or at most the horizon {horizon}",
    )
    num_updates = cfg.total_timesteps // batch_size
    actor = networks.policy_for_env(env, env_params, cfg.network, cfg.hidden, cfg.activation)
    tx = cfg.optimizer(num_updates)
    gradient = make_gradient(cfg, env, env_params, actor)

    def init(key):
        net_key, key = jax.random.split(key)
        obs = jnp.zeros((1,) + env.observation_space(env_params).shape, jnp.float32)
        params = actor.init(net_key, obs)
        return APGState(params, tx.init(params), key)

    def update(state: APGState):
        key, gradient_key = jax.random.split(state.key)
        grads, unroll = gradient(state.params, gradient_key)
        ascent = jax.tree.map(jnp.negative, grads)  # the optimiser minimises
        updates, opt_state = tx.update(ascent, state.opt_state, state.params)
        lengths = unroll.final_state.length
        metrics = {
            "episode_return": jnp.mean(jnp.sum(unroll.rewards, axis=0)),
            "discounted_return": jnp.mean(
                pathwise.pathwise_objective(unroll.rewards, gamma=cfg.gamma)
            ),
            "grad_norm": optax.tree_utils.tree_norm(grads),
            "policy_std": jnp.mean(
                jnp.exp(
                    cast(
                        networks.DiagonalGaussian, actor.apply(state.params, unroll.final_state.obs)
                    ).log_std
                )
            ),
            "episode_length": jnp.mean(lengths),
            "episodes": jnp.float32(cfg.num_envs),
            "transitions": jnp.sum(lengths),
        }
        return APGState(optax.apply_updates(state.params, updates), opt_state, key), metrics

    return trainer.Trainer(
        init,
        update,
        num_updates,
        batch_size,
        trainer.Policy(actor, lambda state: state.params, has_critic=False),
    )
