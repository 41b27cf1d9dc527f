"""The examples run as a user runs them, so they cannot rot: examples/quickstart.py and examples/quickstart.ipynb."""
from __future__ import annotations

import subprocess
import sys

import pytest

from harness.cli import ENV, ROOT


def test_quickstart_script(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "quickstart.py"), str(tmp_path)], cwd=tmp_path,
                       capture_output=True, text=True, env=ENV, timeout=180)
    assert r.returncode == 0, r.stderr
    assert "certified" in r.stdout and "sim: 20 steps" in r.stdout and "a bad scenario says what is wrong: " \
        "problem.delta: must be positive, got -1" in r.stdout
    assert {"workspace.png", "agent_2_tube.png", "trajectory.csv"} <= {p.name for p in tmp_path.iterdir()}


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
