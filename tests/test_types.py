"""Every public function is annotated, and mypy finds no error in pgjax/.

Annotated means every parameter (``*args`` and ``**kwargs`` included) and the return
(issue 28, "Types and style, enforced"). Public means, in each module of `MODULES`, the
names of its ``__all__`` (or, where it has none, the names without a leading underscore
that the module itself defines): its functions, and the methods of its classes that are
pgjax's own (their ``__init__`` and the methods without a leading underscore).

To hold another module to it, add its name to `MODULES`; to hold a whole package,
add the package to `PACKAGES` too, and every public submodule of it must then be in
`MODULES` (so that a new module cannot be left out).

The mypy check runs mypy on pgjax/ exactly as configured in pyproject.toml
([tool.mypy]); it is slow (a cold mypy run over the whole package) and skipped where
mypy is not installed (it comes with the lint extra). The two mypy tests share one cache
folder (`mypy_cache`), so that the package, jax and numpy are analysed once per test
run, by whichever runs first; the other reads what it needs from the cache, as mypy's
incremental mode is made to (a module is re-analysed when its source or the options that
affect the cache change).
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import os
import pathlib
import pkgutil
import re
import subprocess
import sys
from collections.abc import Callable, Iterator

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
# [tool.mypy]'s python_version: the oldest Python pgjax supports
MYPY_PYTHON = re.search(
    r'^python_version = "([\d.]+)"', (ROOT / "pyproject.toml").read_text(), flags=re.M
)[1]

# packages whose every public submodule must be listed in MODULES
PACKAGES = ("pgjax.estimators", "pgjax.exact")

MODULES = (
    "pgjax",
    "pgjax.estimators",
    "pgjax.estimators.advantages",
    "pgjax.estimators.checks",
    "pgjax.estimators.critics",
    "pgjax.estimators.derivative_free",
    "pgjax.estimators.distributions",
    "pgjax.estimators.groups",
    "pgjax.estimators.losses",
    "pgjax.estimators.offpolicy",
    "pgjax.estimators.pathwise",
    "pgjax.estimators.returns",
    "pgjax.estimators.scores",
    "pgjax.estimators.traces",
    "pgjax.exact",
    "pgjax.exact.lqg",
    "pgjax.exact.sequences",
    "pgjax.exact.tabular",
    "pgjax.exact.traces",
    "pgjax.output",
)


def _public_names(module: object) -> list[str]:
    names = getattr(module, "__all__", None)
    if names is not None:
        return list(names)
    return [
        name
        for name, obj in vars(module).items()
        if not name.startswith("_") and getattr(obj, "__module__", None) == module.__name__
    ]


def _public_functions(module_name: str) -> Iterator[tuple[str, Callable[..., object]]]:
    """(qualified name, function) for the functions and methods `module_name` exports."""
    module = importlib.import_module(module_name)
    for name in _public_names(module):
        obj = getattr(module, name)
        if inspect.isfunction(obj):
            yield f"{module_name}.{name}", obj
        elif inspect.isclass(obj) and obj.__module__.partition(".")[0] == "pgjax":
            for attribute, member in vars(obj).items():
                public = attribute == "__init__" or not attribute.startswith("_")
                if public and inspect.isfunction(member):
                    yield f"{module_name}.{name}.{attribute}", member


def _missing_annotations(function: Callable[..., object]) -> list[str]:
    """The parameters of `function` without an annotation, and "return" if it has none.

    A method's first parameter (``self``, ``cls``) is exempt.
    """
    signature = inspect.signature(function)
    parameters = list(signature.parameters.values())
    if parameters and parameters[0].name in ("self", "cls"):
        parameters = parameters[1:]
    missing = [p.name for p in parameters if p.annotation is inspect.Parameter.empty]
    if signature.return_annotation is inspect.Signature.empty:
        missing.append("return")
    return missing


def test_missing_annotations_are_found():
    def bare(a, b: int, *args, c=1, **kwargs):
        return a

    def typed(a: int, *args: int, **kwargs: str) -> int:
        return a

    assert _missing_annotations(bare) == ["a", "args", "c", "kwargs", "return"]
    assert _missing_annotations(typed) == []
    names = [name for name, _ in _public_functions("pgjax.exact.lqg")]
    assert "pgjax.exact.lqg.lqg_cost" in names
    assert "pgjax.exact.lqg.LQGGradient.flat" in names  # a method of a public class


@pytest.mark.parametrize("package", PACKAGES)
def test_every_public_submodule_is_checked(package):
    root = importlib.import_module(package)
    submodules = {
        info.name
        for info in pkgutil.walk_packages(root.__path__, prefix=f"{package}.")
        if not any(part.startswith("_") for part in info.name.split("."))
    }
    assert submodules <= set(MODULES), sorted(submodules - set(MODULES))


@pytest.mark.parametrize("module_name", MODULES)
def test_every_public_function_is_annotated(module_name):
    functions = list(_public_functions(module_name))
    assert functions, f"{module_name} exports no function"
    unannotated = {
        name: missing for name, function in functions if (missing := _missing_annotations(function))
    }
    assert not unannotated, unannotated


def test_package_exports_are_their_modules_exports():
    # written out in the packages (type checkers read only a literal `__all__`), so
    # checked here against the modules they re-export
    import pgjax
    import pgjax.estimators
    import pgjax.exact

    estimator_modules = (
        "advantages",
        "critics",
        "derivative_free",
        "distributions",
        "groups",
        "losses",
        "offpolicy",
        "pathwise",
        "returns",
        "scores",
        "traces",
    )
    union = ["InputError"]
    for name in estimator_modules:
        union += importlib.import_module(f"pgjax.estimators.{name}").__all__
    assert pgjax.estimators.__all__ == sorted(union)
    exact_modules = (
        pgjax.exact.tabular,
        pgjax.exact.lqg,
        pgjax.exact.sequences,
        pgjax.exact.traces,
    )
    assert pgjax.exact.__all__ == sorted(
        name for module in exact_modules for name in module.__all__
    )
    assert pgjax.__all__ == [
        *pgjax.estimators.__all__,
        "exact",
        "use_compile_cache",
        "use_cpu_cores",
    ]


def _mypy(*arguments: str, cwd: pathlib.Path) -> subprocess.CompletedProcess[str]:
    if importlib.util.find_spec("mypy") is None:
        pytest.skip(
            'mypy is not installed (it comes with the lint extra: pip install "pgjax[lint]")'
        )
    return subprocess.run(
        [sys.executable, "-m", "mypy", *arguments],
        cwd=cwd,
        env={**os.environ, "MYPYPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=900,
    )


@pytest.fixture(scope="module")
def mypy_cache(tmp_path_factory: pytest.TempPathFactory) -> str:
    """One mypy cache folder for this module's mypy runs (made empty for each test run)."""
    return str(tmp_path_factory.mktemp("mypy_cache"))


@pytest.mark.slow
def test_a_type_checker_sees_the_flat_namespace(tmp_path, mypy_cache):
    # to a user's type checker pgjax.gae is the estimator with its types, not the
    # module's __getattr__ (of the lazy subpackages) nor Any. The user's options are
    # the package's own, the oldest Python it supports and --ignore-missing-imports: with
    # the same options the package's modules in the shared cache serve this run too.
    program = tmp_path / "user.py"
    program.write_text(
        "import pgjax\n"
        "from pgjax import *\n"
        "reveal_type(pgjax.gae)\n"
        "reveal_type(gae)\n"
        "reveal_type(pgjax.exact.lqg_cost)\n"
        "pgjax.gae(1.0, 1.0, 1.0, terminated=None, truncated=None, gamma=0.9, lambda_='0.9')\n"
    )
    options = ("--python-version", MYPY_PYTHON, "--ignore-missing-imports")
    result = _mypy("--cache-dir", mypy_cache, *options, str(program), cwd=tmp_path)
    revealed = [line for line in result.stdout.splitlines() if "Revealed type" in line]
    assert len(revealed) == 3, result.stdout + result.stderr
    assert all('"def (' in line for line in revealed), revealed
    assert 'Argument "lambda_" to "gae" has incompatible type "str"' in result.stdout, result.stdout


@pytest.mark.slow
def test_mypy_finds_no_error(mypy_cache):
    # the configuration: pyproject.toml's [tool.mypy], files = pgjax
    result = _mypy("--cache-dir", mypy_cache, cwd=ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
