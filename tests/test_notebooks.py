"""The notebooks execute top to bottom with nbclient, small size (JAXCTC_SMALL=1), without error."""

import pathlib
import time

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))


def test_notebooks_present():
    names = [p.name for p in NOTEBOOKS]
    assert names == ["01_crane_ctc.ipynb", "02_underactuated_discretization.ipynb",
                     "03_batch_task_sets.ipynb", "04_gain_tuning.ipynb", "05_stability.ipynb",
                     "06_your_own_mechanism.ipynb", "07_stable_inversion.ipynb",
                     "08_input_bounds.ipynb"]
    for p in NOTEBOOKS:  # committed executed: every code cell has run
        nb = nbformat.read(p, as_version=4)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code and all(c.get("execution_count") for c in code), p.name
        assert not any(o.get("output_type") == "error" for c in code for o in c.get("outputs", [])), p.name


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path, monkeypatch):
    monkeypatch.setenv("JAXCTC_SMALL", "1")
    monkeypatch.setenv("JAXCTC_NOTEBOOK_OUT", str(tmp_path))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})
    t0 = time.perf_counter()
    client.execute()  # raises CellExecutionError on the first failing cell
    elapsed = time.perf_counter() - t0
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not any(o.get("output_type") == "error" for o in outputs)
    assert any("image/png" in o.get("data", {}) for o in outputs), "no figure was displayed"
    print(f"{path.name}: {elapsed:.1f} s")
