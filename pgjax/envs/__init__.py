"""The environment layer: gymnax environments, the exact MDPs of four small worlds, and a
linear-quadratic-Gaussian world with an exact answer.

Each small world is defined once, as its table (:class:`WorldTable`: P(s' | s, a), rewards
r(s, a, s') and their noise, start distribution, terminal mask, discount, the
observation of every state), and :class:`SmallWorld` makes from that table both a
``gymnax.environments.environment.Environment`` (reset draws s₀ ~ μ, step draws
s' ~ P(· | s, a); gymnax's auto-reset, ``terminated`` / ``truncated`` flags,
``info["final_observation"]`` and wrappers all apply unchanged) and
``tabular(params) -> pgjax.exact.TabularMDP``, with ``tabular_index(state)`` the row of an
environment state in it, so that :mod:`pgjax.exact` gives true values and gradients of
policies defined on observations. The tabular view has no time limit: compare it with
rollouts whose ``max_steps_in_episode`` rarely binds.

======================  ===================================================================
``ShortCorridor``       Sutton & Barto Example 13.1: three look-alike states, switched actions
``AliasedGridworld``    Silver (2015), lecture 7: two grey cells look the same; gold, skulls
``RockPaperScissors``   repeated game against a fixed or a best-responding opponent
``OneStepMDP``          contextual bandit: s ~ d(s), one action, reward R(s, a) (+ noise)
``LQG``                 x' = Ax + Bu + w, reward −(xᵀQx + uᵀRu): continuous actions, exact
                        costs and gradients in :mod:`pgjax.exact.lqg` (``env.problem(params)``)
``TokenReversal``       token generation (:class:`TokenGeneration`): reverse a prompt of 3
                        binary symbols and stop; reward 1 for the exact answer at the end
``TokenSequenceWorld``  token generation in :func:`pgjax.exact.easy_hard_sequence_world`:
                        an easy prompt and a hard one whose long answers are all wrong; its
                        exact J and ∇J are :mod:`pgjax.exact.sequences`'
======================  ===================================================================

"Silver (2015), lecture 7" is Silver, UCL RL course (2015), lecture 7 "Policy Gradient",
whose aliased gridworld, rock–paper–scissors and one-step MDPs recur in the UCLA course
notes, Week 5 "Policy Optimization I: Policy Gradient and Actor-Critic"; the short
corridor is Sutton & Barto (2018), Example 13.1.

``make(name, **overrides)`` builds any of them, or any gymnax environment by its gymnax
name.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from typing import Any

import gymnax
import jax
import jax.numpy as jnp
import numpy as np
from gymnax.environments import environment

from pgjax import exact
from pgjax.envs._small_world import SmallWorld, WorldTable
from pgjax.envs.aliased_gridworld import AliasedGridworld
from pgjax.envs.lqg import LQG
from pgjax.envs.one_step_mdp import OneStepMDP
from pgjax.envs.rock_paper_scissors import RockPaperScissors
from pgjax.envs.short_corridor import ShortCorridor
from pgjax.envs.token_generation import ReversalTask, SequenceTask, TokenGeneration

__all__ = [
    "LQG",
    "AliasedGridworld",
    "EnvUnavailableError",
    "OneStepMDP",
    "ReversalTask",
    "RockPaperScissors",
    "SequenceTask",
    "ShortCorridor",
    "SmallWorld",
    "TokenGeneration",
    "WorldTable",
    "did_you_mean",
    "make",
    "names",
]


class EnvUnavailableError(ValueError):
    """A known environment that cannot be built here: building it read or fetched data
    and failed (``OSError``, e.g. no network for a download)."""

    def __init__(self, name: str, cause: OSError) -> None:
        import urllib.error

        if isinstance(cause, urllib.error.URLError):
            what, why = "it downloads data when first made, and the download failed", cause.reason
        else:
            what, why = "reading its data failed", cause.strerror or cause
        super().__init__(f"environment {name!r} cannot be built here: {what} ({why})")
        self.name, self.cause = name, cause


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    """``" (did you mean 'x'?)"`` for the close matches of `name` among `choices`, or ``""``.

    >>> did_you_mean("cartpole-v1", ["CartPole-v1", "Acrobot-v1"])
    " (did you mean 'CartPole-v1'?)"
    >>> did_you_mean("Pong", ["CartPole-v1"])
    ''
    """
    import difflib

    by_lower = {choice.lower(): choice for choice in choices}
    wanted = name.lower()
    matches = difflib.get_close_matches(wanted, list(by_lower), n=3, cutoff=0.6)
    matches += [key for key in by_lower if wanted and wanted in key and key not in matches]
    if not matches:
        return ""
    return " (did you mean " + " or ".join(repr(by_lower[m]) for m in matches[:3]) + "?)"


def names() -> list[str]:
    """Every name :func:`make` accepts: ours, then gymnax's."""
    return [*_OURS, *gymnax.registered_envs]


def _one_step_mdp(overrides: dict) -> OneStepMDP:
    """A OneStepMDP shaped like the tables among `overrides` (default 2 × 2)."""
    if "mean_rewards" in overrides:
        shape = np.shape(overrides["mean_rewards"])
        if len(shape) != 2:
            raise ValueError(
                f"make('OneStepMDP'): `mean_rewards` must be R[s, a] shaped [S, A], got "
                f"shape {shape}"
            )
        return OneStepMDP(*shape)
    if "context_probs" in overrides:
        shape = np.shape(overrides["context_probs"])
        if len(shape) != 1:
            raise ValueError(
                f"make('OneStepMDP'): `context_probs` must be d[s] shaped [S], got shape {shape}"
            )
        return OneStepMDP(num_contexts=shape[0])
    return OneStepMDP()


_OURS: dict[str, Callable[[dict[str, Any]], SmallWorld | LQG | TokenGeneration]] = {
    "ShortCorridor": lambda overrides: ShortCorridor(),
    "AliasedGridworld": lambda overrides: AliasedGridworld(),
    "RockPaperScissors": lambda overrides: RockPaperScissors(),
    "OneStepMDP": _one_step_mdp,
    "LQG": LQG.for_overrides,
    "TokenReversal": lambda overrides: TokenGeneration(ReversalTask()),
    "TokenSequenceWorld": lambda overrides: TokenGeneration(exact.easy_hard_sequence_world()),
}


def _with_overrides(
    name: str, params: environment.EnvParams, overrides: dict[str, Any]
) -> environment.EnvParams:
    """`params` with `overrides` replacing its fields; array fields take array-likes."""
    fields = {field.name: field for field in dataclasses.fields(params)}
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise TypeError(
            f"make({name!r}): unknown parameter(s) {unknown}; the valid fields of "
            f"{type(params).__module__}.{type(params).__qualname__} are {sorted(fields)}"
        )
    converted = {}
    for field, value in overrides.items():
        default = getattr(params, field)
        if isinstance(default, jax.Array):
            value = jnp.asarray(value, default.dtype)
        converted[field] = value
    return params.replace(**converted)


def make(name: str, **overrides: Any) -> tuple[environment.Environment, environment.EnvParams]:
    """The environment `name` and its parameters, with `overrides` replacing fields.

    Args:
      name: one of ours (``"ShortCorridor"``, ``"AliasedGridworld"``,
        ``"RockPaperScissors"``, ``"OneStepMDP"``, ``"LQG"``, ``"TokenReversal"``,
        ``"TokenSequenceWorld"``) or any
        gymnax name (``"CartPole-v1"``, …, any name in ``gymnax.registered_envs``).
      **overrides: ``EnvParams`` fields to replace, e.g. ``max_steps_in_episode=50`` or
        ``best_responds=True``. Array fields accept array-likes (cast to the default's
        dtype); for ``OneStepMDP`` the tables' shapes set the numbers of contexts and
        actions.

    Returns:
      ``(env, params)``.

    Raises:
      ValueError: for an unknown name (the message lists the valid ones).
      EnvUnavailableError: a ValueError, for a gymnax env that cannot be built here
        (one that downloads its data, offline); the message names the env and the cause.
      TypeError: for an override that is not a field of the environment's ``EnvParams``
        (the message lists the valid fields).
    """
    if name in _OURS:
        env = _OURS[name](overrides)
        params = _with_overrides(name, env.default_params, overrides)
        if isinstance(env, OneStepMDP):
            env.check_params(params)
        return env, params
    if name in gymnax.registered_envs:
        try:
            env, params = gymnax.make(name)
        except OSError as error:  # e.g. MNISTBandit-bsuite fetches MNIST when first made
            raise EnvUnavailableError(name, error) from None
        return env, _with_overrides(name, params, overrides)
    raise ValueError(
        f"unknown environment {name!r}{did_you_mean(name, names())}; `pgjax envs` lists them all"
    )
