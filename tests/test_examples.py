"""The examples run as a user runs them, so they cannot rot: examples/quickstart.py and examples/quickstart.ipynb."""
from __future__ import annotations

import sys

import pytest

from harness.background import Job
from harness.cli import ROOT


# `python examples/quickstart.py OUT` from a folder of its own, OUT = out/ in it: started at collection, on the
# CPU time the other tests leave idle (harness/background.py)
QUICKSTART = Job("quickstart", lambda d: [[sys.executable, str(ROOT / "examples" / "quickstart.py"), str(d / "out")]],
                 in_folder=True)


@pytest.mark.background(QUICKSTART)
def test_quickstart_script(background):
    stdout = (background / "0.stdout").read_text()  # it exited 0
    assert "certified" in stdout and "sim: 20 steps" in stdout and "a bad scenario says what is wrong: " \
        "problem.delta: must be positive, got -1" in stdout
    assert {"workspace.png", "agent_2_tube.png", "trajectory.csv"} <= {p.name for p in (background / "out").iterdir()}


def test_quickstart_notebook(tmp_path):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    nb = nbformat.read(ROOT / "examples" / "quickstart.ipynb", as_version=4)
    nbclient.NotebookClient(nb, timeout=180, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") + o.get("data", {}).get("text/plain", "") for o in outputs)
    assert "certified" in text and "sim: 20 steps" in text and "a bad scenario says what is wrong: problem" in text
    assert sum("image/png" in o.get("data", {}) for o in outputs) == 2  # the figures, inline
