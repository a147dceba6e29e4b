"""Programs with batched LAPACK kernels, run in a process where they cannot hang.

On jax 0.10's XLA:CPU a program holding several batched LAPACK kernels can deadlock under
the default, concurrency-optimised scheduler (docs/design.md, "The vmap deadlock"), and
the estimators' differentiable linear algebra under ``vmap`` is such a program (the
exact solves, ``exact.lqg_cost``). A test that runs one under ``vmap`` runs it through
:func:`run`: in a fresh process with ``--xla_cpu_enable_concurrency_optimized_scheduler=false``
added to the suite's XLA_FLAGS (the same option as a ``jax.jit`` compiler option does not
avoid the hang: benchmarks/README.md). The scheduler orders the same computation; the
numbers are the same program's.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import tempfile
import textwrap

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"

RUNNER = """
import sys
import numpy as np
namespace = {}
exec(compile(sys.argv[2], "<sequential>", "exec"), namespace)
np.savez(sys.argv[1], **{name: np.asarray(value) for name, value in namespace["result"].items()})
"""


def run(code: str) -> dict[str, np.ndarray]:
    """Runs `code`, which must set ``result`` (a dict of arrays), in that fresh process
    (the repository root its working folder); returns ``result`` as numpy arrays."""
    env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {FLAG}"}
    with tempfile.TemporaryDirectory() as folder:
        path = pathlib.Path(folder) / "result.npz"
        done = subprocess.run(
            [sys.executable, "-c", RUNNER, str(path), textwrap.dedent(code)],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert done.returncode == 0, done.stderr[-3000:]
        with np.load(path) as data:
            return {name: data[name] for name in data.files}
