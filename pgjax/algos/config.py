"""Configs as data: small parts, each field declared once with the check it must pass.

A loop's config is a frozen dataclass composed of parts — :class:`Rollout` (or
:class:`Episodes`), :class:`Network`, :class:`Optimizer`, :class:`Discount` (γ) or
:class:`Discounting` (γ and λ), :class:`LossWeights`, and for the loops that learn from a
replay buffer :class:`Replay` and :class:`TargetNetworks` — plus the fields of its own.
Each field is declared with
:func:`declare`: its default and its :class:`Check`. Creating a config checks every
field against its declaration, then runs each part's ``validate`` for the conditions
that tie fields together (a rollout that fits the budget, minibatches that divide it).
A loop changes a part's defaults with :func:`define`, never by re-declaring a field::

    @config.define(num_envs=8, num_steps=5, learning_rate=7e-4)
    class A2CConfig(config.Rollout, config.Network, config.Optimizer, ...):
        advantage: str = config.declare("gae", config.one_of("gae", "n_step"))

A failed check is a ``ValueError`` naming the config and the field:
``A2CConfig.num_envs must be a positive int, got 0``.

Every field is also either a **leaf** or **static**. A leaf (learning rates, loss
weights, γ, λ, clip ε, ES σ, …) only enters the arithmetic, so it may be a traced
array: configs are pytrees (:func:`define` registers them) whose leaves are these
fields, and one compiled program can train a whole grid of their values
(:mod:`pgjax.runs.sweep` stacks the configs and vmaps over them). A static field fixes
shapes or control flow (ints, bools, strings, widths, and the floats a loop turns into
Python values); it is the pytree's metadata, and configs that differ in it are
different programs. The rule: a field's :class:`Check` says which — the real-number
checks (:data:`positive`, :data:`nonnegative`, :data:`unit_interval`,
:func:`open_interval`, and :func:`optional` of them) make leaves, every other check
makes the field static with its reason (``positive_int``: "an int: it sets array shapes
or loop lengths"); a real-valued field that fixes the program says so in its
declaration, ``declare(0.2, open_interval(0, 1), static="it sets the number of
elites, a shape")``. :func:`require_leaf` is the one-line error a static field gets.
A leaf may hold ``None`` (``max_grad_norm=None``: no clipping); ``None`` is no pytree
leaf, so it too is part of the program's structure.

Only concrete values are checked: a config rebuilt from its pytree leaves (arrays or
tracers, inside a program) skips the checks, which the concrete configs it came from
passed.

A config's fields (and so its saved JSON) run from its last part's fields to its first
part's, then its own: the parts of ``class C(P, Q, R)`` give R's fields, then Q's, then
P's. Nothing depends on that order: run identity (:mod:`pgjax.runs.checkpoint`) is a
canonical form with sorted names.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, NamedTuple, TypeVar

import jax
import optax

_C = TypeVar("_C")

ACTIVATIONS = ("tanh", "relu")
NETWORKS = ("mlp", "linear")


SHAPES = "an int: it sets array shapes or loop lengths"
CODE = "it selects code"
UNDECLARED = "not declared with config.declare"


class Check(NamedTuple):
    """A field's condition, the words that say it (``"a positive int"``), and why a field
    with this check is static (None: the field is a pytree leaf, it may be traced)."""

    holds: Callable[[Any], bool]
    requirement: str
    static: str | None = None

    def __call__(self, value: object) -> bool:
        try:
            return bool(self.holds(value))
        except TypeError:  # a value of the wrong type: "2" > 0
            return False


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_real(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


positive_int = Check(lambda v: _is_int(v) and v >= 1, "a positive int", SHAPES)
nonnegative_int = Check(lambda v: _is_int(v) and v >= 0, "an int ≥ 0", SHAPES)
positive = Check(lambda v: _is_real(v) and v > 0, "> 0")
nonnegative = Check(lambda v: _is_real(v) and v >= 0, "≥ 0")
unit_interval = Check(lambda v: _is_real(v) and 0 <= v <= 1, "in [0, 1]")
boolean = Check(lambda v: isinstance(v, bool), "True or False", f"a bool: {CODE}")
widths = Check(
    lambda v: isinstance(v, tuple) and all(_is_int(w) and w >= 1 for w in v),
    "a tuple of positive ints",
    "widths: they set the network's shapes",
)


def open_interval(low: float, high: float, *, closed_high: bool = False) -> Check:
    right = "]" if closed_high else ")"
    return Check(
        lambda v: _is_real(v) and low < v and (v <= high if closed_high else v < high),
        f"in ({low:g}, {high:g}{right}",
    )


def one_of(*options: object) -> Check:
    return Check(lambda v: v in options, f"one of {options}", f"a choice: {CODE}")


def optional(check: Check) -> Check:
    return Check(lambda v: v is None or check(v), f"None or {check.requirement}", check.static)


def declare(default: Any, check: Check, *, static: str | None = None) -> Any:
    """A config field: its default, the check every value must pass, and whether it is
    static — `static` (why it fixes the program) or else its check's ``static``.

    Typed ``Any`` like ``dataclasses.field``'s default (the field object stands for a
    value of the field's type in the class body)."""
    return dataclasses.field(
        default=default, metadata={"check": check, "static": static or check.static}
    )


def static_reason(config_class: type, name: str) -> str | None:
    """Why field `name` of `config_class` is static, or None for a leaf."""
    fields = {field.name: field for field in dataclasses.fields(config_class)}
    return fields[name].metadata.get("static", UNDECLARED)


def leaf_fields(config_class: type) -> tuple[str, ...]:
    """The fields that may vary inside one compiled program, in field order."""
    return tuple(
        field.name
        for field in dataclasses.fields(config_class)
        if field.metadata.get("static", UNDECLARED) is None
    )


def static_fields(config_class: type) -> tuple[str, ...]:
    """The fields that fix shapes or control flow, in field order."""
    leaves = leaf_fields(config_class)
    return tuple(f.name for f in dataclasses.fields(config_class) if f.name not in leaves)


def require_leaf(config_class: type, name: str) -> None:
    """The one-line ValueError of a static field asked to vary inside one program."""
    reason = static_reason(config_class, name)
    if reason is not None:
        raise ValueError(
            f"{config_class.__name__}.{name} is static ({reason}), so it cannot vary "
            "inside one compiled program"
        )


_UNCHECKED: contextvars.ContextVar[bool] = contextvars.ContextVar("unchecked", default=False)


@contextlib.contextmanager
def _unchecked() -> Iterator[None]:
    token = _UNCHECKED.set(True)
    try:
        yield
    finally:
        _UNCHECKED.reset(token)


def require(condition: bool, config: object, field: str, requirement: str) -> None:
    """A ValueError naming the config class and `field` when `condition` fails."""
    if not condition:
        raise ValueError(
            f"{type(config).__name__}.{field} must be {requirement}, got {getattr(config, field)!r}"
        )


@dataclasses.dataclass(frozen=True)
class Part:
    """The base of every part and config: checks each field, then each part's ``validate``."""

    def __post_init__(self) -> None:
        if _UNCHECKED.get():  # rebuilt from pytree leaves (see _register_pytree)
            return
        for field in dataclasses.fields(self):
            check = field.metadata.get("check")
            if check is not None:
                require(check(getattr(self, field.name)), self, field.name, check.requirement)
        for part in reversed(type(self).__mro__):
            validate = vars(part).get("validate")
            if validate is not None:
                validate(self)


def _register_pytree(cls: type[_C]) -> type[_C]:
    """`cls` as a pytree: its leaf fields the children, its static fields the metadata.

    Not ``jax.tree_util.register_dataclass``, whose unflatten runs the checks on
    whatever leaves JAX unflattens with (tracers, shapes, axis specs); here a config
    rebuilt from leaves skips them."""
    leaves, static = leaf_fields(cls), static_fields(cls)
    keys = tuple(jax.tree_util.GetAttrKey(name) for name in leaves)

    def flatten_with_keys(config):
        children = [(key, getattr(config, key.name)) for key in keys]
        return children, tuple(getattr(config, name) for name in static)

    def flatten(config):
        children = [getattr(config, name) for name in leaves]
        return children, tuple(getattr(config, name) for name in static)

    def unflatten(meta, children):
        with _unchecked():
            return cls(
                **dict(zip(static, meta, strict=True)), **dict(zip(leaves, children, strict=True))
            )

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    return cls


def define(**defaults: Any) -> Callable[[type[_C]], type[_C]]:
    """A frozen config dataclass from the decorated class, its parts' defaults replaced
    by `defaults` (each field keeps its declaration), registered as a pytree whose
    leaves are its leaf fields."""

    def build(cls: type[_C]) -> type[_C]:
        declared = {
            field.name: field
            for base in cls.__mro__[1:]
            if dataclasses.is_dataclass(base)
            for field in dataclasses.fields(base)
        }
        for name, value in defaults.items():
            if name not in declared:
                raise TypeError(f"{cls.__name__}: no part declares a field {name!r}")
            cls.__annotations__ = {**getattr(cls, "__annotations__", {}), name: declared[name].type}
            metadata = declared[name].metadata
            setattr(cls, name, declare(value, metadata["check"], static=metadata["static"]))
        return _register_pytree(dataclasses.dataclass(frozen=True)(cls))

    return build


@dataclasses.dataclass(frozen=True)
class Rollout(Part):
    """A budget of env steps spent in ``num_envs × num_steps`` rollouts, one per update."""

    total_timesteps: int = declare(500_000, positive_int)
    num_envs: int = declare(4, positive_int)
    num_steps: int = declare(128, positive_int)

    def validate(self) -> None:
        require(
            self.total_timesteps >= self.batch_size,
            self,
            "total_timesteps",
            f"at least one rollout, num_envs × num_steps = {self.batch_size}",
        )

    @property
    def batch_size(self) -> int:
        """Env steps per update."""
        return self.num_envs * self.num_steps

    @property
    def num_updates(self) -> int:
        return self.total_timesteps // self.batch_size


@dataclasses.dataclass(frozen=True)
class Episodes(Part):
    """A budget of env steps spent on ``num_envs`` whole episodes per update, each run to
    the env's time limit or to ``max_episode_steps`` if smaller."""

    total_timesteps: int = declare(500_000, positive_int)
    num_envs: int = declare(8, positive_int)
    max_episode_steps: int | None = declare(None, optional(positive_int))


@dataclasses.dataclass(frozen=True)
class Network(Part):
    """The policy network: ``"mlp"`` (``hidden`` widths, ``activation``) or ``"linear"``
    (features [s, 1])."""

    network: str = declare("mlp", one_of(*NETWORKS))
    hidden: tuple[int, ...] = declare((64, 64), widths)
    activation: str = declare("tanh", one_of(*ACTIVATIONS))


@dataclasses.dataclass(frozen=True)
class ActorCriticNetwork(Network):
    """The policy and its critic V(s): two networks, or with ``shared_torso`` one torso
    under two heads."""

    shared_torso: bool = declare(False, boolean)


@dataclasses.dataclass(frozen=True)
class Optimizer(Part):
    """Adam (ε = 1e-5) after global-norm clipping at ``max_grad_norm`` (None: none), its
    learning rate annealed linearly to 0 over the run when ``anneal_lr``."""

    learning_rate: float = declare(2.5e-4, positive)
    anneal_lr: bool = declare(True, boolean)
    max_grad_norm: float | None = declare(0.5, optional(positive))

    def optimizer(self, num_steps: int) -> optax.GradientTransformation:
        """The optimizer for a run of `num_steps` optimizer steps."""
        rate = (
            optax.linear_schedule(self.learning_rate, 0.0, num_steps)
            if self.anneal_lr
            else self.learning_rate
        )
        return adam(rate, self.max_grad_norm)


def adam(
    learning_rate: float | optax.Schedule, max_grad_norm: float | None
) -> optax.GradientTransformation:
    """Adam (ε = 1e-5, as in PPO's reference code) after global-norm gradient clipping."""
    step = optax.adam(learning_rate, eps=1e-5)
    return (
        step
        if max_grad_norm is None
        else optax.chain(optax.clip_by_global_norm(max_grad_norm), step)
    )


@dataclasses.dataclass(frozen=True)
class Discount(Part):
    """γ of the discounted return (the loops without a λ)."""

    gamma: float = declare(0.99, unit_interval)


@dataclasses.dataclass(frozen=True)
class Discounting(Discount):
    """γ of the discounted return and λ of GAE / the λ-return."""

    gae_lambda: float = declare(0.95, unit_interval)


@dataclasses.dataclass(frozen=True)
class Replay(Part):
    """Learning from replayed transitions (with :class:`Rollout`, whose rollouts fill the
    buffer): a buffer of the newest ``buffer_size`` transitions; once it holds
    ``learning_starts``, ``gradient_steps`` gradient steps per update, each on a fresh
    uniform minibatch of ``minibatch_size``; the critic's own Adam at
    ``critic_learning_rate`` (the :class:`Optimizer` part is the actor's)."""

    buffer_size: int = declare(50_000, positive_int)
    learning_starts: int = declare(1_000, nonnegative_int)
    gradient_steps: int = declare(4, positive_int)
    minibatch_size: int = declare(128, positive_int)
    critic_learning_rate: float = declare(1e-3, positive)

    if TYPE_CHECKING:  # a part of configs with a Rollout part, whose batch_size it reads

        @property
        def batch_size(self) -> int: ...

    def validate(self) -> None:
        require(
            self.learning_starts <= self.buffer_size,
            self,
            "learning_starts",
            f"an int in [0, buffer_size = {self.buffer_size}]",
        )
        require(
            self.buffer_size >= self.batch_size,
            self,
            "buffer_size",
            f"at least one rollout, num_envs × num_steps = {self.batch_size}",
        )


@dataclasses.dataclass(frozen=True)
class TargetNetworks(Part):
    """Target networks φ̄ that follow the learned ones by Polyak averaging,
    φ̄ ← τφ + (1 − τ)φ̄ after every gradient step (Lillicrap et al. 2016)."""

    tau: float = declare(0.01, unit_interval)


@dataclasses.dataclass(frozen=True)
class LossWeights(Part):
    """L = L_policy + c_v · L_V − c_H · H[π]; the advantages optionally normalised."""

    ent_coef: float = declare(0.01, nonnegative)
    vf_coef: float = declare(0.5, nonnegative)
    normalize_advantages: bool = declare(True, boolean)
