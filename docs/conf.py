"""Sphinx configuration: the guides (Markdown, through MyST) and the API reference
(autodoc over the Google-style docstrings).

Build with warnings as errors, as tests/test_docs.py does::

    python -m sphinx -W -b html docs docs/_build/html
"""

import pathlib
import re
import sys

DOCS = pathlib.Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))  # this checkout's pgjax, installed or not
sys.path.insert(0, str(DOCS / "_ext"))

import pgjax  # noqa: E402

project = "pgjax"
author = "the pgjax authors"
copyright = "the pgjax authors"
release = pgjax.__version__
version = release

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "myst_parser",
    "pgjax_cli_help",  # docs/_ext: `pgjax COMMAND --help`, generated at build time
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
# The pages, named explicitly: docs/benchmarks and docs/notebooks are links to the
# repository's folders (so that the README's links to them resolve as they do on
# GitHub), and only their README.md is a page.
include_patterns = [
    "index.md",
    "readme.md",
    "CHANGELOG.md",
    "design.md",
    "scaling.md",
    "cli.md",
    "api/*.md",
    "benchmarks/README.md",
    "notebooks/README.md",
]
exclude_patterns = ["_build"]

# MyST: headings get anchors, so that links such as docs/scaling.md#many-hosts resolve.
myst_heading_anchors = 3

# autodoc and napoleon: Google style ("Args:", "Returns:", "Raises:").
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False

# The formulas write primes as apostrophes (P(s' | s, a)): keep them straight.
smartquotes = False

# The docstrings write argument names in single backquotes (`values`): show them as code.
default_role = "literal"

html_theme = "alabaster"
html_title = f"pgjax {release}"
html_theme_options = {"description": "Pure-function policy-gradient estimators in JAX"}


def _skip_namedtuple_aliases(app, what, name, obj, skip, options):
    """Leave out a NamedTuple's generated field properties ("Alias for field number 0"):
    the class's own "Attributes:" section documents the fields, and documenting both
    would describe each field twice."""
    if what == "class" and (getattr(obj, "__doc__", None) or "").startswith("Alias for field"):
        return True
    return None


# Annotations by their alias's name: autodoc spells jax.typing.ArrayLike out as its union
# (and Sphinx 9.0's autodoc_type_aliases prints TypeAliasForwardRef(...) inside unions).
# A version whose union reads otherwise leaves the signature as autodoc wrote it.
_ALIASES = {
    r"~?jax\.jaxlib\._jax\.Array \| ~?numpy\.ndarray \| ~?numpy\.bool \| ~?numpy\.number"
    r" \| bool \| int \| float \| complex": "~jax.typing.ArrayLike",
}


def _named_aliases(app, what, name, obj, options, signature, return_annotation):
    for expanded, alias in _ALIASES.items():
        if signature:
            signature = re.sub(expanded, alias, signature)
        if return_annotation:
            return_annotation = re.sub(expanded, alias, return_annotation)
    return signature, return_annotation


def setup(app):
    app.connect("autodoc-skip-member", _skip_namedtuple_aliases)
    app.connect("autodoc-process-signature", _named_aliases)
