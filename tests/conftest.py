"""Shared test setup: quiet, headless, offline."""

import os

os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("HYDRA_FULL_ERROR", "1")


import sys as _sys
from pathlib import Path as _Path

import pytest as _pytest

NOTEBOOKS = sorted((_Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


@_pytest.fixture
def venv_kernel(tmp_path, monkeypatch):
    """A 'python3' kernelspec that runs this interpreter, found first via JUPYTER_PATH (for nbclient)."""
    from ipykernel.kernelspec import install
    from jupyter_client.kernelspec import KernelSpecManager

    install(user=False, prefix=str(tmp_path), kernel_name="python3")
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "share" / "jupyter"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    spec = KernelSpecManager().get_kernel_spec("python3")
    assert _Path(spec.argv[0]).resolve() == _Path(_sys.executable).resolve(), spec.argv
    return "python3"
