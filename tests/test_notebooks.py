"""Execute every notebook in notebooks/ end to end, on a small mesh.

The notebooks are thin (they call the library), so what this checks is that the documented workflows run
as written: each notebook is executed with nbclient in a fresh kernel (the "python3" kernel of the test
environment), from the notebooks/ folder as working directory, with the environment variables that make
it small: 5 segments per phase, only the nominal case and scenario 1 in notebook 01, one 2 x 2 sweep (of
scenario 2, 5 segments: the single-case program that tests/test_sweeps.py compiles) in notebook 02.
The executed copy and every figure go to the test's temporary folder, never into the repository. The
suite's cache (tests/conftest.py) reaches the kernels through the environment, so a kernel loads the
programs that another process of the suite compiled before.
"""

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
# Generous: a cold cell compiles one or two full VLM-1 solves, slow on a small shared CPU; the limit is
# there to stop a hung kernel, not to time the notebooks.
CELL_TIMEOUT_S = 900
# 5 segments: the same mesh as tests/test_cli.py, tests/test_vlm1.py and tests/test_sweeps.py, so that the
# notebook kernels and those tests share compiled programs through the suite's cache (tests/conftest.py
# runs test_sweeps.py first, on the worker that then runs this file).
SMALL = {
    "STAGEJAX_NB_SEGMENTS": "5",
    "STAGEJAX_NB_QUICK": "1",
    "STAGEJAX_NB_GRID": "2",
    "STAGEJAX_NB_SWEEPS": "2",
}


def test_notebooks_exist():
    names = {p.name for p in NOTEBOOKS}
    assert {"01_vlm1_staging.ipynb", "02_technology_sweeps.ipynb", "03_your_own_vehicle.ipynb"} <= names


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(path, tmp_path, monkeypatch):
    for key, value in SMALL.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setenv("STAGEJAX_NB_OUT", str(tmp_path / "figures"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=CELL_TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOK_DIR)}},
    )
    try:
        client.execute()
    finally:
        nbformat.write(nb, tmp_path / path.name)
    errors = [
        out
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if out.get("output_type") == "error"
    ]
    assert not errors, f"{path.name}: {errors[0].get('ename')}: {errors[0].get('evalue')}"
