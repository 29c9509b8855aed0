"""The segmenter notebook runs top to bottom with the shipped checkpoint (no stored outputs)."""

from __future__ import annotations

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parents[1]
NB = ROOT / "notebooks" / "02_segmenter.ipynb"
SHIPPED = ROOT / "checkpoints" / "segmenter.pt"


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped checkpoint")
def test_notebook_02_executes(venv_kernel, tmp_path):
    nb = nbformat.read(NB, as_version=4)
    client = nbclient.NotebookClient(nb, kernel_name=venv_kernel, timeout=300,
                                     resources={"metadata": {"path": str(ROOT)}})
    client.execute()
    outs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    text = "".join(o.get("text", "") for o in outs)
    assert "frame 0: IoU cannula=" in text and "frames with a visible tip found:" in text
    assert any("image/png" in o.get("data", {}) for o in outs)
    found = int(text.split("frames with a visible tip found:")[1].split()[0])
    assert found >= 1
