"""The notebooks in experiments/notebooks/ run to the end in their quick size, so that they cannot rot.

Each Jupytext percent-format script is converted to a notebook (jupytext) and
executed by a Jupyter kernel (nbclient) with ``JAXCHAIN_NOTEBOOK_QUICK=1``, in
its own folder, with this checkout first on the kernel's path.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "experiments" / "notebooks"
NAMES = sorted(p.name for p in NOTEBOOKS.glob("*.py"))
"""Every notebook there is executed."""

EXPECTED = {
    "identify_p1_p5.py": ["RMSE", "p5"],
    "resonance_sweep.py": ["Recommended sprocket: z = ", "Avoid"],
    "close_loop.py": ["spectral error", "drive_ripple"],
}
"""Text some notebooks' outputs must contain, and that they draw a figure."""


def _outputs(nb) -> str:
    text = []
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            text.append(out.get("text", ""))
            text.append(str(out.get("data", {}).get("text/plain", "")))
    return "\n".join(text)


def test_the_notebooks_are_there():
    assert set(EXPECTED) <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs_in_quick_mode(name, monkeypatch):
    monkeypatch.setenv("JAXCHAIN_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    monkeypatch.setenv("TQDM_DISABLE", "1")
    monkeypatch.delenv("MPLBACKEND", raising=False)  # CI's headless Agg would keep the kernel from showing figures
    nb = jupytext.read(NOTEBOOKS / name)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()  # raises CellExecutionError with the cell and its traceback on any error
    if name not in EXPECTED:
        return
    text = _outputs(nb)
    for expected in EXPECTED[name]:
        assert expected in text, f"{name}: {expected!r} not in the outputs"
    images = sum("image/png" in out.get("data", {}) for cell in nb.cells for out in cell.get("outputs", []))
    assert images >= 1, f"{name}: no figure in the outputs"
