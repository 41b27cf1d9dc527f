"""One disk cache (designs, built and compiled solvers) per test session, shared with the
processes the tests start, so that a run never depends on what an earlier one left behind;
and the fixtures built on tests/harness."""
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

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


# the reference runs of `tubempc sim` every "equals sim" of the paper run is held to, one per session, in a
# folder of their own
_SIMS_DIR = Path(tempfile.mkdtemp(prefix="tubempc-test-sims-"))
_SIMS: dict[str, tuple[Path, subprocess.Popen]] = {}
# simulated seconds of the short paper run: 30 sampling steps (every agent plans, every neighbour's plan arrives,
# the priorities take turns), for the tests whose property is about the transport (start order, a router, TLS)
# and not about the run's length; the full 10 s run is test_runtime's test_run_lockstep_equals_sim, the hosts'
# tests and those that inject garbage or intruders for as long as the run lasts
SHORT = 3.0


def _short_paper() -> Path:
    p = _SIMS_DIR / "paper-short.toml"
    if not p.exists():
        text = PAPER.read_text()
        assert text.count("duration = 10.0") == 1
        p.write_text(text.replace("duration = 10.0", f"duration = {SHORT}"))
    return p


def _start_sim(name: str, scenario: Path) -> tuple[Path, subprocess.Popen]:
    """`tubempc sim SCENARIO` into _SIMS_DIR/name, started once (in the background)."""
    if name not in _SIMS:
        out = _SIMS_DIR / name
        with open(_SIMS_DIR / f"{name}.stderr", "w") as err:
            _SIMS[name] = out, subprocess.Popen(EXE + ["sim", str(scenario), "--out", str(out), "--rerun", "off"],
                                                cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=err)
    return _SIMS[name]


def _sim(name: str, scenario: Path) -> Path:
    out, p = _start_sim(name, scenario)
    code = p.wait(timeout=280)
    assert code == 0, f"tubempc sim {scenario} exited {code}: {(_SIMS_DIR / f'{name}.stderr').read_text()}"
    return out


def pytest_configure(config):
    config.addinivalue_line("markers", "background(job): the test waits on a harness.background.Job, started at "
                            "collection on the idle CPU time; such tests run last")


def _jobs(items) -> list:
    return [m.args[0] for item in items for m in item.iter_markers("background")]


def pytest_collection_modifyitems(session, config, items):
    """The tests that wait on a background job run last (in their order): their job has the whole suite's idle
    CPU time to get done in."""
    items.sort(key=lambda item: bool(_jobs([item])))  # stable


def pytest_collection_finish(session):
    """The reference sims the collected tests ask for start at once, beside the first tests (a sim is one
    process; the tests are one after the other): a test that needs one waits only for what is left of it.
    The background jobs start too, at the lowest priority (harness/background.py)."""
    if session.config.option.collectonly:
        return
    used = {n for item in session.items for n in getattr(item, "fixturenames", ())}
    if "sim_out" in used:
        _start_sim("sim", PAPER)
    if "short_sim_out" in used:
        _start_sim("short-sim", _short_paper())
    for job in _jobs(session.items):
        job.start(_SIMS_DIR)


def pytest_sessionfinish(session, exitstatus):
    for _, p in _SIMS.values():
        if p.poll() is None:
            p.kill()
            p.wait()
    for job in _jobs(getattr(session, "items", [])):
        job.kill()
    shutil.rmtree(_SIMS_DIR, ignore_errors=True)
    shutil.rmtree(_CACHE, ignore_errors=True)


@pytest.fixture(scope="session")
def sim_out():
    """`tubempc sim` of the paper scenario: the run directory every "equals sim" of the paper run is held to."""
    return _sim("sim", PAPER)


@pytest.fixture(scope="session")
def short_paper():
    """The paper scenario lasting SHORT s (nothing else changed), as a file."""
    return _short_paper()


@pytest.fixture(scope="session")
def short_sim_out():
    """`tubempc sim` of short_paper: what every "equals sim" of a short paper run is held to."""
    return _sim("short-sim", _short_paper())


@pytest.fixture
def background(request):
    """The folder of the test's background job (its `background` mark), once every process of it exited 0."""
    (mark,) = request.node.iter_markers("background")
    return mark.args[0].wait(_SIMS_DIR, timeout=280)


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
