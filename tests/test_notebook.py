"""notebooks/quickstart.ipynb runs end to end in a real Jupyter kernel (nbclient + ipykernel), and
the outputs committed with it are the ones it prints today.

    python tests/test_notebook.py     # re-executes the notebook and stores its outputs
"""

import copy
import os
import re
import sys

import pytest

if __name__ == "__main__":  # Run as a script from anywhere: the repository on the path.
  sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from tests.conftest import ROOT, fast_compile_env  # noqa: E402

nbformat = pytest.importorskip("nbformat", reason="test extra: pip install -e '.[test]'")
nbclient = pytest.importorskip("nbclient", reason="test extra: pip install -e '.[test]'")

PATH = os.path.join(ROOT, "notebooks", "quickstart.ipynb")
_NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def execute(nb, cwd: str):
  """Runs every cell of `nb` in place, in a kernel started in `cwd`, with the suite's XLA
  flags (the kernel inherits this process's environment)."""
  os.environ["XLA_FLAGS"] = fast_compile_env()["XLA_FLAGS"]
  nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                          resources={"metadata": {"path": cwd}}).execute()
  return nb


def stream_text(cell) -> str:
  return "".join(o.get("text", "") for o in cell.get("outputs", [])
                 if o.get("output_type") == "stream")


def same_printout(stored: str, fresh: str, rtol: float = 1e-2, atol: float = 2e-3) -> bool:
  """The same text with the same numbers, up to float noise (another CPU's vector units may
  round the last printed digit differently)."""
  if _NUMBER.sub("#", stored) != _NUMBER.sub("#", fresh):
    return False
  pairs = zip(_NUMBER.findall(stored), _NUMBER.findall(fresh))
  return all(abs(float(a) - float(b)) <= atol + rtol * abs(float(a)) for a, b in pairs)


def test_same_printout_by_hand():
  assert same_printout("loss 1.333 at step 6000\n", "loss 1.334 at step 6000\n")
  assert not same_printout("loss 1.333 at step 6000\n", "loss 1.433 at step 6000\n")
  assert not same_printout("actions [20 3]", "actions [20 4]")
  assert not same_printout("model total", "floor total")


@pytest.mark.slow
def test_quickstart_notebook_executes_from_its_folder_and_its_stored_outputs_are_current(monkeypatch):
  monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))  # restored afterwards
  stored = nbformat.read(PATH, as_version=4)
  # From notebooks/ (where Jupyter starts when the notebook is opened there).
  fresh = execute(copy.deepcopy(stored), os.path.dirname(PATH))
  code = lambda nb: [c for c in nb.cells if c.cell_type == "code"]
  outputs = [o for c in code(fresh) for o in c.get("outputs", [])]
  assert not [o for o in outputs if o.get("output_type") == "error"]
  text = "".join(stream_text(c) for c in code(fresh))
  assert "model chemistry per trial" in text and "Bayes-model actions" in text
  assert any("image/png" in o.get("data", {}) for o in outputs)  # the plot was drawn
  stale = [i for i, (a, b) in enumerate(zip(code(stored), code(fresh)))
           if not same_printout(stream_text(a), stream_text(b))]
  assert not stale, (
      f"the stored outputs of code cells {stale} are not what the notebook prints today "
      "(or it was committed without outputs): run `python tests/test_notebook.py`")
  assert any("image/png" in o.get("data", {}) for c in code(stored) for o in c.get("outputs", []))


if __name__ == "__main__":
  notebook = execute(nbformat.read(PATH, as_version=4), os.path.dirname(PATH))
  nbformat.write(notebook, PATH)
  print(f"wrote {PATH} with its outputs")
