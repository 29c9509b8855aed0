"""notebooks/03_closed_loop.ipynb runs top to bottom (small settings) and is stored without outputs."""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbclient import NotebookClient

NB = Path(__file__).resolve().parents[1] / "notebooks" / "03_closed_loop.ipynb"


def test_notebook_03_executes(venv_kernel, tmp_path):
    nb = nbformat.read(NB, as_version=4)
    params = nb.cells[1]
    assert "EPISODE" in params.source and "N_TARGETS" in params.source
    params.source = "EPISODE = 5\nMAX_STEPS = 600\nN_TARGETS = 3\nOCCLUSION = True\n"
    NotebookClient(nb, timeout=180, kernel_name=venv_kernel, resources={"metadata": {"path": str(tmp_path)}}).execute()
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "final:" in text and "Table III" in text
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
