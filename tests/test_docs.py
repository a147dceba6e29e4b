"""The documentation (docs/, Sphinx) builds with warnings as errors, and has a page for
every public module.

The build is the README's command, into a temporary folder: every docstring's markup,
every guide's links (README.md's `docs/…`, `benchmarks/…` and `notebooks/…` included)
and each command's ``--help`` (generated at build time by docs/_ext/pgjax_cli_help.py).
"""

import pathlib
import pkgutil
import re
import sys
import warnings

import pytest

import pgjax

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _public_modules() -> set[str]:
    names = {"pgjax"}
    for info in pkgutil.walk_packages(pgjax.__path__, prefix="pgjax."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.add(info.name)
    # the CLI is one page of its own (cli.md), its commands' --help; the estimator
    # layer's input checks are internal, apart from pgjax.InputError (a page of its own)
    cli = {n for n in names if n == "pgjax.cli" or n.startswith("pgjax.cli.")}
    return names - cli - {"pgjax.estimators.checks"}


def test_every_public_module_has_an_api_page():
    pages = {p.stem for p in (DOCS / "api").glob("*.md")}
    assert pages == _public_modules() | {"pgjax.InputError"}
    index = (DOCS / "index.md").read_text()
    for page in [*(f"api/{p}" for p in pages), "cli", "readme", "design", "scaling"]:
        assert re.search(rf"^(.*<)?{re.escape(page)}>?$", index, flags=re.M), page
    for page in pages - {"pgjax.InputError"}:  # each page documents the module it is named for
        assert f".. automodule:: {page}\n" in (DOCS / "api" / f"{page}.md").read_text()


def test_the_readme_gives_the_build_command():
    assert "python -m sphinx -W -b html docs docs/_build/html" in (ROOT / "README.md").read_text()


@pytest.mark.slow
def test_the_docs_build_without_a_warning(tmp_path, monkeypatch, capsys):
    # The README's build, through the builder behind `python -m sphinx` (build_main,
    # without the console locale that entry point sets for the whole process), run in
    # this process, where pgjax and the training stack that autodoc imports are imported
    # already: a fresh process spent its first seconds importing them. Each build warning
    # is a line on stderr, captured here. conf.py puts docs/_ext and the checkout first
    # on sys.path (a copy, restored after the build); the Sphinx API deprecations the
    # extensions raise are Python warnings that a fresh interpreter's default filters
    # hide, and hidden here too, as they say nothing about pgjax's docs.
    from sphinx import deprecation
    from sphinx.cmd.build import build_main  # the docs extra, which the tests above need not

    monkeypatch.setattr(sys, "path", list(sys.path))
    monkeypatch.chdir(ROOT)
    with warnings.catch_warnings():
        for category in (
            deprecation.RemovedInSphinx10Warning,
            deprecation.RemovedInSphinx11Warning,
        ):
            warnings.simplefilter("ignore", category)
        status = build_main(
            ["-W", "--keep-going", "-q", "-b", "html"]
            + ["-d", str(tmp_path / "doctrees"), str(DOCS), str(tmp_path / "html")]
        )
    stderr = capsys.readouterr().err
    assert status == 0 and not stderr.strip(), stderr
    html = tmp_path / "html"
    for page in (DOCS / "api").glob("*.md"):
        assert (html / "api" / f"{page.stem}.html").is_file(), page
    returns = (html / "api" / "pgjax.estimators.returns.html").read_text()
    assert 'id="pgjax.estimators.returns.discounted_returns"' in returns
    cli = (html / "cli.html").read_text()
    for command in ("train", "eval", "variance", "bench", "envs", "algos"):
        assert f"usage: pgjax {command}" in cli, command
    readme = (html / "readme.html").read_text()
    for link in ("design.html", "scaling.html#many-hosts", "benchmarks/README.html"):
        assert f'href="{link}"' in readme, link
