"""Every example in a guide or a docstring runs.

- Each ```python block of docs/design.md and docs/scaling.md runs, in a fresh process,
  unless NOT_RUN names it with the reason (README.md's blocks run in
  tests/test_readme.py, which also checks what they compute). Shell examples are
  ```bash blocks, which are not run.
- Each ``>>>`` example in a docstring of every module under pgjax/ runs as a doctest
  (doctest's finder over the imported module, so its examples are exactly the ones the
  API reference shows); a module without examples only has to import.
"""

import doctest
import importlib
import os
import pathlib
import pkgutil
import re
import subprocess
import sys
import textwrap

import pytest

import pgjax

ROOT = pathlib.Path(__file__).resolve().parents[1]
GUIDES = ("docs/design.md", "docs/scaling.md")
FENCE = re.compile(r"^```([\w+-]*)[^\n]*\n(.*?)^```\s*$", flags=re.S | re.M)

# (guide, a line of the block) -> why the block is not run here
NOT_RUN = {
    ("docs/scaling.md", "jax.distributed.initialize("): (
        "multi-host: it connects to a coordinator at 10.0.0.1 and waits for 64 processes"
    ),
}

# A block that runs with small settings: (guide, a line of the block) -> (environment,
# code run before the block). The block itself runs as written.
SMALL = {
    ("docs/scaling.md", "sharding.make_mesh(num_seeds=8, env_shards=2)"): (
        # the 8 devices it lays its mesh over, emulated on this CPU
        {"XLA_FLAGS": "--xla_force_host_platform_device_count=8"},
        # 2 updates of 16 envs × 128 steps instead of PPO's default 500k steps
        "import functools, pgjax.algos.ppo as _ppo\n"
        "_ppo.PPOConfig = functools.partial(_ppo.PPOConfig, total_timesteps=2 * 16 * 128)\n",
    ),
}


def _blocks(guide: str) -> list[tuple[str, str]]:
    return [(m[1], m[2]) for m in FENCE.finditer((ROOT / guide).read_text())]


def _named(table: dict, guide: str, code: str):
    (hit,) = [v for (g, line), v in table.items() if g == guide and line in code] or [None]
    return hit


PYTHON_BLOCKS = [
    pytest.param(guide, code, id=f"{guide}:{i}")
    for guide in GUIDES
    for i, (language, code) in enumerate(_blocks(guide))
    if language == "python"
]


def test_the_guides_have_their_examples():
    # the tables name blocks that exist, and every fenced block is marked for what it is
    for (guide, line), _ in [*NOT_RUN.items(), *SMALL.items()]:
        assert any(line in code for _, code in _blocks(guide)), (guide, line)
    for guide in ("README.md", *GUIDES):
        for language, code in _blocks(guide):
            assert language in ("python", "bash", ""), (guide, language, code[:80])
            if language == "":  # a bare block is a diagram or output, not code
                assert not code.lstrip().startswith(("import ", "from ", ">>>")), (guide, code)
    assert len(PYTHON_BLOCKS) >= 2


@pytest.mark.parametrize("guide, code", PYTHON_BLOCKS)
def test_a_guide_example_runs(guide, code):
    reason = _named(NOT_RUN, guide, code)
    if reason is not None:
        pytest.skip(f"not run here: {reason}")
    environment, prelude = _named(SMALL, guide, code) or ({}, "")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for name, value in environment.items():  # added to what the suite set (tests/conftest.py)
        env[name] = f"{env.get(name, '')} {value}".strip()
    result = subprocess.run(
        [sys.executable, "-c", prelude + code],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, f"{guide}:\n{code}\n{result.stderr[-3000:]}"


# -------------------------------------------------------------------------- doctests


def _modules() -> list[str]:
    found = [pgjax.__name__]
    for info in pkgutil.walk_packages(pgjax.__path__, prefix="pgjax."):
        if info.name != "pgjax.__main__":  # importing it runs the command line
            found.append(info.name)
    return sorted(found)


MODULES = _modules()


def test_doctests_cover_every_module():
    assert {"pgjax.envs", "pgjax.envs.short_corridor", "pgjax.estimators.returns"} <= set(MODULES)
    assert len(MODULES) > 60


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name):
    module = importlib.import_module(name)
    runner = doctest.DocTestRunner(
        optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False
    )
    report = []
    for test in doctest.DocTestFinder(exclude_empty=True).find(module, name):
        runner.run(test, out=report.append)
    assert runner.failures == 0, textwrap.indent("".join(report), "  ")


def test_a_failing_docstring_example_fails():
    # the runner above reports a wrong example rather than passing over it
    def wrong():
        """
        >>> 1 + 1
        3
        """

    runner = doctest.DocTestRunner()
    report = []
    for test in doctest.DocTestFinder().find(wrong, "wrong", globs={}):
        runner.run(test, out=report.append)
    assert runner.failures == 1 and "Expected:\n    3" in "".join(report)
