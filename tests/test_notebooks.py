"""The notebooks under notebooks/ run top to bottom, each in a fresh kernel, with small
settings (PGJAX_NOTEBOOK_SMOKE=1), and are stored executed, with their outputs."""

import os
import pathlib
import sys

import nbformat
import pytest
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import AsyncKernelManager
from nbclient import NotebookClient

from tests import codegen

NOTEBOOKS_DIR = pathlib.Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOKS_DIR.glob("*.ipynb"))
EXPECTED = {
    "estimators_in_five_minutes.ipynb",
    "why_stochastic_policies.ipynb",
    "variance_across_estimators.ipynb",
    "ppo_on_cartpole.ipynb",
    "es_cem_vs_policy_gradient.ipynb",
}
# run first in the kernel: which Python it is and whether it sees the small settings
PROBE = "import os, sys\nprint(sys.executable)\nprint(os.environ.get('PGJAX_NOTEBOOK_SMOKE'))"


def test_the_five_notebooks_exist():
    assert EXPECTED <= {path.name for path in NOTEBOOKS}


def _kernel_manager():
    """The native kernel of this interpreter (ipykernel installed here), whatever other
    kernelspecs named python3 the user's Jupyter directories hold."""
    return AsyncKernelManager(
        kernel_name="python3", kernel_spec_manager=KernelSpecManager(kernel_dirs=[])
    )


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda path: path.stem)
def test_notebook_runs_top_to_bottom_with_small_settings(path, monkeypatch):
    monkeypatch.setenv("PGJAX_NOTEBOOK_SMOKE", "1")  # the kernel inherits the environment
    # the cheapest code generation: these tests are about every cell running, not numbers
    monkeypatch.setenv("XLA_FLAGS", f"{os.environ.get('XLA_FLAGS', '')} {codegen.FAST}")
    notebook = nbformat.read(path, as_version=4)
    notebook.cells.insert(0, nbformat.v4.new_code_cell(PROBE))
    client = NotebookClient(
        notebook,
        km=_kernel_manager(),
        timeout=600,
        resources={"metadata": {"path": str(path.parent)}},
        # the last cell has run and its outputs are here: the kernel is stopped at once,
        # not asked to exit (a kernel with JAX loaded took seconds to, which nothing
        # checks; the compilation cache is written as each program compiles)
        shutdown_kernel="immediate",
    )
    # raises CellExecutionError, naming the cell, on any error; and shuts the kernel down
    # (a kernel manager passed in is otherwise left running until this process exits)
    client.execute(cleanup_kc=True)
    executable, smoke = notebook.cells[0].outputs[0]["text"].split()
    assert os.path.realpath(executable) == os.path.realpath(sys.executable)
    assert smoke == "1"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda path: path.stem)
def test_notebook_is_stored_executed_without_errors(path):
    notebook = nbformat.read(path, as_version=4)
    code = [cell for cell in notebook.cells if cell.cell_type == "code"]
    assert code and all(cell.execution_count is not None for cell in code), (
        f"{path.name}: run it with full settings before committing (see notebooks/README.md)"
    )
    assert not [out for cell in code for out in cell.outputs if out.output_type == "error"]
