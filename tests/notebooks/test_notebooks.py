"""Every tutorial notebook runs top to bottom (executed with the interpreter that runs the tests)."""

import json
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_is_valid_with_a_unique_id_per_cell(path):
    notebook = nbformat.read(path, as_version=4)
    nbformat.validate(notebook)  # nbformat >= 4.5 requires cell ids
    ids = [cell.get("id") for cell in notebook.cells]
    assert all(ids) and len(set(ids)) == len(ids), f"{path.name}: cell ids {ids}"
    assert nbformat.validator.normalize(notebook)[0] == 0  # nothing for nbformat to repair


def test_your_robot_notebook_is_under_40_lines_of_code():
    """Notebook 05 promises a model file to a planned GIF in under 40 lines (blank and comment lines not counted)."""
    notebook = nbformat.read(ROOT / "notebooks" / "05_your_robot.ipynb", as_version=4)
    code = [line for cell in notebook.cells if cell.cell_type == "code" for line in cell.source.splitlines()]
    assert len([line for line in code if line.strip() and not line.strip().startswith("#")]) < 40


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs_top_to_bottom(path, tmp_path, monkeypatch):
    # a kernel spec bound to this interpreter, whatever PATH says
    spec = tmp_path / "kernels" / "aiflow-test"
    spec.mkdir(parents=True)
    argv = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    (spec / "kernel.json").write_text(json.dumps({"argv": argv, "display_name": "aiflow", "language": "python"}))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    notebook = nbformat.read(path, as_version=4)
    resources = {"metadata": {"path": str(ROOT)}}
    client = NotebookClient(notebook, timeout=300, kernel_name="aiflow-test", resources=resources)
    client.execute()
    errors = [
        o for c in notebook.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"
    ]
    assert not errors
