"""One disk cache (designs, built and compiled solvers) per test session, shared with the
processes the tests start, so that a run never depends on what an earlier one left behind."""
import os
import shutil
import tempfile

_CACHE = tempfile.mkdtemp(prefix="tubempc-test-cache-")
os.environ["TUBEMPC_CACHE"] = _CACHE


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(_CACHE, ignore_errors=True)

# The default solver (sqpmethod-auto) starts no background compiler in the tests: each generated
# scenario would compile its own libraries, hundreds of gcc runs on an empty CI cache, for runs that
# are bit-identical without them.  Tests that use the compiled path ask for it (sqpmethod-c, or
# TUBEMPC_COMPILE=on in test_compile.py).
os.environ["TUBEMPC_COMPILE"] = "off"
