"""The harness's own checks can fail: assert_equals_sim tells apart what differs in a single bit."""
from __future__ import annotations

import numpy as np
import pytest

from harness.equal import assert_bits_equal, assert_equals_sim

HEAD = "t,agent,x_0,x_1\n"


def run_dir(tmp_path, name: str, body: str):
    d = tmp_path / name
    d.mkdir()
    (d / "trajectory.csv").write_text(HEAD + body)
    return d


def test_equal_runs_pass_and_a_single_bit_fails(tmp_path):
    x = 0.1 + 0.2
    sim = run_dir(tmp_path, "sim", f"0.0,1,{x!r},nan\n0.1,1,-1.5,2.0\n")
    assert_equals_sim(run_dir(tmp_path, "same", f"0.0,1,{x!r},nan\n0.1,1,-1.5,2.0\n"), sim)  # NaN equals NaN
    bit = float(np.nextafter(x, 1.0))  # the next float: the last bit differs
    with pytest.raises(AssertionError, match="row 0 x_0"):
        assert_equals_sim(run_dir(tmp_path, "bit", f"0.0,1,{bit!r},nan\n0.1,1,-1.5,2.0\n"), sim)
    assert abs(bit - x) < 1e-15  # well inside any tolerance


@pytest.mark.parametrize("body, match", [
    ("0.0,1,0.30000000000000004,nan\n", "shape"),  # a row missing
    ("0.0,1,0.30000000000000004,nan\n0.1,1,-1.5,-0.0\n0.1,1,-1.5,2.0\n", "shape"),  # a row too many
    ("0.0,1,0.30000000000000004,nan\n0.1,1,-1.5,-2.0\n", "row 1 x_1"),
    ("0.0,1,0.30000000000000004,1.0\n0.1,1,-1.5,2.0\n", "row 0 x_1"),  # a number for NaN
    ("0.0,2,0.30000000000000004,nan\n0.1,1,-1.5,2.0\n", "row 0 agent"),
])
def test_any_difference_fails(tmp_path, body, match):
    sim = run_dir(tmp_path, "sim", "0.0,1,0.30000000000000004,nan\n0.1,1,-1.5,2.0\n")
    with pytest.raises(AssertionError, match=match):
        assert_equals_sim(run_dir(tmp_path, "got", body), sim)


def test_a_column_of_another_name_or_a_zero_of_another_sign_fails(tmp_path):
    sim = run_dir(tmp_path, "sim", "0.0,1,0.0,1.0\n")
    other = tmp_path / "other"
    other.mkdir()
    (other / "trajectory.csv").write_text("t,agent,x_0,w_0\n0.0,1,0.0,1.0\n")
    with pytest.raises(AssertionError, match="columns"):
        assert_equals_sim(other, sim)
    with pytest.raises(AssertionError, match="row 0 x_0"):
        assert_equals_sim(run_dir(tmp_path, "neg", "0.0,1,-0.0,1.0\n"), sim)
    with pytest.raises(AssertionError, match="no row"):
        assert_equals_sim(run_dir(tmp_path, "e1", ""), run_dir(tmp_path, "e2", ""))
    with pytest.raises(AssertionError, match="shape"):
        assert_bits_equal(np.zeros((2, 3)), np.zeros((3, 2)), ["a", "b", "c"], "rows")


def test_a_process_that_fills_its_stderr_does_not_block_and_its_failure_says_what_it_wrote(tmp_path):
    """Cluster's processes write to files: 1 MiB of stderr (a pipe read at the end holds 64 KiB) does not block
    the child, and wait() fails naming the process, its exit code and what it wrote, with the others' stderr."""
    import sys
    import time
    from harness.cluster import Cluster
    c = Cluster(tmp_path / "c", ids=(1,))
    try:
        c.spawn("loud", [sys.executable, "-c", "import sys; sys.stderr.write('x' * 2**20 + 'the end'); sys.exit(3)"])
        c.spawn("quiet", [sys.executable, "-c", "import sys; print('out'); sys.stderr.write('quiet here')"])
        c.procs["loud"].wait(timeout=30)  # with a pipe nobody reads, it would block in its write
        c.procs["quiet"].wait(timeout=30)
        with pytest.raises(pytest.fail.Exception, match=r"loud exited 3: \[1028583 characters before\] x+the end; "
                                                        r"the others: \{'quiet': 'quiet here'\}"):
            c.wait(timeout=30)
        assert c.stdout("quiet") == "out\n" and c.stderr("loud").endswith("the end")
        c.kill_9("quiet")
        assert "quiet" not in c.procs
        c.spawn("loud", [sys.executable, "-c", "import time; time.sleep(60)"])  # a restart: files of its own
        t0 = time.monotonic()
        c.kill_9("loud")
        assert time.monotonic() - t0 < 10 and c.stderr("loud") == ""  # the new one's file
        assert (c.logs / "loud.0.stderr").stat().st_size > 2**20  # the first one's, kept
    finally:
        c.kill()
