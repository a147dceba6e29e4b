"""What every command shares: one-line usage errors, option types, outputs checked first."""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import types
import typing
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NoReturn

if TYPE_CHECKING:
    from pgjax.algos.config import Part


USAGE = 2  # exit status of a bad command line
FAULT = 1  # exit status of a fault met while working (a file that cannot be written)

_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")


class Parser(argparse.ArgumentParser):
    """Usage errors as one line, ``pgjax train: error: ...``, exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(USAGE, f"{self.prog}: error: {message}\n")

    def fault(self, message: str) -> NoReturn:
        """A fault met while working, not a usage error: one line, exit status 1."""
        self.exit(FAULT, f"{self.prog}: {message}\n")


def integer(text: str) -> int:
    """An int from ``100000``, ``100_000`` or ``1e5``; ValueError for ``2.5`` or ``two``."""
    try:
        return int(text)
    except ValueError:
        value = float(text)
        if not value.is_integer():
            raise
        return int(value)


def positive_int(text: str) -> int:
    try:
        value = integer(text)
    except (ValueError, OverflowError):
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive int, got {text!r}")
    return value


def int_at_least(minimum: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = integer(text)
        except (ValueError, OverflowError):
            value = minimum - 1
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an int ≥ {minimum}, got {text!r}")
        return value

    return parse


def sizes(text: str) -> list[int]:
    try:
        values = [integer(item) for item in text.split(",") if item.strip()]
    except (ValueError, OverflowError):
        values = []
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive ints, comma-separated, got {text!r}")
    return values


def output_dir(parser: Parser, option: str, path: pathlib.Path) -> pathlib.Path:
    """`path` as a folder that exists (made, with its parents) and can be written to."""
    from pgjax import output

    try:
        return output.ensure_folder(path)
    except output.OutputError as error:
        parser.error(f"{option} {error}")


def hold_output_dir(parser: Parser, option: str, path: pathlib.Path) -> pathlib.Path:
    """`path` held by this process until the command ends (:func:`pgjax.output.hold_folder`),
    so that no other pgjax process writes into it meanwhile; a usage error naming the
    holder's pid where one does."""
    from pgjax import output

    try:
        return output.hold_folder(path)
    except output.OutputError as error:
        parser.error(f"{option} {error}")


def output_file(parser: Parser, option: str, path: pathlib.Path) -> pathlib.Path:
    """`path` as a file that can be written (its missing parent folders made)."""
    from pgjax import output

    try:
        return output.ensure_file(path)
    except output.OutputError as error:
        parser.error(f"{option} {error}")


def parse_value(annotation: Any, text: str) -> Any:
    """`text` as a value of the type `annotation`; ValueError when it is not one."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.lower() in ("none", "null"):
            return None
        for option in args:
            if option is not type(None):
                try:
                    return parse_value(option, text)
                except ValueError:
                    continue
        raise ValueError
    if origin is tuple:
        items = [item.strip() for item in text.split(",") if item.strip()]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(parse_value(args[0], item) for item in items)
        if len(items) != len(args):
            raise ValueError
        return tuple(parse_value(arg, item) for arg, item in zip(args, items, strict=True))
    if annotation is bool:
        if text.lower() in _TRUE + _FALSE:
            return text.lower() in _TRUE
        raise ValueError
    if annotation is int:
        return integer(text)
    if annotation is float:
        value = float(text)
        if value != value or value in (float("inf"), float("-inf")):
            raise ValueError
        return value
    if annotation is str:
        return text
    raise ValueError


def type_name(annotation: Any) -> str:
    if isinstance(annotation, type):
        return annotation.__name__
    return str(annotation).replace("typing.", "")


def config(
    parser: Parser, config_class: type[Part], overrides: list[str], steps: int | None
) -> Part:
    """The config with ``--set`` overrides and ``--steps`` applied; usage errors otherwise."""
    from pgjax.envs import did_you_mean

    hints = typing.get_type_hints(config_class)
    fields = [field.name for field in dataclasses.fields(config_class)]
    valid = ", ".join(f"{name} ({type_name(hints[name])})" for name in fields)
    values = {}
    for override in overrides:
        name, equals, text = override.partition("=")
        name = name.strip()
        if not equals:
            parser.error(
                f"--set {override!r}: expected NAME=VALUE, e.g. --set {name or 'gamma'}"
                f"={'…' if name not in hints else getattr(config_class, name, '…')}"
            )
        if name not in hints:
            parser.error(
                f"--set {override!r}: {config_class.__name__} has no field {name!r}"
                f"{did_you_mean(name, fields)}; the fields are {valid}"
            )
        try:
            values[name] = parse_value(hints[name], text.strip())
        except (ValueError, OverflowError):
            parser.error(f"--set {override!r}: {name} must be of type {type_name(hints[name])}")
    if steps is not None:
        if "total_timesteps" in values:
            parser.error("give the number of steps once: --steps or --set total_timesteps")
        values["total_timesteps"] = steps
    try:
        return config_class(**values)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
