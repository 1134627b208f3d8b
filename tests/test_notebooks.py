"""Every notebook runs top to bottom (at a reduced size) in a fresh kernel."""

import glob
import json
import os
import sys

import pytest

from conftest import SHARED

NOTEBOOKS = sorted(glob.glob(os.path.join(os.path.dirname(__file__), "..", "notebooks",
                                          "*.ipynb")))


@pytest.fixture(scope="module")
def kernel(tmp_path_factory):
    """A kernelspec for this interpreter (the one the tests run in), in a private path."""
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    root = tmp_path_factory.mktemp("jupyter")
    spec = root / "kernels" / "jaxcgt-test"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "jaxcgt tests", "language": "python"}))
    return nbclient, str(root)


def test_the_notebooks_are_the_five_the_readme_lists():
    names = [os.path.basename(p) for p in NOTEBOOKS]
    assert names == ["01_quickstart.ipynb", "02_animation.ipynb", "03_how_cgt_works.ipynb",
                     "04_packets_culling_mailboxing.ipynb", "05_differentiable.ipynb"]
    with open(os.path.join(os.path.dirname(__file__), "..", "README.md")) as fh:
        readme = fh.read()
    assert all(name.removesuffix(".ipynb") in readme for name in names)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[os.path.basename(p) for p in NOTEBOOKS])
def test_notebook_runs(path, kernel, tmp_path, monkeypatch):
    nbclient, jupyter_path = kernel
    import nbformat

    monkeypatch.setenv("JUPYTER_PATH", jupyter_path)
    monkeypatch.setenv("JAXCGT_NOTEBOOK_TEST", "1")
    monkeypatch.setenv("JAXCGT_SHARED", os.path.abspath(SHARED))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), \
        "notebooks are stored without outputs"
    client = nbclient.NotebookClient(nb, kernel_name="jaxcgt-test", timeout=600,
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
