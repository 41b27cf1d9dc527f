"""One disk cache (designs, built and compiled solvers) per test session, shared with the
processes the tests start, so that a run never depends on what an earlier one left behind."""
import os
import shutil
import tempfile

_CACHE = tempfile.mkdtemp(prefix="tubempc-test-cache-")
os.environ["TUBEMPC_CACHE"] = _CACHE


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(_CACHE, ignore_errors=True)
