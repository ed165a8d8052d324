"""The exploration notebook: committed without outputs, parameters
in the first code cell, every code cell explained by a markdown cell, and it
executes headless top to bottom with its small parameters.

The execution test runs the notebook in a fresh kernel with nbclient
(``JAXSF_NOTEBOOK_SMALL=1``, no stored sweep, no compilation cache); it
compiles a closed loop and a tuning run, a few minutes on a quiet CPU; CI
runs it (the test extra carries nbclient, nbformat and ipykernel).  It is
skipped when those are not installed.
"""
from __future__ import annotations

import json
import os

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTEBOOK = os.path.join(REPO, "notebooks", "explore.ipynb")
PARAMETERS = ("SMALL", "SEED", "MODEL", "HORIZON", "DURATION", "RESULTS_DIR")


def _cells():
    with open(NOTEBOOK) as f:
        return json.load(f)["cells"]


def test_outputs_not_committed():
    for i, c in enumerate(_cells()):
        if c["cell_type"] == "code":
            assert c.get("outputs") == [] and c.get("execution_count") is None, f"cell {i} has outputs"


def test_parameters_first_and_every_cell_explained():
    cells = _cells()
    code = [c for c in cells if c["cell_type"] == "code"]
    first = "".join(code[0]["source"])
    for name in PARAMETERS:
        assert f"\n{name} = " in "\n" + first, f"{name} is not set in the parameter cell"
    for i, c in enumerate(cells):
        if c["cell_type"] == "code":
            assert i > 0 and cells[i - 1]["cell_type"] == "markdown", f"code cell {i} has no markdown before it"
            assert "".join(cells[i - 1]["source"]).strip()


def test_notebook_executes(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat", reason="needs the notebook extra: pip install -e '.[notebook]'")
    nbclient = pytest.importorskip("nbclient", reason="needs the notebook extra: pip install -e '.[notebook]'")
    pytest.importorskip("ipykernel", reason="needs the notebook extra: pip install -e '.[notebook]'")
    # the kernel inherits this environment
    monkeypatch.setenv("JAXSF_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("JAXSF_NOTEBOOK_RESULTS_DIR", str(tmp_path / "no_sweep"))  # run the tiny sweep
    monkeypatch.setenv("JAXSF_NOTEBOOK_OUT", str(tmp_path / "out"))
    monkeypatch.setenv("JAXSF_JAX_CACHE_DIR", "")  # a cold run, nothing written outside tmp_path
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=1500, kernel_name="python3",
                                     resources={"metadata": {"path": os.path.join(REPO, "notebooks")}})
    client.execute()  # raises CellExecutionError naming the cell on any error
    out = tmp_path / "out"
    for name in ("fig3.png", "trace.png", "fig5.png", "fig6.png", "trajectory.npz"):
        assert (out / name).exists(), name
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "notebook ran in" in text
