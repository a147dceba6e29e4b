"""The training loops by name: their configs, what they act in, what their steps count.

``pgjax train NAME``, saved runs and the golden-metric tests all build a loop through
this one table, so a config read back from a saved run is rebuilt exactly as the run
that wrote it built it.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

from pgjax.algos import (
    a2c,
    a3c,
    actor_critic,
    apg,
    cem,
    dpg,
    es,
    group,
    impala,
    networks,
    offpolicy_ac,
    ppo,
    reinforce,
)
from pgjax.algos import trpo as trpo_module
from pgjax.algos.trainer import Trainer
from pgjax.envs import did_you_mean

if TYPE_CHECKING:
    from gymnax.environments import environment

    from pgjax.algos.config import Part

ROLLOUT_STEPS = "environment transitions: num_envs × num_steps per update, all of them real"
EPISODE_STEPS = (
    "simulated environment steps: num_envs whole episodes per update, each "
    "simulated to the episode-length cap; the steps after an episode ended are "
    "masked out, and the metric `transitions` counts the real ones"
)
POPULATION_STEPS = (
    "simulated environment steps: population_size × num_episodes episodes per "
    "generation, each simulated to the episode-length cap (steps after an "
    "episode ended are masked out; `transitions` counts the real ones)"
)


# What kind of loop an algorithm is, which decides how its results read: a gradient loop
# takes one gradient step (or several) per update from the experience it sampled; a
# population loop scores a population of policies per update (a generation) and moves
# a search distribution without a gradient of the return, and its `episode_return`
# is the mean policy's own return, one point per generation.
GRADIENT = "gradient"
POPULATION = "population"


class Algorithm(NamedTuple):
    config_class: type
    make_train: Callable[[Any, Any, Any], Trainer]
    action_spaces: tuple[str, ...]  # of "discrete", "continuous"
    steps: str  # what total_timesteps (--steps) counts
    summary: str
    kind: str  # GRADIENT or POPULATION

    @property
    def whole_episodes(self) -> bool:
        """Whether each update simulates whole episodes to the length cap, masking the
        steps after an episode ended (then the metric ``transitions`` counts the real
        ones, and fewer happen than ``--steps`` counts)."""
        return self.steps in (EPISODE_STEPS, POPULATION_STEPS)


ALGORITHMS: dict[str, Algorithm] = {
    "ppo": Algorithm(
        ppo.PPOConfig,
        ppo.make_train,
        ("discrete", "continuous"),
        ROLLOUT_STEPS,
        "PPO with the clipped surrogate, GAE(λ), minibatch epochs",
        GRADIENT,
    ),
    "a2c": Algorithm(
        a2c.A2CConfig,
        a2c.make_train,
        ("discrete", "continuous"),
        ROLLOUT_STEPS,
        "synchronous advantage actor-critic, n-step or GAE advantages",
        GRADIENT,
    ),
    "a3c": Algorithm(
        a3c.A3CConfig,
        a3c.make_train,
        ("discrete", "continuous"),
        ROLLOUT_STEPS,
        "A3C simulated: round-robin workers with k-updates-old parameters",
        GRADIENT,
    ),
    "impala": Algorithm(
        impala.IMPALAConfig,
        impala.make_train,
        ("discrete", "continuous"),
        ROLLOUT_STEPS,
        "IMPALA simulated: actors k updates behind the learner, V-trace correction",
        GRADIENT,
    ),
    "trpo": Algorithm(
        trpo_module.TRPOConfig,
        trpo_module.make_train,
        ("discrete", "continuous"),
        ROLLOUT_STEPS,
        "TRPO: the KL-constrained natural step, Adam critic",
        GRADIENT,
    ),
    "reinforce": Algorithm(
        reinforce.ReinforceConfig,
        reinforce.make_train,
        ("discrete", "continuous"),
        EPISODE_STEPS,
        "REINFORCE on whole episodes, with or without a baseline",
        GRADIENT,
    ),
    "actor_critic": Algorithm(
        actor_critic.ActorCriticVariantConfig,
        actor_critic.make_train,
        ("discrete", "continuous"),
        ROLLOUT_STEPS + " (critic_target=mc: " + EPISODE_STEPS + ")",
        "QAC, advantage and TD actor-critic with linear or network "
        "critics (Q critics: discrete actions only)",
        GRADIENT,
    ),
    "offpolicy_ac": Algorithm(
        offpolicy_ac.OffPolicyACConfig,
        offpolicy_ac.make_train,
        ("discrete",),
        ROLLOUT_STEPS,
        "off-policy actor-critic from a replay buffer, expected-SARSA Q",
        GRADIENT,
    ),
    "dpg": Algorithm(
        dpg.DPGConfig,
        dpg.make_train,
        ("continuous",),
        ROLLOUT_STEPS,
        "deterministic policy gradient (DDPG): replayed Q(s, a), target networks",
        GRADIENT,
    ),
    "apg": Algorithm(
        apg.APGConfig,
        apg.make_train,
        ("continuous",),
        EPISODE_STEPS,
        "analytic policy gradient: backpropagation through the env's dynamics",
        GRADIENT,
    ),
    "es": Algorithm(
        es.ESConfig,
        es.make_train,
        ("discrete", "continuous"),
        POPULATION_STEPS,
        "evolution strategies (antithetic, centred ranks)",
        POPULATION,
    ),
    "cem": Algorithm(
        cem.CEMConfig,
        cem.make_train,
        ("discrete", "continuous"),
        POPULATION_STEPS,
        "the cross-entropy method",
        POPULATION,
    ),
    "grpo": Algorithm(
        group.GRPOConfig,
        group.make_train,
        ("discrete",),
        EPISODE_STEPS,
        "group-baseline policy gradient without a critic (GRPO; its presets below)",
        GRADIENT,
    ),
}

# Other defaults of a registered loop's config, trained by a name of their own (`pgjax
# train drgrpo`): each is that loop with its preset config class, so a saved run of one
# rebuilds like any loop's. They add no code, so the checks that cover every loop (golden
# metrics, training from the command line) cover them once, under the loop's name.
_PRESET_SUMMARIES = {
    "drgrpo": "grpo as Dr. GRPO: no std scale, token sum over a constant",
    "rloo": "grpo as RLOO: leave-one-out baseline, no scale, sequence sum",
    "dapo": "grpo as DAPO: token mean over the batch, clip [0.8, 1.28]",
    "gspo": "grpo as GSPO: the length-normalised sequence ratio, clipped tightly",
}
PRESETS: dict[str, Algorithm] = {
    name: ALGORITHMS["grpo"]._replace(config_class=group.PRESETS[name], summary=summary)
    for name, summary in _PRESET_SUMMARIES.items()
}


def names() -> list[str]:
    """The registered loops (not their presets)."""
    return sorted(ALGORITHMS)


def every_name() -> list[str]:
    """Every name `pgjax train` takes: the loops and their presets."""
    return sorted({**ALGORITHMS, **PRESETS})


def get(name: str) -> Algorithm:
    """The algorithm or preset `name`; ValueError with close matches for an unknown one."""
    found = ALGORITHMS.get(name) or PRESETS.get(name)
    if found is None:
        known = every_name()
        raise ValueError(
            f"unknown algorithm {name!r}{did_you_mean(name, known)}; "
            f"the algorithms are {', '.join(known)}"
        )
    return found


def config_class(name: str) -> type:
    return get(name).config_class


def make_train(
    name: str, config: Part, env: environment.Environment, env_params: environment.EnvParams
) -> Trainer:
    return get(name).make_train(config, env, env_params)


def action_space_kind(env: environment.Environment, env_params: environment.EnvParams) -> str:
    """``"discrete"`` or ``"continuous"``."""
    return "discrete" if networks.action_space_of(env, env_params)[1] else "continuous"


def check_acts_in(
    name: str, env: environment.Environment, env_params: environment.EnvParams, env_name: str
) -> None:
    """ValueError when algorithm `name` cannot act in `env`'s action space."""
    kind = action_space_kind(env, env_params)
    accepted = get(name).action_spaces
    if kind not in accepted:
        able = [other for other in names() if kind in ALGORITHMS[other].action_spaces]
        raise ValueError(
            f"{name} acts in {' and '.join(accepted)} action spaces only; "
            f"{env_name} has a {kind} one (use one of {', '.join(able)})"
        )


def depends_on_total(config: Part) -> str | None:
    """Why `config`'s arithmetic depends on its total_timesteps, or None if it does not
    (then a finished run can be continued to a larger total)."""
    if getattr(config, "anneal_lr", False):
        return "the learning rate is annealed to 0 over total_timesteps (anneal_lr=true)"
    return None


def config_as_dict(config: Part) -> dict[str, Any]:
    """The config's fields as strict-JSON values: tuples as lists, a non-finite float as
    the text ``float`` reads back (``"inf"``, ``"-inf"``, ``"nan"``: JSON has no
    Infinity, and ``IMPALAConfig(rho_bar=math.inf)`` is the untruncated ratio)."""
    return {name: _as_json(value) for name, value in dataclasses.asdict(config).items()}


NON_FINITE = ("inf", "-inf", "nan")  # config_as_dict's text of the non-finite floats


def _as_json(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_as_json(item) for item in value]
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    return value


def _from_json(annotation: Any, value: Any) -> Any:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(annotation) if a is not type(None)]
        return None if value is None else _from_json(options[0], value)
    if origin is tuple and isinstance(value, list):
        element = typing.get_args(annotation)[:1]  # tuple[X, ...]: the fields' one form
        return tuple(_from_json(element[0], item) if element else item for item in value)
    if annotation is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if annotation is float and value in NON_FINITE:
        return float(value)
    return value


def config_from_dict(name: str, fields: dict[str, Any]) -> Part:
    """The config of algorithm `name` from :func:`config_as_dict`'s output (validated)."""
    config_type = config_class(name)
    hints = typing.get_type_hints(config_type)
    unknown = sorted(set(fields) - set(hints))
    if unknown:
        raise ValueError(f"{config_type.__name__} has no field(s) {unknown}")
    return config_type(
        **{field: _from_json(hints[field], value) for field, value in fields.items()}
    )
