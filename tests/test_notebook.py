"""notebooks/quickstart.ipynb runs end to end in a real Jupyter kernel (nbclient + ipykernel)."""

import os

import pytest

from tests.conftest import ROOT, fast_compile_env

nbformat = pytest.importorskip("nbformat", reason="test extra: pip install -e '.[test]'")
nbclient = pytest.importorskip("nbclient", reason="test extra: pip install -e '.[test]'")


@pytest.mark.slow
def test_quickstart_notebook_executes(monkeypatch):
  # The kernel inherits this process's environment; it only has to run (`fast_compile_env`).
  monkeypatch.setenv("XLA_FLAGS", fast_compile_env()["XLA_FLAGS"])
  path = os.path.join(ROOT, "notebooks", "quickstart.ipynb")
  nb = nbformat.read(path, as_version=4)
  client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                   resources={"metadata": {"path": ROOT}})
  client.execute()
  outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
  assert not [o for o in outputs if o.get("output_type") == "error"]
  text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
  assert "model chemistry per trial" in text and "action probabilities" in text
  assert any("image/png" in o.get("data", {}) for o in outputs)  # the plot was drawn
