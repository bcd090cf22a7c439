"""The notebooks are committed executed, and run top to bottom, headless: those that train
at the CI budget (``COT_GYM_NOTEBOOK_BUDGET=ci``), those that read results on the committed
ones."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
pytest.importorskip("matplotlib")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_notebooks_are_found():
    assert [p.name for p in NOTEBOOKS] == [
        "couplings.ipynb",
        "diversity.ipynb",
        "nfe_sweep.ipynb",
        "quickstart.ipynb",
        "realtime.ipynb",
    ]


#: What a committed output must not show: paths of the machine that executed it.
MACHINE_PATHS = re.compile(r"/tmp/|/home/|/root/|/work/|site-packages")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_committed_executed_with_its_figures(path):
    """Committed as `notebooks/execute.py` saves them: read on GitHub without running."""
    notebook = nbformat.read(path, as_version=4)
    code = [cell for cell in notebook.cells if cell.cell_type == "code"]
    assert [cell.execution_count for cell in code] == list(range(1, len(code) + 1)), (
        "not executed top to bottom in one kernel: run python notebooks/execute.py"
    )
    outputs = [o for cell in code for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), "no figure"
    # The text a reader sees (images are base64, where any letters can occur).
    shown = json.dumps(
        [o.get("text", "") for o in outputs]
        + [o.get("data", {}).get("text/plain", "") for o in outputs]
    )
    assert not MACHINE_PATHS.search(shown), MACHINE_PATHS.search(shown).group()


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs_at_ci_budget(path, tmp_path, monkeypatch):
    monkeypatch.setenv("COT_GYM_NOTEBOOK_BUDGET", "ci")
    monkeypatch.setenv("COT_GYM_NOTEBOOK_OUT", str(tmp_path / "run"))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    notebook = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": tmp_path}}
    )
    client.execute()
    outputs = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    images = [o for o in outputs if o.output_type == "display_data"]
    assert any("image/png" in o.data for o in images), "no figure"
    run = tmp_path / "run"
    if path.stem == "quickstart":
        assert any("image/gif" in o.data for o in images), "no rollout animation"
        assert (run / "cot.zip").is_file() and (run / "cfm.zip").is_file()
    if path.stem == "couplings":
        assert sum("image/png" in o.data for o in images) == 2, "pairings and transport figures"
        assert all((run / f"moons-{c}.zip").is_file() for c in ("independent", "ot", "cot"))
    if path.stem == "realtime":  # curves from the committed results, a rollout under delay
        assert sum("image/png" in o.data for o in images) == 3, "curves, frames, pusher paths"
    if path.stem in ("diversity", "nfe_sweep", "realtime"):  # they plot the committed results
        assert not run.exists()
    if path.stem == "diversity":
        assert sum("image/png" in o.data for o in images) == 3, "maze and push-T bars, paths"
