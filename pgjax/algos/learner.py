"""The learner every loop specialises: one gradient step, epochs of minibatches, the
on-policy skeleton collect → targets → loss → steps, and the off-policy one
collect → store → steps on replayed minibatches. ::

    step = gradient_step(loss_fn, tx)              # loss_fn(params, *batch) -> (L, aux)
    stepped = step(params, opt_state, *batch)

``stepped.params`` are ``optax.apply_updates(params, tx.update(∇L, opt_state, params))``,
with the loss, its auxiliary outputs and the gradient's global norm beside them. ``at=``
differentiates at other parameters than the ones updated: A3C's workers compute ∇L at
parameters k updates old and the shared optimiser applies it to the current ones.
:func:`shuffled_epochs` takes that step over epochs of shuffled minibatches (PPO's
update, TRPO's critic fit). :func:`on_policy` is the loop around them: each update a
:class:`~pgjax.algos.rollout.Sampler` collects a batch with the current policy, and the
algorithm's ``learn`` turns it into targets, a loss and steps. PPO, A2C, A3C, TRPO,
REINFORCE and the actor-critic family are each an ``on_policy`` learner with their own
``learn``. :func:`off_policy` is the loop of the learners whose data outlive the policy
that collected them: each update the current actor's rollout goes into a replay buffer
(:mod:`pgjax.algos.replay`), and the algorithm's ``gradient_step`` learns from fresh
uniform minibatches of it. The off-policy actor-critic and DDPG are each an
``off_policy`` learner whose step is one :func:`critic_actor_step` with their own losses:
the critic's step, the actor's at the stepped critic, then the target networks' Polyak
step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, TypeVar

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pgjax._typing import PyTree
from pgjax.algos import replay, rollout
from pgjax.algos.trainer import Policy, Trainer

if TYPE_CHECKING:
    import flax.linen as nn
    from gymnax.environments import environment


class Stepped(NamedTuple):
    params: Any
    opt_state: Any
    loss: jax.Array
    aux: Any  # loss_fn's auxiliary output
    grad_norm: jax.Array  # ‖∇L‖₂ over every parameter

    def metrics(self) -> dict[str, Any]:
        """The loss's auxiliary dict with the loss and the gradient norm."""
        return {**(self.aux or {}), "loss": self.loss, "grad_norm": self.grad_norm}


def gradient_step(loss_fn: Callable, tx: optax.GradientTransformation) -> Callable:
    """``step(params, opt_state, *args, at=None) -> Stepped`` for
    ``loss_fn(params, *args) -> (loss, aux)``."""
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def step(params, opt_state, *args, at=None) -> Stepped:
        (loss, aux), grads = grad_fn(params if at is None else at, *args)
        updates, opt_state = tx.update(grads, opt_state, params)
        return Stepped(
            optax.apply_updates(params, updates),
            opt_state,
            loss,
            aux,
            optax.tree_utils.tree_norm(grads),
        )

    return step


def stable_argsort(keys: jax.Array) -> jax.Array:
    """``jnp.argsort(keys, stable=True)`` for 1-D uint32 `keys` of length ≤ 2¹⁶, from two
    single-operand sorts.

    XLA:CPU sorts one array several times faster than it sorts a key with a payload. The
    rank of each key among the sorted keys (its first position, shared by equal keys),
    packed above the key's index into one uint32, sorts into the stable order.
    """
    if keys.ndim != 1 or keys.dtype != jnp.uint32 or keys.shape[0] > 1 << 16:
        raise ValueError(
            f"stable_argsort: `keys` must be 1-D uint32 of length ≤ 2¹⁶ (rank "
            f"and index share one uint32), got {keys.dtype}{list(keys.shape)}"
        )
    n = keys.shape[0]
    bits = max(1, (n - 1).bit_length())
    rank = jnp.searchsorted(jax.lax.sort(keys), keys, side="left").astype(jnp.uint32)
    packed = (rank << bits) | jnp.arange(n, dtype=jnp.uint32)
    return (jax.lax.sort(packed) & jnp.uint32((1 << bits) - 1)).astype(jnp.int32)


def permutation(key: jax.Array, n: int) -> jax.Array:
    """``jax.random.permutation(key, n)``, the same permutation for the same key, faster
    on CPU for n ≤ 2¹⁶ (measured in benchmarks/README.md, ``floor.py``).

    JAX sorts ``arange(n)`` by fresh 32-bit random keys, stably, in as many rounds as its
    collision bound asks (one up to n = 1625); each round here is :func:`stable_argsort`
    of the same keys. Larger n go to JAX's own.
    """
    if n > 1 << 16:
        return jax.random.permutation(key, n)
    rounds = int(np.ceil(3 * np.log(max(1, n)) / np.log(np.iinfo(np.uint32).max)))
    order = jnp.arange(n, dtype=jnp.int32)
    for _ in range(rounds):
        key, round_key = jax.random.split(key)
        order = order[stable_argsort(jax.random.bits(round_key, (n,), jnp.uint32))]
    return order


def shuffled_epochs(
    step: Callable,
    params: PyTree,
    opt_state: PyTree,
    batch: PyTree,
    key: jax.Array,
    *,
    epochs: int,
    num_minibatches: int,
    per_env: bool = False,
) -> tuple[PyTree, PyTree, dict[str, jax.Array]]:
    """`epochs` passes of `step` over `num_minibatches` shuffled minibatches of `batch`.

    ``step(params, opt_state, minibatch) -> Stepped``. `batch` is a pytree of ``[B, ...]``
    arrays, or with `per_env` of time-major ``[T, N, ...]`` arrays whose every minibatch
    holds T/M steps of each env (data-parallel over an envs mesh axis). Every epoch's
    order is drawn before the epoch loop, so the loop body holds no sort.

    Returns ``(params, opt_state, info)``: ``info`` holds the loss, the gradient norm and
    `step`'s auxiliary dict, each ``[epochs, num_minibatches]``.
    """
    size = jax.tree.leaves(batch)[0].shape[0]
    envs = jax.tree.leaves(batch)[0].shape[1] if per_env else None

    def order_of(epoch_key):
        """One epoch's order: ``[B]`` over all rows, or ``[T, N]`` per env."""
        if not per_env:
            return permutation(epoch_key, size)
        return jax.vmap(lambda k: permutation(k, size))(jax.random.split(epoch_key, envs)).T

    def minibatches(x, order):
        """``[M, B/M, ...]`` of the flat batch, or ``[M, T/M, N, ...]`` per env."""
        if not per_env:
            return x[order].reshape((num_minibatches, -1) + x.shape[1:])
        x = jnp.take_along_axis(x, order.reshape(order.shape + (1,) * (x.ndim - 2)), axis=0)
        return x.reshape((num_minibatches, -1) + x.shape[1:])

    def minibatch_step(carry, minibatch):
        stepped = step(*carry, minibatch)
        return (stepped.params, stepped.opt_state), stepped.metrics()

    def epoch(carry, order):
        return jax.lax.scan(
            minibatch_step, carry, jax.tree.map(lambda x: minibatches(x, order), batch)
        )

    orders = jax.vmap(order_of)(jax.random.split(key, epochs))
    (params, opt_state), info = jax.lax.scan(epoch, (params, opt_state), orders)
    return params, opt_state, info


class LearnerState(NamedTuple):
    """The state of an :func:`on_policy` loop."""

    params: Any  # the ActorCritic's parameters, by role
    opt_state: Any
    env: Any  # the sampler's environments (None when each update starts fresh episodes)
    carry: Any  # the algorithm's own state, () when it has none
    key: jax.Array


def episode_metrics(episodes: rollout.EpisodeStats) -> dict[str, jax.Array]:
    """Completed-episode metrics of one update (NaN returns when none completed)."""
    return {
        "episode_return": episodes.mean_return(),
        "episode_length": episodes.mean_length(),
        "episodes": episodes.count,
    }


def on_policy(
    env: environment.Environment,
    env_params: environment.EnvParams,
    model: nn.Module,
    tx: optax.GradientTransformation,
    sampler: rollout.Sampler,
    learn: Callable,
    *,
    num_updates: int,
    learn_keys: int = 0,
    init_carry: Callable = lambda params: (),
    collect: Callable | None = None,
    has_critic: bool = True,
) -> Trainer:
    """The on-policy loop: each update collects a batch with the current policy, then::

        learn(state, batch, *keys) -> (params, opt_state, carry, metrics)

    computes the algorithm's targets, loss and steps (`learn_keys` fresh keys each
    update). The metrics are the completed episodes' and `learn`'s. ``collect(state,
    key) -> (state, batch, stats)`` replaces the sampler's own use of the current
    parameters and environments (A3C's workers act with stale parameters). `model` maps
    observations to ``(head, V(s))``, or with ``has_critic=False`` to the head alone (then
    the sampler's ``apply_fn`` is the caller's to pair it with a value).
    """
    example_obs = jnp.zeros((1,) + env.observation_space(env_params).shape, jnp.float32)

    def collect_with_sampler(state: LearnerState, key):
        env_state, batch, stats = sampler.collect(state.params, state.env, key)
        return state._replace(env=env_state), batch, stats

    collect = collect or collect_with_sampler

    def init(key):
        net_key, env_key, key = jax.random.split(key, 3)
        params = model.init(net_key, example_obs)
        return LearnerState(
            params, tx.init(params), sampler.reset(env_key), init_carry(params), key
        )

    def update(state: LearnerState):
        key, collect_key, *keys = jax.random.split(state.key, 2 + learn_keys)
        state, batch, stats = collect(state, collect_key)
        params, opt_state, carry, info = learn(state, batch, *keys)
        metrics = {**episode_metrics(stats), **info}
        return LearnerState(params, opt_state, state.env, carry, key), metrics

    return Trainer(
        init,
        update,
        num_updates,
        sampler.steps_per_update,
        Policy(model, lambda state: state.params, has_critic=has_critic),
    )


class _ReplayConfig(Protocol):
    """What :func:`off_policy` reads of its config: the Rollout and Replay parts."""

    @property
    def num_envs(self) -> int: ...
    @property
    def num_steps(self) -> int: ...
    @property
    def num_updates(self) -> int: ...
    @property
    def batch_size(self) -> int: ...
    @property
    def buffer_size(self) -> int: ...
    @property
    def learning_starts(self) -> int: ...
    @property
    def gradient_steps(self) -> int: ...
    @property
    def minibatch_size(self) -> int: ...


def off_policy(
    cfg: _ReplayConfig,
    env: environment.Environment,
    env_params: environment.EnvParams,
    actor: nn.Module,
    init: Callable,
    gradient_step: Callable,
) -> Trainer:
    """The off-policy loop of `cfg`, a config with the :class:`~pgjax.algos.config.Rollout`
    and :class:`~pgjax.algos.config.Replay` parts. Each update

    1. collects ``num_envs × num_steps`` transitions with the current actor
       (:func:`~pgjax.algos.rollout.make_replay_rollout`: `actor` maps observations to a
       head, ``state.actor_params`` are its parameters) and adds them to the buffer;
    2. once the buffer holds ``learning_starts`` transitions, takes ``gradient_steps``
       steps, each on a fresh uniform minibatch of ``minibatch_size``
       :class:`~pgjax.algos.rollout.ReplayTransition` s, ::

           gradient_step(state, minibatch) -> (state, metrics),

       and reports each metric's mean over the steps. Before, no step is taken and every
       metric of ``gradient_step`` is NaN (no value, like the return of an update in
       which no episode ended).

    The state is the algorithm's own NamedTuple, with the fields ``actor_params``,
    ``buffer``, ``env`` and ``key`` beside its critics, targets and optimiser states;
    ``init(actor_key, critic_key, env_state, buffer, key) -> state`` builds it around the
    reset environments and the empty buffer (slots shaped by
    :func:`~pgjax.algos.rollout.example_transition`). The metrics are the completed
    episodes', ``gradient_step``'s and ``buffer_size``; the policy is the actor's.
    """
    collect = rollout.make_replay_rollout(env, env_params, actor, cfg.num_steps)

    def init_state(key):
        actor_key, critic_key, env_key, key = jax.random.split(key, 4)
        env_state = rollout.reset(env_key, env, env_params, cfg.num_envs)
        example = rollout.example_transition(env, env_params, env_state.obs[0])
        return init(actor_key, critic_key, env_state, replay.init(example, cfg.buffer_size), key)

    def minibatch_step(state, key):
        return gradient_step(state, replay.sample(state.buffer, key, cfg.minibatch_size))

    def learn(state, key):
        state, metrics = jax.lax.scan(
            minibatch_step, state, jax.random.split(key, cfg.gradient_steps)
        )
        return state, jax.tree.map(jnp.mean, metrics)

    def warm_up(state, key):
        metrics = jax.eval_shape(learn, state, key)[1]  # their structure; nothing runs
        return state, jax.tree.map(lambda m: jnp.full(m.shape, jnp.nan, m.dtype), metrics)

    def update(state):
        key, collect_key, learn_key = jax.random.split(state.key, 3)
        env_state, transitions, episodes = collect(state.actor_params, state.env, collect_key)
        state = state._replace(buffer=replay.add(state.buffer, transitions), env=env_state, key=key)
        state, metrics = jax.lax.cond(
            state.buffer.size >= cfg.learning_starts, learn, warm_up, state, learn_key
        )
        return state, {**episode_metrics(episodes), **metrics, "buffer_size": state.buffer.size}

    return Trainer(
        init_state,
        update,
        cfg.num_updates,
        cfg.batch_size,
        Policy(actor, lambda state: state.actor_params, has_critic=False),
    )


class _CriticActorState(Protocol):
    """What :func:`critic_actor_step` reads of a replay learner's state."""

    @property
    def actor_params(self) -> Any: ...
    @property
    def critic_params(self) -> Any: ...
    @property
    def actor_opt_state(self) -> Any: ...
    @property
    def critic_opt_state(self) -> Any: ...


_T = TypeVar("_T")  # a replay learner's state NamedTuple


class CriticActorStepped(NamedTuple):
    """One :func:`critic_actor_step`: the critic's step, the actor's, the new targets."""

    critic: Stepped  # φ′ and the critic's optimiser state
    actor: Stepped  # θ′, stepped against φ′
    targets: Any  # τ · online_of(θ′, φ′) + (1 − τ) · the old targets

    def applied_to(self, state: _T) -> _T:
        """`state` with θ′, φ′ and both optimiser states; the targets are the caller's
        field (each algorithm names its own)."""
        return state._replace(  # type: ignore[attr-defined]
            actor_params=self.actor.params,
            critic_params=self.critic.params,
            actor_opt_state=self.actor.opt_state,
            critic_opt_state=self.critic.opt_state,
        )


def critic_actor_step(
    critic_loss: Callable,
    critic_tx: optax.GradientTransformation,
    actor_loss: Callable,
    actor_tx: optax.GradientTransformation,
    *,
    tau: float | jax.Array,
    online_of: Callable,
) -> Callable:
    """``step(state, targets, batch) -> CriticActorStepped``, the gradient step of a
    replay learner with a critic φ, an actor θ and target networks. In order::

        φ′ = critic_tx step on ∇φ critic_loss(φ, targets, θ, batch)
        θ′ = actor_tx step on ∇θ actor_loss(θ, φ′, batch)
        targets′ = τ · online_of(θ′, φ′) + (1 − τ) · targets      (optax.incremental_update)

    `critic_loss` and `actor_loss` return ``(loss, aux)`` as for :func:`gradient_step`;
    the critic's target may act with the current actor θ (expected SARSA) or with target
    networks in `targets` (DDPG). ``online_of(θ′, φ′)`` is the tree the targets follow,
    shaped like `targets`: φ′ alone for a target critic, ``(θ′, φ′)`` for a target actor
    and critic. `state` holds ``actor_params``, ``critic_params`` and their optimiser
    states (:class:`DPGState <pgjax.algos.dpg.DPGState>`,
    :class:`OffPolicyACState <pgjax.algos.offpolicy_ac.OffPolicyACState>`).
    """
    critic_step = gradient_step(critic_loss, critic_tx)
    actor_step = gradient_step(actor_loss, actor_tx)

    def step(state: _CriticActorState, targets: PyTree, batch: Any) -> CriticActorStepped:
        critic = critic_step(
            state.critic_params, state.critic_opt_state, targets, state.actor_params, batch
        )
        actor = actor_step(state.actor_params, state.actor_opt_state, critic.params, batch)
        targets = optax.incremental_update(online_of(actor.params, critic.params), targets, tau)
        return CriticActorStepped(critic, actor, targets)

    return step
