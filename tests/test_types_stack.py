"""Every public function of the training stack annotated: each parameter and the return.

The stack is pgjax.envs, .algos, .runs, .variance, .cli and pgjax._xla (issue 28, item 5).
A module's public names are its ``__all__``, or else its names without a leading
underscore; of those, the functions defined in the stack and the methods that the
stack's classes define themselves (public ones, ``__init__`` and ``__call__``; not the
``replace`` that flax's dataclasses generate) are checked. ``pgjax.__main__`` is left
out: importing it runs the command line.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import pkgutil
import types

import pytest

import pgjax

PACKAGES = ("pgjax.envs", "pgjax.algos", "pgjax.runs", "pgjax.variance", "pgjax.cli")
CHECKED_METHODS = ("__init__", "__call__")


def _stack_modules() -> list[str]:
    names = ["pgjax._xla"]
    for package in PACKAGES:
        names.append(package)
        path = importlib.import_module(package).__path__
        names += [f"{package}.{info.name}" for info in pkgutil.iter_modules(path)]
    return sorted(names)


MODULES = _stack_modules()


def _public_names(module: types.ModuleType) -> list[str]:
    if hasattr(module, "__all__"):
        return list(module.__all__)
    return [name for name in vars(module) if not name.startswith("_")]


def missing_annotations(function: object) -> list[str]:
    """The parameters of `function` without an annotation, and ``"return"`` if it has none."""
    signature = inspect.signature(function)  # follows __wrapped__ (lru_cache, contextmanager)
    missing = [
        parameter.name
        for parameter in signature.parameters.values()
        if parameter.name not in ("self", "cls") and parameter.annotation is inspect.Parameter.empty
    ]
    if signature.return_annotation is inspect.Signature.empty:
        missing.append("return")
    return missing


def _methods(cls: type) -> list[tuple[str, object]]:
    """The functions `cls` defines itself: public methods, __init__, __call__, properties."""
    found = []
    for name, member in vars(cls).items():
        if name.startswith("_") and name not in CHECKED_METHODS:
            continue
        if isinstance(member, staticmethod | classmethod):
            member = member.__func__
        elif isinstance(member, property):
            member = member.fget
        elif isinstance(member, functools.cached_property):
            member = member.func
        member = inspect.unwrap(member) if callable(member) else member
        if (
            inspect.isfunction(member)
            and member.__module__ == cls.__module__
            and member.__qualname__.startswith(cls.__qualname__ + ".")
        ):
            found.append((f"{cls.__qualname__}.{name}", member))
    return found


def checked_functions(module_name: str) -> list[tuple[str, object]]:
    """``(qualified name, function)`` of every public function and method of a module."""
    module = importlib.import_module(module_name)
    found = []
    for name in _public_names(module):
        obj = getattr(module, name)
        unwrapped = inspect.unwrap(obj) if callable(obj) else obj
        if getattr(unwrapped, "__module__", None) not in MODULES:
            continue  # a module, a constant, or a name another package defines
        if inspect.isclass(unwrapped):
            found += [(f"{unwrapped.__module__}.{q}", m) for q, m in _methods(unwrapped)]
        elif inspect.isfunction(unwrapped):
            found.append((f"{unwrapped.__module__}.{unwrapped.__qualname__}", unwrapped))
    return found


@pytest.mark.parametrize("module_name", MODULES)
def test_every_public_function_has_its_parameters_and_return_annotated(module_name):
    unannotated = {
        name: missing
        for name, function in checked_functions(module_name)
        if (missing := missing_annotations(function))
    }
    assert unannotated == {}


def test_the_check_sees_what_the_stack_defines():
    checked = {name for module in MODULES for name, _ in checked_functions(module)}
    for expected in (
        "pgjax.algos.trainer.Trainer.run",
        "pgjax.algos.trainer.Trainer.__call__",
        "pgjax.algos.trainer.Policy.head",
        "pgjax.algos.config.Rollout.validate",
        "pgjax.algos.networks.PolicyNet.__call__",
        "pgjax.algos.ppo.make_train",
        "pgjax.envs.make",
        "pgjax.envs._small_world.SmallWorld.step_env",
        "pgjax.envs.lqg.LQG.__init__",
        "pgjax.runs.checkpoint.train_resumable",
        "pgjax.runs.sharding.on_mesh",
        "pgjax.variance.sampled.runner",
        "pgjax.variance.training.along_training",
        "pgjax.cli.train.run",
        "pgjax._xla.use_cpu_cores",
    ):
        assert expected in checked
    assert not any(name.endswith(".replace") for name in checked)  # flax's, not ours
    assert len(checked) > 150


def test_the_check_names_what_is_missing():
    def bare(x, y: int, *args, key=None, **kwargs) -> None: ...

    def no_return(x: int): ...

    assert missing_annotations(bare) == ["x", "args", "key", "kwargs"]
    assert missing_annotations(no_return) == ["return"]
    assert missing_annotations(pgjax.algos.trainer.Trainer.run) == []
