"""One disk cache (designs, built and compiled solvers) per test session, shared with the
processes the tests start, so that a run never depends on what an earlier one left behind;
and the fixtures built on tests/harness."""
import os
import shutil
import subprocess
import tempfile

import pytest

_CACHE = tempfile.mkdtemp(prefix="tubempc-test-cache-")
os.environ["TUBEMPC_CACHE"] = _CACHE  # before harness.cli copies the environment for the processes it starts
# The default solver (sqpmethod-auto) starts no background compiler in the tests: each generated
# scenario would compile its own libraries, hundreds of gcc runs on an empty CI cache, for runs that
# are bit-identical without them.  Tests that use the compiled path ask for it (sqpmethod-c, or
# TUBEMPC_COMPILE=on in test_compile.py).
os.environ["TUBEMPC_COMPILE"] = "off"

from harness.cli import ENV, EXE, PAPER, ROOT  # noqa: E402
from harness.cluster import Cluster  # noqa: E402


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(_CACHE, ignore_errors=True)


@pytest.fixture(scope="session")
def sim_out(tmp_path_factory):
    """`tubempc sim` of the paper scenario: the run directory every "equals sim" of the paper run is held to."""
    out = tmp_path_factory.mktemp("sim")
    subprocess.run(EXE + ["sim", str(PAPER), "--out", str(out), "--rerun", "off"], check=True, cwd=ROOT, env=ENV,
                   capture_output=True)
    return out


# simulated seconds of the short paper run: 30 sampling steps (every agent plans, every neighbour's plan arrives,
# the priorities take turns), for the tests whose property is about the transport (start order, a router, TLS,
# garbage and intruders on the keys) and not about the run's length; the full 10 s run is test_runtime's
# test_run_lockstep_equals_sim (and the hosts' tests)
SHORT = 3.0


@pytest.fixture(scope="session")
def short_paper(tmp_path_factory):
    """The paper scenario lasting SHORT s (nothing else changed), as a file."""
    p = tmp_path_factory.mktemp("short") / "paper-short.toml"
    text = PAPER.read_text()
    assert text.count("duration = 10.0") == 1
    p.write_text(text.replace("duration = 10.0", f"duration = {SHORT}"))
    return p


@pytest.fixture(scope="session")
def short_sim_out(tmp_path_factory, short_paper):
    """`tubempc sim` of short_paper: what every "equals sim" of a short paper run is held to."""
    out = tmp_path_factory.mktemp("short-sim")
    subprocess.run(EXE + ["sim", str(short_paper), "--out", str(out), "--rerun", "off"], check=True, cwd=ROOT,
                   env=ENV, capture_output=True)
    return out


@pytest.fixture
def cluster(tmp_path):
    """cluster(**kw) makes a Cluster (harness/cluster.py) under tmp_path; every process of each is killed after."""
    made = []

    def make(**kw):
        c = Cluster(tmp_path / f"c{len(made)}", **kw)
        made.append(c)
        return c
    yield make
    for c in made:
        c.kill()


@pytest.fixture(scope="module")
def scn():
    """The paper scenario, loaded."""
    from tubempc.problem import scenario
    return scenario.load(PAPER)


@pytest.fixture(scope="module")
def des(scn):
    """Its design."""
    from tubempc.problem.tube import design
    return design(scn)
