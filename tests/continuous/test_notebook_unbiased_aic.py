"""notebooks/02_unbiased_active_inference.ipynb runs top to bottom (nbclient, kernel on this interpreter)."""

import json
import os
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_unbiased_active_inference_notebook_runs_top_to_bottom(tmp_path, monkeypatch):
    notebook = nbformat.read(ROOT / "notebooks" / "02_unbiased_active_inference.ipynb", as_version=4)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # a kernel spec that runs the kernel on the interpreter running the tests, found through JUPYTER_PATH
    spec_dir = tmp_path / "kernels" / "aiflow-test"
    spec_dir.mkdir(parents=True)
    argv = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    (spec_dir / "kernel.json").write_text(json.dumps({"argv": argv, "display_name": "aiflow", "language": "python"}))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path))
    client = NotebookClient(
        notebook, timeout=300, kernel_name="aiflow-test", resources={"metadata": {"path": str(ROOT)}}
    )
    client.execute()
    outputs = "".join(
        out.get("text", "") for cell in notebook.cells if cell.cell_type == "code" for out in cell.get("outputs", [])
    )
    assert "AIC belief: -0.304" in outputs
