"""What the tests share: paths and the CLI runner (cli), the in-memory bus (bus), the hand-started cluster of real
processes (cluster), the recording reader (rrd) and the one bit-for-bit comparison with `sim` (equal). The fixtures
built on them are in tests/conftest.py; test modules import from here, never from each other."""
