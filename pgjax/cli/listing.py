"""``pgjax envs`` and ``pgjax algos``: what exists, what acts where."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import argparse

    from pgjax.cli import _options


def add_parsers(commands: argparse._SubParsersAction) -> None:
    commands.add_parser(
        "envs",
        help="list the environments, with their action spaces",
        description="Every environment name pgjax.envs.make accepts, its "
        "observation shape and action space, and the algorithms "
        "that can act in it.",
    )
    commands.add_parser(
        "algos",
        help="list the algorithms and what they act in",
        description="Every algorithm of pgjax train, what kind of loop it is "
        "(gradient, or population: derivative-free), the action spaces it acts in, "
        "and what its --steps counts.",
    )


def environments() -> list[dict[str, Any]]:
    """One row per environment name: observation shape, action space, algorithms."""
    import pgjax
    from pgjax.runs import registry

    rows: list[dict[str, Any]] = []
    for name in pgjax.envs.names():
        try:
            env, env_params = pgjax.envs.make(name)
            kind = registry.action_space_kind(env, env_params)
            space = env.action_space(env_params)
            actions = f"{space.n} actions" if kind == "discrete" else f"box {space.shape}"
            rows.append(
                {
                    "env": name,
                    "observation": tuple(env.observation_space(env_params).shape),
                    "actions": f"{kind}, {actions}",
                    "algos": [
                        a for a in registry.names() if kind in registry.ALGORITHMS[a].action_spaces
                    ],
                }
            )
        except pgjax.envs.EnvUnavailableError as error:  # its data cannot be fetched here
            rows.append(
                {
                    "env": name,
                    "observation": None,
                    "actions": f"unavailable here ({type(error.cause).__name__})",
                    "algos": [],
                }
            )
    return rows


def run_envs(parser: _options.Parser, args: argparse.Namespace) -> int:
    rows = environments()
    print(f"{'environment':<26}{'observation':<14}{'actions':<28}algorithms")
    for row in rows:
        shape = "" if row["observation"] is None else str(row["observation"])
        print(f"{row['env']:<26}{shape:<14}{row['actions']:<28}{', '.join(row['algos'])}")
    return 0


def run_algos(parser: _options.Parser, args: argparse.Namespace) -> int:
    from pgjax.runs import registry

    for name in registry.names():
        algorithm = registry.ALGORITHMS[name]
        print(
            f"{name:<13} {algorithm.summary}\n{'':<13} a {algorithm.kind} loop, acts in: "
            f"{', '.join(algorithm.action_spaces)} action spaces\n{'':<13} --steps counts: "
            f"{algorithm.steps}"
        )
    for name, preset in sorted(registry.PRESETS.items()):
        print(f"{name:<13} {preset.summary} (a preset: its config's defaults)")
    return 0
