"""Every notebook in notebooks/ runs top to bottom on this venv's kernel, without errors.

Notebooks are stored without outputs; they run in a temporary folder (they find the
shipped data through ``fusion.data``) with the ``python3`` kernel, which ipykernel
resolves to the interpreter running the tests.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
#: Per cell [s]: the longest cell (a Monte Carlo campaign) takes ~10 s on 2 cores.
CELL_TIMEOUT_S = 300
KERNEL = "python3"


@pytest.fixture(autouse=True)
def venv_kernels_first(monkeypatch):
    """Look for kernel specs in this interpreter's prefix before the user's folders, so a
    ``python3`` kernel spec elsewhere on the machine cannot shadow this venv's."""
    monkeypatch.setenv("JUPYTER_PATH", str(Path(sys.prefix) / "share" / "jupyter"))


def _execute(nb, cwd: Path):
    client = nbclient.NotebookClient(
        nb,
        kernel_name=KERNEL,
        timeout=CELL_TIMEOUT_S,
        resources={"metadata": {"path": str(cwd)}},
    )
    return client.execute()


def test_the_paper_notebooks_are_there():
    names = {p.name for p in NOTEBOOKS}
    assert {
        "01_calibration_fig4.ipynb",
        "02_estimator_comparison.ipynb",
        "03_replanning_fig5_fig6.ipynb",
    } <= names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_stored_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, path.name


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs_without_errors(path, tmp_path):
    nb = nbformat.read(path, as_version=4)
    executed = _execute(nb, tmp_path)  # raises CellExecutionError on any error
    for cell in executed.cells:
        if cell.cell_type == "code":
            assert not [o for o in cell.outputs if o.output_type == "error"], path.name


def test_the_kernel_is_this_interpreter(tmp_path):
    nb = nbformat.v4.new_notebook(
        cells=[nbformat.v4.new_code_cell("import sys, fusion; print(sys.prefix)")]
    )
    executed = _execute(nb, tmp_path)
    printed = "".join(o.get("text", "") for o in executed.cells[0].outputs).strip()
    assert Path(printed).resolve() == Path(sys.prefix).resolve()
