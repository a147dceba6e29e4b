"""Asynchronous advantage actor-critic, A3C (Mnih et al. 2016), simulated in one compiled loop.

The asynchronous parallel actor-critic (Mnih et al. 2016): ``num_workers`` workers W, each with its
own ``num_envs`` environments, read the shared parameters, collect a rollout, compute an
A2C gradient and send it to the shared optimiser, which applies it to the parameters as
they are *then* — other workers may have updated them meanwhile. Here the asynchrony is
made deterministic: at global update u, worker w = u mod W takes the turn, acting and
differentiating with the parameters of ``staleness`` updates ago, θ_{u−k} (k = min(u,
staleness)), and the shared Adam applies its gradient to the current θ_u::

    gᵤ = ∇θ [L_PG + c_v · L_V − c_H · H](θ_{u−k}; rollout of worker w under π_{θ_{u−k}}),
    θ_{u+1} = θ_u + Adam(gᵤ),

with L_PG = −mean_t log πθ(aₜ|sₜ) Âₜ and L_V = mean_t ½(Vθ(sₜ) − (Âₜ + V(sₜ)))², Âₜ
GAE(γ, λ) or n-step advantages, exactly as in :mod:`pgjax.algos.a2c` (its ``loss`` and
``advantages_of``).
``staleness = 0`` is synchronous round-robin: each worker's gradient is that of the
current parameters. The last ``staleness + 1`` parameter versions are kept in a ring
buffer in the learner's carry (:func:`push_version`, :func:`stale_version`); the
round-robin workers are :func:`workers`, which :mod:`pgjax.algos.impala` shares.

The defaults, 4 workers × 2 envs × 5 steps, have A2C's 8 environments and its rollout
length.

Reference: Mnih et al. (2016), "Asynchronous Methods for Deep Reinforcement Learning",
algorithm S3; the UCLA course notes, week 5 "Policy Optimization I: Policy Gradient and
Actor-Critic" (synchronised and asynchronous parallel actor-critic).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

from pgjax._typing import PyTree
from pgjax.algos import a2c, config, learner, networks, rollout
from pgjax.algos.trainer import Trainer

if TYPE_CHECKING:
    import optax
    from gymnax.environments import environment


@config.define(num_envs=2)
class A3CConfig(a2c.A2CConfig):
    """A2C's settings (``num_envs`` is per worker, so one update's batch is one worker's
    ``num_envs × num_steps``) plus the number of workers and the staleness in updates."""

    num_workers: int = config.declare(4, config.positive_int)
    staleness: int = config.declare(0, config.nonnegative_int)


class Versions(NamedTuple):
    """The learner's carry: the last parameter versions and the update count."""

    history: Any  # [staleness + 1, ...]: θ_v in slot v mod (staleness + 1)
    update: jax.Array  # u, the number of updates applied so far


def push_version(history: PyTree, params: PyTree, version: jax.Array | int) -> PyTree:
    """The ring buffer with `params` (version `version`) in slot version mod capacity."""
    capacity = jax.tree.leaves(history)[0].shape[0]
    return jax.tree.map(lambda h, p: h.at[version % capacity].set(p), history, params)


def stale_version(history: PyTree, version: jax.Array | int, staleness: int) -> PyTree:
    """θ_{version − staleness} from a ring buffer of capacity staleness + 1 holding the
    versions up to `version`; the initial θ₀ while fewer have been pushed (slots not yet
    written still hold θ₀)."""
    slot = (version - staleness) % (staleness + 1)
    return jax.tree.map(lambda h: h[slot], history)


class Workers(NamedTuple):
    """The round-robin workers of :func:`workers`, shared by A3C and IMPALA."""

    sampler: rollout.Sampler  # resets every worker's environments, [W, num_envs, ...]
    init_carry: Callable[[PyTree], Versions]
    collect: Callable  # learner.on_policy's ``collect(state, key)``: worker u mod W acts
    acting_params: Callable[[Versions], PyTree]  # θ_{u−k}, once θ_u is pushed
    metrics: Callable[[Versions], dict[str, jax.Array]]  # the staleness k and the worker
    advance: Callable[[Versions], Versions]  # the update count after the learner's step

    def trainer(
        self,
        env: environment.Environment,
        env_params: environment.EnvParams,
        model: networks.ActorCritic,
        tx: optax.GradientTransformation,
        learn: Callable,
        num_updates: int,
    ) -> Trainer:
        """The on-policy learner (:func:`pgjax.algos.learner.on_policy`) whose rollouts
        these workers collect, stepping with `learn`."""
        return learner.on_policy(
            env,
            env_params,
            model,
            tx,
            self.sampler,
            learn,
            num_updates=num_updates,
            init_carry=self.init_carry,
            collect=self.collect,
        )


def workers(
    cfg: A3CConfig,
    env: environment.Environment,
    env_params: environment.EnvParams,
    model: networks.ActorCritic,
) -> Workers:
    """``num_workers`` workers of ``num_envs`` environments each; at update u worker
    u mod W collects ``num_steps`` steps with θ_{u−k}, k = min(u, staleness), from the
    ring buffer in the learner's carry, into which ``collect`` first pushes θ_u."""
    worker_sampler = rollout.continuing(env, env_params, model.apply, cfg.num_envs, cfg.num_steps)

    def reset(key):  # every worker's environments, [num_workers, num_envs, ...]
        return jax.vmap(worker_sampler.reset)(jax.random.split(key, cfg.num_workers))

    def init_carry(params):
        return Versions(
            jax.tree.map(lambda p: jnp.stack([p] * (cfg.staleness + 1)), params),
            jnp.asarray(0, jnp.int32),
        )

    def acting_params(versions: Versions):
        return stale_version(versions.history, versions.update, cfg.staleness)

    def collect(state: learner.LearnerState, key):
        worker = state.carry.update % cfg.num_workers
        versions = state.carry._replace(
            history=push_version(state.carry.history, state.params, state.carry.update)
        )
        worker_env = jax.tree.map(lambda x: x[worker], state.env)
        worker_env, batch, stats = worker_sampler.collect(acting_params(versions), worker_env, key)
        envs = jax.tree.map(lambda all_, one: all_.at[worker].set(one), state.env, worker_env)
        return state._replace(env=envs, carry=versions), batch, stats

    def metrics(versions: Versions):
        return {
            "staleness": jnp.minimum(versions.update, cfg.staleness),
            "worker": versions.update % cfg.num_workers,
        }

    def advance(versions: Versions):
        return versions._replace(update=versions.update + 1)

    return Workers(
        worker_sampler._replace(reset=reset), init_carry, collect, acting_params, metrics, advance
    )


def make_train(
    cfg: A3CConfig, env: environment.Environment, env_params: environment.EnvParams
) -> Trainer:
    """A :class:`~pgjax.algos.trainer.Trainer` for simulated A3C on `env`."""
    model = networks.for_env(env, env_params, cfg)
    tx = cfg.optimizer(cfg.num_updates)
    step = a2c.gradient_step(model, cfg, tx)
    actors = workers(cfg, env, env_params, model)

    def learn(state: learner.LearnerState, batch: rollout.Batch):
        tr, versions = batch.transitions, state.carry
        stepped = step(
            state.params,
            state.opt_state,
            tr,
            a2c.advantages_of(cfg, tr),
            at=actors.acting_params(versions),
        )
        metrics = {**stepped.metrics(), **actors.metrics(versions)}
        return stepped.params, stepped.opt_state, actors.advance(versions), metrics

    return actors.trainer(env, env_params, model, tx, learn, cfg.num_updates)
