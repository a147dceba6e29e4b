"""Policies and critics as flax modules, and the action distributions they output.

Every actor-critic module maps a batch of observations to ``(head, value)``: the head
is a :class:`Categorical` (logits) or :class:`DiagonalGaussian` (mean, log σ), the value
V(s) a ``[*batch]`` array. :func:`sample`, :func:`log_prob` and :func:`entropy` work on
either head and are built on pgjax's finite-for-extreme-inputs distribution helpers.

- :class:`PolicyNet`: π(· | s) alone, an MLP (orthogonal initialisation, gains √2 hidden
  and 0.01 at the head) or the linear-feature policies: softmax over φ(s, a)ᵀθ with
  φ(s, a) = e_a ⊗ [s, 1], or a Gaussian with μ(s) = [s, 1]ᵀθ and a learned
  state-independent log σ (Silver, UCL RL course (2015), lecture 7 "Policy Gradient").
- :class:`ValueNet`: V(s), an MLP (gain 1 at the head) or linear, [s, 1]ᵀκ.
- :class:`ActorCritic`: the two by role, its parameters ``{"policy": …, "value": …}``
  (:class:`ActorCriticParams` splits and merges them), or with ``shared_torso`` one
  torso under a policy head and a value head.
- :func:`by_role`, :class:`PolicyParams`, :class:`ValueParams`: read-only views that
  reach the parameters by what they do, whatever the network form —
  ``by_role(state.params).policy.log_std``, ``.policy.hidden[0].kernel``,
  ``.value.out.bias`` — over flax's tree, which is what training, checkpoints and saved
  policies keep.
- :class:`QNetwork`: Q(s, ·), one output per action.
- :class:`ActionValueNet`: Q(s, a) of a continuous action, an MLP on [s, a].
- :class:`DeterministicActor`: a deterministic policy μθ(s) (an MLP squashed into the
  action Box, or linear in [s, 1]) under a Gaussian head of fixed exploration σ, so it
  acts like any policy and :func:`greedy` gives μθ(s).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from gymnax.environments import environment, spaces

from pgjax._batching import unbatched_under_vmap
from pgjax._typing import PyTree
from pgjax.estimators import distributions


class Categorical(NamedTuple):
    logits: jax.Array  # [*batch, A]


class DiagonalGaussian(NamedTuple):
    mean: jax.Array  # [*batch, K]
    log_std: jax.Array  # [*batch, K]


Head = Categorical | DiagonalGaussian


def sample(key: jax.Array, head: Head) -> jax.Array:
    """a ∼ π(· | s): ``[*batch]`` ints (categorical) or ``[*batch, K]`` floats."""
    if isinstance(head, Categorical):
        return jax.random.categorical(key, head.logits)
    noise = jax.random.normal(key, head.mean.shape, head.mean.dtype)
    return head.mean + jnp.exp(head.log_std) * noise


def log_prob(head: Head, actions: jax.Array) -> jax.Array:
    """log π(a|s), ``[*batch]``."""
    if isinstance(head, Categorical):
        return distributions.categorical_log_prob(head.logits, actions)
    return distributions.gaussian_log_prob(head.mean, head.log_std, actions)


def entropy(head: Head) -> jax.Array:
    """H(π(· | s)), ``[*batch]``."""
    if isinstance(head, Categorical):
        return distributions.categorical_entropy(head.logits)
    return distributions.gaussian_entropy(head.log_std)


ACTIVATIONS = {"tanh": nn.tanh, "relu": nn.relu}


def flatten_observations(obs: jax.Array, obs_ndim: int) -> jax.Array:
    """``[*batch, *obs_shape]`` -> ``[*batch, prod(obs_shape)]``, for an observation of
    `obs_ndim` dims (3 for MinAtar's ``[10, 10, C]`` frames, 1 for a vector)."""
    return obs.reshape(obs.shape[: obs.ndim - obs_ndim] + (-1,))


def with_bias(obs: jax.Array) -> jax.Array:
    """The linear features [s, 1], ``[*batch, d + 1]``."""
    return jnp.concatenate([obs, jnp.ones(obs.shape[:-1] + (1,), obs.dtype)], axis=-1)


def observation_ndim(env: environment.Environment, env_params: environment.EnvParams) -> int:
    """The number of dims of one observation of `env`."""
    return len(env.observation_space(env_params).shape)


def orthogonal(scale: float = 1.0, column_axis: int = -1) -> nn.initializers.Initializer:
    """flax's ``nn.initializers.orthogonal(scale, column_axis)``, whose ``vmap`` runs it per key.

    The weights are `scale` · Q of the QR decomposition of a standard normal matrix, its
    signs fixed by R's diagonal (Saxe et al. 2014, "Exact solutions to the nonlinear
    dynamics of learning in deep linear neural networks"): flax's values bit for bit.
    Under ``vmap`` (``jax.jit(jax.vmap(trainer))`` over seeds) flax's initialiser is one
    batched LAPACK QR, which can deadlock XLA:CPU (``pgjax/_batching.py``,
    ``benchmarks/deadlock.py``); this one computes each key's matrix in turn
    (``lax.map``), with unbatched QRs only.

    Args:
      scale: the gain.
      column_axis: the axis whose slices are the orthogonal columns, as in flax.

    Returns:
      An initializer ``init(key, shape, dtype=float32)`` as flax's.
    """
    flax_init = nn.initializers.orthogonal(scale, column_axis)

    def init(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32) -> jax.Array:
        return unbatched_under_vmap(lambda k: flax_init(k, shape, dtype))(key)

    return init


def dense(features: int, scale: float, name: str | None = None) -> nn.Dense:
    """A dense layer with :func:`orthogonal` weights of gain `scale` and zero biases."""
    return nn.Dense(
        features,
        kernel_init=orthogonal(scale),
        bias_init=nn.initializers.zeros,
        name=name,
    )


class MLP(nn.Module):
    """The hidden layers: ``hidden`` widths, each dense (gain √2) then ``activation``."""

    hidden: Sequence[int]
    activation: str

    if TYPE_CHECKING:  # what `apply(variables, *inputs)` returns without `mutable=`

        def apply(self, variables: Mapping[str, Any], *args: Any, **kwargs: Any) -> jax.Array: ...

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = ACTIVATIONS[self.activation](dense(width, np.sqrt(2))(x))
        return x


class PolicyHead(nn.Module):
    """Features -> a :class:`Categorical` or :class:`DiagonalGaussian` (state-free log σ)."""

    action_dim: int
    discrete: bool
    scale: float = 0.01  # the output layer's gain: small, so π starts near uniform

    if TYPE_CHECKING:  # what `apply(variables, *inputs)` returns without `mutable=`

        def apply(self, variables: Mapping[str, Any], *args: Any, **kwargs: Any) -> Head: ...

    @nn.compact
    def __call__(self, x: jax.Array) -> Head:
        return distribution(self, dense(self.action_dim, self.scale, name="out")(x), self.discrete)


def distribution(module: nn.Module, out: jax.Array, discrete: bool) -> Head:
    """The head of `out`: logits, or Gaussian means with `module`'s parameter log σ."""
    if discrete:
        return Categorical(out)
    log_std = module.param("log_std", nn.initializers.zeros, out.shape[-1:])
    return DiagonalGaussian(out, jnp.broadcast_to(log_std, out.shape))


class PolicyNet(nn.Module):
    """π(· | s): an MLP under a policy head, or linear in [s, 1] (θ starts at 0)."""

    action_dim: int
    discrete: bool
    network: str = "mlp"
    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"
    obs_ndim: int = 1

    if TYPE_CHECKING:  # what `apply(variables, *inputs)` returns without `mutable=`

        def apply(self, variables: Mapping[str, Any], *args: Any, **kwargs: Any) -> Head: ...

    @nn.compact
    def __call__(self, obs: jax.Array) -> Head:
        obs = flatten_observations(obs, self.obs_ndim)
        if self.network == "mlp":
            features = MLP(self.hidden, self.activation, name="torso")(obs)
            return PolicyHead(self.action_dim, self.discrete, name="head")(features)
        phi = with_bias(obs)
        theta = self.param("theta", nn.initializers.zeros, (phi.shape[-1], self.action_dim))
        return distribution(self, phi @ theta, self.discrete)


class ValueNet(nn.Module):
    """V(s), ``[*batch]``: an MLP under a dense output of gain 1, or [s, 1]ᵀκ (κ from 0)."""

    network: str = "mlp"
    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"
    obs_ndim: int = 1

    if TYPE_CHECKING:  # what `apply(variables, *inputs)` returns without `mutable=`

        def apply(self, variables: Mapping[str, Any], *args: Any, **kwargs: Any) -> jax.Array: ...

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        obs = flatten_observations(obs, self.obs_ndim)
        if self.network == "mlp":
            features = MLP(self.hidden, self.activation, name="torso")(obs)
            return dense(1, 1.0, name="out")(features)[..., 0]
        phi = with_bias(obs)
        return phi @ self.param("kappa", nn.initializers.zeros, (phi.shape[-1],))


class ActorCritic(nn.Module):
    """``obs -> (π(·|s), V(s))`` with parameters by role, ``{"policy": …, "value": …}``;
    with ``shared_torso`` (MLP only) ``{"torso": …, "policy": …, "value": …}``."""

    action_dim: int
    discrete: bool
    network: str = "mlp"
    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"
    shared_torso: bool = False
    obs_ndim: int = 1

    if TYPE_CHECKING:  # what `apply(variables, *inputs)` returns without `mutable=`

        def apply(
            self, variables: Mapping[str, Any], *args: Any, **kwargs: Any
        ) -> tuple[Head, jax.Array]: ...

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[Head, jax.Array]:
        if self.shared_torso and self.network == "mlp":
            features = MLP(self.hidden, self.activation, name="torso")(
                flatten_observations(obs, self.obs_ndim)
            )
            head = PolicyHead(self.action_dim, self.discrete, name="policy")(features)
            return head, dense(1, 1.0, name="value")(features)[..., 0]
        head = PolicyNet(
            self.action_dim,
            self.discrete,
            self.network,
            self.hidden,
            self.activation,
            self.obs_ndim,
            name="policy",
        )(obs)
        value = ValueNet(self.network, self.hidden, self.activation, self.obs_ndim, name="value")(
            obs
        )
        return head, value


class ActorCriticParams(NamedTuple):
    """:class:`ActorCritic`'s parameters by role: the policy's and the value's."""

    policy: dict
    value: dict

    @classmethod
    def of(cls, params: PyTree) -> ActorCriticParams:
        """Split a separate-torso :class:`ActorCritic`'s parameter tree by role."""
        inner = params["params"]
        if "torso" in inner:
            raise ValueError("ActorCriticParams.of: a shared torso belongs to policy and value")
        return cls(inner["policy"], inner["value"])

    def merged(self) -> dict:
        """The flax parameter tree :class:`ActorCritic` applies."""
        return {"params": {"policy": self.policy, "value": self.value}}


class Dense(NamedTuple):
    """One dense layer's parameters: ``x ↦ x @ kernel + bias``."""

    kernel: jax.Array  # [in, out]
    bias: jax.Array  # [out]


def hidden_layers(torso: Mapping[str, Any] | None) -> tuple[Dense, ...]:
    """An :class:`MLP`'s layers in the order they apply (flax names them ``Dense_0``,
    ``Dense_1``, …, ``Dense_10``: ordered by index, not by name)."""
    if not torso:
        return ()
    order = sorted(torso, key=lambda name: int(name.rpartition("_")[2]))
    return tuple(Dense(torso[name]["kernel"], torso[name]["bias"]) for name in order)


def _inner(params: Mapping[str, Any]) -> Mapping[str, Any]:
    """A module's parameters without flax's ``"params"`` collection level."""
    return params["params"] if set(params) == {"params"} else params


def _dense(layer: Mapping[str, Any] | None) -> Dense | None:
    return None if layer is None else Dense(layer["kernel"], layer["bias"])


class PolicyParams(NamedTuple):
    """A policy's parameters by what they do; None (or no layers) where its network has
    none. An MLP policy is ``hidden`` then ``out`` (the logits or the Gaussian's means), a
    linear one ``theta``; a Gaussian head adds its state-independent ``log_std``
    (:class:`DeterministicActor`'s σ is fixed, so it has none)."""

    hidden: tuple[Dense, ...]  # the torso's layers in order (a shared torso's for both roles)
    out: Dense | None  # the output layer, [F, A] and [A]
    theta: jax.Array | None  # the linear policy's θ, [d + 1, A]
    log_std: jax.Array | None  # log σ of a Gaussian head, [K]

    @classmethod
    def of(cls, params: Mapping[str, Any]) -> PolicyParams:
        """The view of a :class:`PolicyNet`'s or :class:`DeterministicActor`'s parameters
        (with or without flax's ``"params"`` level)."""
        tree = _inner(params)
        return _policy_view(tree, tree.get("torso"))


def _policy_view(tree: Mapping[str, Any], torso: Mapping[str, Any] | None) -> PolicyParams:
    head = tree.get("head", tree)  # an MLP PolicyNet keeps its output layer under "head"
    return PolicyParams(
        hidden_layers(torso), _dense(head.get("out")), tree.get("theta"), head.get("log_std")
    )


class ValueParams(NamedTuple):
    """A critic's parameters by what they do: an MLP's ``hidden`` and ``out`` (V(s), or
    :class:`QNetwork`'s Q(s, ·), :class:`ActionValueNet`'s Q(s, a)), or the linear
    :class:`ValueNet`'s ``kappa``."""

    hidden: tuple[Dense, ...]  # the torso's layers in order (a shared torso's for both roles)
    out: Dense | None  # the output layer, [F, 1] and [1] (Q(s, ·): [F, A] and [A])
    kappa: jax.Array | None  # the linear critic's κ, [d + 1]

    @classmethod
    def of(cls, params: Mapping[str, Any]) -> ValueParams:
        """The view of a :class:`ValueNet`'s, :class:`QNetwork`'s or
        :class:`ActionValueNet`'s parameters (with or without flax's ``"params"`` level)."""
        tree = _inner(params)
        return cls(hidden_layers(tree.get("torso")), _dense(tree.get("out")), tree.get("kappa"))


class ParamsByRole(NamedTuple):
    """An :class:`ActorCritic`'s parameters by role and by what they do, a read-only view
    of flax's tree: ``by_role(state.params).policy.log_std`` is the policy's log σ
    whatever the network form (MLP, linear, shared torso). The tree itself, which
    optimisers, checkpoints and saved policies hold, is unchanged."""

    policy: PolicyParams
    value: ValueParams


def by_role(params: Mapping[str, Any]) -> ParamsByRole:
    """The :class:`ParamsByRole` view of an :class:`ActorCritic`'s parameters (any
    leading seed axes stay on every leaf).

    Raises:
        ValueError: `params` are not an :class:`ActorCritic`'s (no ``"policy"`` and
            ``"value"``), e.g. a lone policy's, whose view is :meth:`PolicyParams.of`.
    """
    tree = _inner(params)
    if not {"policy", "value"} <= set(tree):
        raise ValueError(
            f"by_role: `params` must be an ActorCritic's, with 'policy' and 'value', got "
            f"{sorted(tree)}; a lone policy's view is PolicyParams.of(params)"
        )
    if "torso" in tree:  # shared: one torso, then the policy's head and the value's layer
        hidden = hidden_layers(tree["torso"])
        return ParamsByRole(
            _policy_view(tree["policy"], tree["torso"]),
            ValueParams(hidden, _dense(tree["value"]), None),
        )
    return ParamsByRole(PolicyParams.of(tree["policy"]), ValueParams.of(tree["value"]))


class QNetwork(nn.Module):
    """Q_φ(s, ·): an MLP with one output per action, ``[*batch, A]``."""

    action_dim: int
    hidden: Sequence[int]
    activation: str
    obs_ndim: int = 1

    if TYPE_CHECKING:  # what `apply(variables, *inputs)` returns without `mutable=`

        def apply(self, variables: Mapping[str, Any], *args: Any, **kwargs: Any) -> jax.Array: ...

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        features = MLP(self.hidden, self.activation, name="torso")(
            flatten_observations(obs, self.obs_ndim)
        )
        return dense(self.action_dim, 1.0, name="out")(features)


class ActionValueNet(nn.Module):
    """Q_φ(s, a), ``[*batch]``: an MLP on the concatenation [s, a], dense output of gain 1."""

    hidden: Sequence[int] = (64, 64)
    activation: str = "relu"
    obs_ndim: int = 1

    if TYPE_CHECKING:  # what `apply(variables, *inputs)` returns without `mutable=`

        def apply(self, variables: Mapping[str, Any], *args: Any, **kwargs: Any) -> jax.Array: ...

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([flatten_observations(obs, self.obs_ndim), action], -1)
        features = MLP(self.hidden, self.activation, name="torso")(x)
        return dense(1, 1.0, name="out")(features)[..., 0]


class DeterministicActor(nn.Module):
    """s ↦ DiagonalGaussian(μθ(s), log σ): μθ an MLP squashed into ``[low, high]`` by
    μ = c + h ⊙ tanh(x) (c, h the Box's centre and half-width; unsquashed unless every
    bound is finite), or linear in [s, 1] (θ from 0); σ fixed, not a parameter."""

    action_dim: int
    low: Sequence[float]  # the action Box's bounds, one per action dim (may be ±inf)
    high: Sequence[float]
    exploration_std: Sequence[float]  # σ per action dim
    network: str = "mlp"
    hidden: Sequence[int] = (64, 64)
    activation: str = "relu"
    obs_ndim: int = 1

    if TYPE_CHECKING:  # what `apply(variables, *inputs)` returns without `mutable=`

        def apply(
            self, variables: Mapping[str, Any], *args: Any, **kwargs: Any
        ) -> DiagonalGaussian: ...

    @nn.compact
    def __call__(self, obs: jax.Array) -> DiagonalGaussian:
        obs = flatten_observations(obs, self.obs_ndim)
        if self.network == "linear":
            phi = with_bias(obs)
            theta = self.param("theta", nn.initializers.zeros, (phi.shape[-1], self.action_dim))
            mean = phi @ theta
        else:
            features = MLP(self.hidden, self.activation, name="torso")(obs)
            mean = dense(self.action_dim, 0.01, name="out")(features)
            low, high = np.asarray(self.low), np.asarray(self.high)
            if np.isfinite(low).all() and np.isfinite(high).all():
                centre, half_width = (
                    jnp.asarray(v, mean.dtype) for v in ((high + low) / 2, (high - low) / 2)
                )
                mean = centre + half_width * jnp.tanh(mean)
        log_std = jnp.log(jnp.asarray(self.exploration_std, mean.dtype))
        return DiagonalGaussian(mean, jnp.broadcast_to(log_std, mean.shape))


def action_space_of(
    env: environment.Environment, env_params: environment.EnvParams
) -> tuple[int, bool]:
    """``(action_dim, discrete)``: the number of actions, or the size of a Box action."""
    space = env.action_space(env_params)
    discrete = isinstance(space, spaces.Discrete)
    return (space.n if discrete else int(np.prod(space.shape))), discrete


def greedy(head: Head) -> jax.Array:
    """The most likely action: argmax of the logits, or the Gaussian mean."""
    if isinstance(head, Categorical):
        return jnp.argmax(head.logits, axis=-1)
    return head.mean


def policy_for_env(
    env: environment.Environment,
    env_params: environment.EnvParams,
    network: str = "mlp",
    hidden: Sequence[int] = (64, 64),
    activation: str = "tanh",
) -> PolicyNet:
    """The :class:`PolicyNet` for `env`'s action space: categorical for Discrete,
    Gaussian for Box."""
    action_dim, discrete = action_space_of(env, env_params)
    return PolicyNet(
        action_dim, discrete, network, tuple(hidden), activation, observation_ndim(env, env_params)
    )


class _NetworkConfig(Protocol):
    """What :func:`for_env` reads of a config: the fields of
    :class:`~pgjax.algos.config.ActorCriticNetwork` (a config may fix ``shared_torso``)."""

    @property
    def network(self) -> str: ...
    @property
    def hidden(self) -> tuple[int, ...]: ...
    @property
    def activation(self) -> str: ...
    @property
    def shared_torso(self) -> bool: ...


def for_env(
    env: environment.Environment, env_params: environment.EnvParams, config: _NetworkConfig
) -> ActorCritic:
    """The :class:`ActorCritic` of `config`'s network part (``network``, ``hidden``,
    ``activation``, ``shared_torso``) for `env`'s action space."""
    action_dim, discrete = action_space_of(env, env_params)
    return ActorCritic(
        action_dim,
        discrete,
        config.network,
        tuple(config.hidden),
        config.activation,
        config.shared_torso,
        observation_ndim(env, env_params),
    )
