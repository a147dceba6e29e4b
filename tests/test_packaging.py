"""pyproject.toml declares what the code imports: the core install exactly what the
estimator layer and pgjax.exact import, the train extra the rest of pgjax/, the test
extra what the tests import; the version is written once; CI checks the style and the
install without extras (.ci/run, .ci/smoke_core.py)."""

import ast
import pathlib
import re
import sys

import pytest

import pgjax

tomllib = pytest.importorskip("tomllib")  # Python ≥ 3.11

ROOT = pathlib.Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PROJECT = PYPROJECT["project"]
# modules that come with a declared distribution under another name
PROVIDED_BY = {"jaxlib": "jax", "jupyter_client": "nbclient", "absl": "absl-py"}


def _names(requirements) -> set[str]:
    """Distribution names, lower case, of requirement strings (``jax>=0.4.30`` → jax)."""
    return {re.match(r"[A-Za-z0-9_.-]+", r).group(0).lower() for r in requirements}


def _third_party_imports(*folders) -> set[str]:
    """Top-level modules imported anywhere (functions included) in the folders' files."""
    found = set()
    for folder in folders:
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    found |= {alias.name.partition(".")[0] for alias in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    found.add(node.module.partition(".")[0])
    # and the benchmark scripts, which tests import by name
    ours = {"pgjax", "tests", "__main__", *(p.stem for p in (ROOT / "benchmarks").glob("*.py"))}
    return {PROVIDED_BY.get(m, m) for m in found - ours - set(sys.stdlib_module_names)}


def test_the_core_install_is_exactly_what_the_estimators_and_exact_import():
    imported = _third_party_imports("pgjax/estimators", "pgjax/exact")
    assert imported == {"jax", "numpy"}
    assert _names(PROJECT["dependencies"]) == imported  # chex is not among them


def test_the_train_extra_covers_everything_else_pgjax_imports():
    extras = PROJECT["optional-dependencies"]
    assert _third_party_imports("pgjax") == _names(PROJECT["dependencies"] + extras["train"])
    assert _names(extras["train"]) == {"flax", "optax", "gymnax", "matplotlib"}
    assert "gymnax>=1.0" in extras["train"]  # step returns six values since 1.0


def test_the_test_extra_covers_what_the_tests_import():
    extras = PROJECT["optional-dependencies"]
    declared = _names(PROJECT["dependencies"] + extras["train"] + extras["test"])
    # the docs build (tests/test_docs.py) runs Sphinx in its test function: the docs extra
    assert _third_party_imports("tests") <= declared | _names(extras["docs"]) | {
        "pytest",
        "_pytest",
    }
    assert _third_party_imports("tests") - declared <= {"sphinx"}


def test_dev_is_every_other_extra():
    extras = PROJECT["optional-dependencies"]
    assert set(extras) == {"train", "test", "docs", "lint", "dev"}
    assert extras["dev"] == ["pgjax[train,test,docs,lint]"]
    assert {"ruff", "mypy", "pre-commit"} <= _names(extras["lint"])


def test_the_version_is_written_once():
    assert "version" not in PROJECT and PROJECT["dynamic"] == ["version"]
    dynamic = PYPROJECT["tool"]["setuptools"]["dynamic"]
    assert dynamic == {"version": {"attr": "pgjax.__version__"}}
    newest = re.search(r"^## (\S+)", (ROOT / "CHANGELOG.md").read_text(), re.M)
    assert newest and newest.group(1) == pgjax.__version__  # the changelog's newest section
    written = [
        path.relative_to(ROOT)
        for path in (ROOT / "pgjax").rglob("*.py")
        if re.search(r"""['"]\d+\.\d+\.\d+[\w.]*['"]""", path.read_text())
    ]
    assert written == [pathlib.Path("pgjax/__init__.py")]


def test_the_package_is_typed():
    assert (ROOT / "pgjax" / "py.typed").is_file()
    assert PYPROJECT["tool"]["setuptools"]["package-data"] == {"pgjax": ["py.typed"]}
    assert PYPROJECT["tool"]["mypy"]["files"] == ["pgjax"]


def test_ci_checks_the_style_and_the_install_without_extras_before_the_tests():
    script = (ROOT / ".ci" / "run").read_text()
    steps = [
        'eval "$install_cmd"',
        "ruff check .\n",
        "ruff format --check .\n",
        "-m pip install --quiet .\n",
        ".ci/smoke_core.py",
        'eval "$test_cmd"',
    ]
    positions = [script.index(step) for step in steps]
    assert positions == sorted(positions)
    smoke = (ROOT / ".ci" / "smoke_core.py").read_text()
    assert all(f'"{name}"' in smoke for name in ("flax", "gymnax", "optax", "matplotlib"))


def test_nothing_imports_jax_private_modules():
    private = []
    for folder in ("pgjax", "tests", "benchmarks", "docs"):
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = (
                    [a.name for a in node.names]
                    if isinstance(node, ast.Import)
                    else [node.module or ""]
                    if isinstance(node, ast.ImportFrom)
                    else []
                )
                private += [f"{path.relative_to(ROOT)}: {n}" for n in names if "._src" in n]
    assert private == []
