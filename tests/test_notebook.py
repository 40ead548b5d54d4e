"""notebooks/reproduce_li2010.py runs end to end (jupytext -> ipynb -> nbclient), small.

The notebook reads its budget from the environment; here 10 trials, one number of poses
and one real data set. Most of the time is XLA compiling the refinement (once for the
study, twice for the data set: two weightings), so it is in the slow tier
(``pytest -m slow tests/test_notebook.py``). Skip with ``JAXCAL_SKIP_NOTEBOOK=1``.
"""

import os
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "reproduce_li2010.py"
#: Seconds any one cell may take.
CELL_TIMEOUT = 600


def execute_notebook(
    path=NOTEBOOK,
    *,
    trials=10,
    n_poses="8",
    datasets="ali2019_kuka",
    timeout=CELL_TIMEOUT,
    save=None,
):
    """Convert the percent-format notebook and execute it in a fresh kernel; return it."""
    jupytext = pytest.importorskip("jupytext")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    nb = jupytext.read(path)
    env = {
        "JAXCAL_NOTEBOOK_TRIALS": str(trials),
        "JAXCAL_NOTEBOOK_N_POSES": n_poses,
        "JAXCAL_NOTEBOOK_DATASETS": datasets,
        "MPLBACKEND": "module://matplotlib_inline.backend_inline",  # figures as PNG outputs
    }
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # the kernel inherits this process's environment
    try:
        client = nbclient.NotebookClient(
            nb,
            timeout=timeout,
            kernel_name="python3",
            resources={"metadata": {"path": str(path.parent)}},
        )
        client.execute()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    if save is not None:
        import nbformat

        nbformat.write(nb, save)
    return nb


def _text(nb) -> str:
    out = []
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            if o.get("output_type") == "stream":
                out.append(o.get("text", ""))
            elif "data" in o and "text/plain" in o["data"]:
                out.append(o["data"]["text/plain"])
    return "\n".join(out)


@pytest.mark.slow
def test_notebook_executes(tmp_path):
    if os.environ.get("JAXCAL_SKIP_NOTEBOOK"):
        pytest.skip("JAXCAL_SKIP_NOTEBOOK is set")
    nb = execute_notebook(save=tmp_path / "reproduce_li2010.ipynb")
    text = _text(nb)
    assert "TRIALS = 10" in text
    assert "sigma_sum: median" in text
    assert "kronecker better than dual_quaternion" in text
    assert "In this run, 'kronecker more accurate than dual_quaternion'" in text
    images = sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))
    assert images >= 4  # the Figure 1 panels
    # Table 1: either computed or skipped with a message
    assert ("refined (paper weighting)" in text) or ("Table 1 skipped" in text)
