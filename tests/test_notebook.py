"""notebooks/quickstart.ipynb runs top to bottom in a fresh kernel (nbclient), and the
repository holds it with its outputs stripped."""

from __future__ import annotations

import base64
import re

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

NOTEBOOK = "notebooks/quickstart.ipynb"


@pytest.fixture
def notebook(repo_root):
    """A fresh copy of the stored notebook (executing it fills in the outputs)."""
    return nbformat.read(repo_root / NOTEBOOK, as_version=4)


def test_the_notebook_is_stored_without_outputs(notebook):
    for cell in notebook.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, cell.source[:60]


@pytest.mark.slow
def test_the_notebook_runs_top_to_bottom(notebook, tmp_path):
    """Trains pointmass and a short HalfCheetah run, plots, scores in Gymnasium, renders a video
    and exports the policy; each of those shows in the outputs."""
    client = NotebookClient(
        notebook, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # raises CellExecutionError, with the cell and its traceback, on any error
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) == 2 and all(len(base64.b64decode(o["data"]["image/png"])) > 10_000 for o in images)
    assert re.search(r"HalfCheetah-v5 \(gymnasium\), 3 episodes: return -?\d", text), text
    assert re.search(r"video .*policy\.mp4: 1 episode\(s\) of HalfCheetah-v5.*101 frames, 320x240", text), text
    videos = [o for o in outputs if "<video" in o.get("data", {}).get("text/html", "")]
    assert len(videos) == 1
    exported_error = float(text.strip().splitlines()[-1])
    assert np.isfinite(exported_error) and exported_error < 1e-5
    assert (tmp_path / "runs" / "nb_halfcheetah" / "policy.jax").is_file()
