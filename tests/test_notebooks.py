"""The notebooks in notebooks/ are executed (small sizes), so they never rot.

Each notebook runs top to bottom with nbclient in a fresh kernel, with ``JAXLEAF_NOTEBOOK_SMALL=1``
(the notebooks shrink their runs) and the working directory ``notebooks/``. The kernel is *this*
interpreter (the venv's python): a throw-away kernelspec ``jaxleaf-test`` whose argv is
``sys.executable -m ipykernel_launcher`` is written to a temporary directory put first on
``JUPYTER_PATH``, so neither a user's own ``python3`` kernelspec nor a missing one (a clean clone
where ``make test`` just created .venv) matters, and nothing is installed anywhere. A first cell
injected at test time checks that the kernel's ``sys.executable`` is this interpreter.
"""

import json
import os
import sys

import pytest
from helpers import CACHE_DIR, NOTEBOOKS

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

#: notebook -> the pictures it must show at least
NAMES = {"quickstart.ipynb": 2, "write_a_model.ipynb": 2, "screen_margin.ipynb": 1}
KERNEL = "jaxleaf-test"


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory):
    root = tmp_path_factory.mktemp("jupyter")
    spec = root / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "jaxleaf test (this interpreter)", "language": "python"}))
    saved = {k: os.environ.get(k) for k in ("JUPYTER_PATH", "JAXLEAF_NOTEBOOK_SMALL",
                                            "JAXLEAF_CACHE_DIR", "MPLBACKEND")}
    old = os.environ.get("JUPYTER_PATH")
    os.environ["JUPYTER_PATH"] = os.pathsep.join([str(root)] + ([old] if old else []))
    os.environ["JAXLEAF_NOTEBOOK_SMALL"] = "1"
    # not the user's compilation cache: the test session's (tests/_proc_cache.py), which the
    # injected first cell switches on, so programs compiled by earlier processes are reused
    os.environ["JAXLEAF_CACHE_DIR"] = CACHE_DIR
    os.environ["MPLBACKEND"] = "Agg"
    yield
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def test_notebooks_committed_without_outputs():
    for name in NAMES:
        nb = nbformat.read(NOTEBOOKS / name, as_version=4)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert cell.outputs == [] and cell.execution_count is None, name


def _execute(name, timeout=240):
    """Run notebook ``name`` in the test kernel (after a cell checking the interpreter and the
    small size); returns the executed notebook."""
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    check = nbformat.v4.new_code_cell(
        "import os, sys\n"
        f"assert os.path.realpath(sys.executable) == os.path.realpath({sys.executable!r}), "
        "sys.executable\n"
        "assert os.environ.get('JAXLEAF_NOTEBOOK_SMALL') == '1'\n"
        "from jaxleaf.cli.main import enable_compilation_cache\n"
        "enable_compilation_cache()")
    nb.cells.insert(0, check)
    client = nbclient.NotebookClient(nb, kernel_name=KERNEL, timeout=timeout,
                                     resources={"metadata": {"path": str(NOTEBOOKS)}})
    client.execute()
    return nb


@pytest.mark.slow  # default tier under 10 min (~30 s for the three); make test-slow runs them
@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs(name, kernel_env):
    nb = _execute(name)
    images = sum(1 for c in nb.cells if c.cell_type == "code" for o in c.outputs
                 if "image/png" in o.get("data", {}) or "image/gif" in o.get("data", {}))
    assert images >= NAMES[name], f"{name}: only {images} pictures shown"
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "error"]
    assert not errors


#: the fitting notebooks (slow) -> text their outputs must contain, kernel timeout per cell (s)
FITS = {"fit_chemistry.ipynb": ("recovered", 300), "fit_shape.ipynb": ("stopped: converged", 600)}


@pytest.mark.slow
@pytest.mark.parametrize("name", FITS)
def test_fit_notebook_runs(name, kernel_env):
    """The fitting notebooks end to end at their small size; each asserts its own recovery."""
    text, timeout = FITS[name]
    nb = _execute(name, timeout)
    outs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.get("outputs", []))
    assert text in outs, outs[-2000:]
