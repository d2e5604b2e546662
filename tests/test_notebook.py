"""The notebooks run (fast mode) and are stored stripped: the tour and tracks to posterior.

The tour reads the suite's shared fit of its fast-mode data (``conftest.py``) instead of
fitting them again; the tracks notebook fits its own dataset.
"""

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
PATHS = sorted(NOTEBOOKS.glob("*.ipynb"))


def test_there_is_a_notebook():
    assert PATHS


@pytest.mark.parametrize("path", PATHS, ids=[p.name for p in PATHS])
def test_notebook_is_stored_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, cell.source[:60]


@pytest.mark.parametrize("path", PATHS, ids=[p.name for p in PATHS])
def test_notebook_executes_in_fast_mode(path, monkeypatch, request):
    monkeypatch.setenv("BAYES_RHEO_FAST", "1")
    if path.name == "tour.ipynb":
        monkeypatch.setenv("BAYES_RHEO_RESULT", str(request.getfixturevalue("small_fit").path))
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", os.environ.get("OPENBLAS_NUM_THREADS", "1"))
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}
    )
    client.execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "mode: fast" in text
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    if path.name == "tour.ipynb":
        assert "verdict" in text and "loaded " in text  # the shared fit, not a new one
        assert len(images) >= 9  # the data and the eight figures of bayes_rheo.plots
    if path.name == "from_tracks.ipynb":
        assert "[tracking]" not in text and "floor =" in text  # the profile's meta.toml
        assert "within their 90% intervals" in text
        assert len(images) >= 1  # the profile beside the v(r) it was made from
