"""What every command shares: one-line usage errors, option types, outputs checked first."""

from __future__ import annotations

import argparse
import dataclasses
import math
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
    """Usage errors as one line, ``pgjax train: error: ...``, exit status 2.

    Options are never abbreviated (argparse's ``allow_abbrev``): ``--env CartPole-v1``
    would otherwise be ``--env-shards CartPole-v1``.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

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
    except OSError as error:  # one the checks themselves meet: a name too long to look up
        parser.error(f"{option} {path}: {error.strerror}")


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
    except OSError as error:  # one the checks themselves meet: a name too long to look up
        parser.error(f"{option} {path}: {error.strerror}")


class BadValue(ValueError):
    """A value of the right type but not a usable one; the message says why."""


def parse_value(annotation: Any, text: str) -> Any:
    """`text` as a value of the type `annotation`.

    Tuples are comma-separated (``64,64``; the empty tuple ``()``), optional fields take
    ``none``, bools true/false (yes/no, on/off, 1/0), ints ``1e5`` too.

    Raises:
      ValueError: `text` is not such a value; a :class:`BadValue` where more can be said
        than its type (a float that is not finite, a tuple of the wrong length).
    """
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.lower() in ("none", "null"):
            return None
        reasons = []
        for option in args:
            if option is not type(None):
                try:
                    return parse_value(option, text)
                except BadValue as error:
                    reasons.append(error)
                except ValueError:
                    continue
        raise reasons[0] if reasons else ValueError(text)
    if origin is tuple:
        if text == "()":
            items = []
        else:
            items = [item.strip() for item in text.split(",") if item.strip()]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(parse_value(args[0], item) for item in items)
        if len(items) != len(args):
            raise BadValue(f"must be {len(args)} comma-separated values, got {len(items)}")
        return tuple(parse_value(arg, item) for arg, item in zip(args, items, strict=True))
    if annotation is bool:
        if text.lower() in _TRUE + _FALSE:
            return text.lower() in _TRUE
        raise ValueError
    if annotation is int:
        return integer(text)
    if annotation is float:
        return finite_float(text)
    if annotation is str:
        return text
    raise ValueError


def finite_float(text: str) -> float:
    """A finite float; ValueError saying why for ``nan``, ``inf`` or ``1e999``."""
    value = float(text)
    if math.isnan(value):
        raise BadValue(f"must be a finite float, got {text!r} (not a number)")
    if math.isinf(value):
        if text.strip().lstrip("+-").lower() in ("inf", "infinity"):
            raise BadValue(f"must be a finite float, got {text!r}")
        raise BadValue(
            f"must be a finite float, got {text!r} (beyond a float's range, about 1.8e308)"
        )
    return value


def type_name(annotation: Any) -> str:
    if isinstance(annotation, type):
        return annotation.__name__
    return str(annotation).replace("typing.", "")


def config(
    parser: Parser, config_class: type[Part], overrides: list[str], steps: int | None
) -> Part:
    """The config with ``--set`` overrides and ``--steps`` applied; usage errors otherwise
    (a field set twice, an empty value, a value not of the field's type)."""
    hints = typing.get_type_hints(config_class)
    values: dict[str, Any] = {}
    for override in overrides:
        name, value = _override(parser, config_class, hints, override)
        if name in values:
            parser.error(
                f"--set {name} is given twice ({values[name]!r}, then {value!r}); give each "
                "field once"
            )
        values[name] = value
    if steps is not None:
        if "total_timesteps" in values:
            parser.error("give the number of steps once: --steps or --set total_timesteps")
        values["total_timesteps"] = steps
    try:
        return config_class(**values)
    except (ValueError, TypeError) as error:
        parser.error(str(error))


def _override(
    parser: Parser, config_class: type[Part], hints: dict[str, Any], override: str
) -> tuple[str, Any]:
    """One ``--set NAME=VALUE``: the field's name and the value parsed by its type."""
    from pgjax.envs import did_you_mean

    name, equals, text = override.partition("=")
    name, text = name.strip(), text.strip()
    if not equals:
        parser.error(
            f"--set {override!r}: expected NAME=VALUE, e.g. --set {name or 'gamma'}"
            f"={'…' if name not in hints else getattr(config_class, name, '…')}"
        )
    if name not in hints:
        fields = [field.name for field in dataclasses.fields(config_class)]
        valid = ", ".join(f"{field} ({type_name(hints[field])})" for field in fields)
        parser.error(
            f"--set {override!r}: {config_class.__name__} has no field {name!r}"
            f"{did_you_mean(name, fields)}; the fields are {valid}"
        )
    annotation = hints[name]
    if not text:
        parser.error(
            f"--set {override!r}: no value for {name}{_how_to_give_none(name, annotation)}"
        )
    try:
        return name, parse_value(annotation, text)
    except BadValue as error:
        parser.error(f"--set {override!r}: {name} {error}")
    except (ValueError, OverflowError):
        parser.error(f"--set {override!r}: {name} must be of type {type_name(annotation)}")


def _how_to_give_none(name: str, annotation: Any) -> str:
    """How field `name` of type `annotation` is given no value, where it can be."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType) and type(None) in args:
        return f"; to give it none: --set {name}=none"
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        return f"; the empty tuple (e.g. no hidden layers) is --set {name}=()"
    return ""
