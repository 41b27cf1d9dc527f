"""CPU per message of a bare zenoh-python subscriber: a callback on Zenoh's receive thread (indirect=False) against
one on zenoh-python's callback thread (the default), two processes on loopback, 1500 messages of 250 bytes at
500 per second, alternating, two rounds.

    .venv/bin/python bench/bench_callbacks.py          # WORK=1: the callback also sums range(200)
"""
import os, sys, time, subprocess, zenoh, threading, resource
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent.parent))
from tubempc.protocol.net import config, free_ports, open_session
def sub(port, indirect, n):
    s = open_session(config([f"tcp/127.0.0.1:{port}"], []))
    got = [0]; done = threading.Event()
    work = os.environ.get("WORK") == "1"
    def cb(sample):
        b = sample.payload.to_bytes()
        if work:
            sum(range(200))
        got[0] += 1
        if got[0] >= n:
            done.set()
    h = zenoh.handlers.Callback(cb, indirect=indirect)
    d = s.declare_subscriber("zb/x", h)
    print("ready", flush=True)
    c0 = time.process_time(); t0 = time.monotonic()
    done.wait(120)
    c1 = time.process_time()
    print(f"indirect={indirect} work={work}: {1e6 * (c1 - c0) / n:.1f} us CPU per message", flush=True)
    d.undeclare(); s.close()
def pub(port, n):
    s = open_session(config([], [f"tcp/127.0.0.1:{port}"]))
    p = s.declare_publisher("zb/x", express=True)
    time.sleep(1.0)
    for k in range(n + 500):
        p.put(b"x" * 250)
        time.sleep(0.002)
    s.close()
if len(sys.argv) > 1 and sys.argv[1] == "sub":
    sub(int(sys.argv[2]), sys.argv[3] == "1", int(sys.argv[4]))
elif len(sys.argv) > 1 and sys.argv[1] == "pub":
    pub(int(sys.argv[2]), int(sys.argv[3]))
else:
    n = 1500
    for r in range(2):
        for ind in ("1", "0"):
            port, = free_ports(1)
            a = subprocess.Popen([sys.executable, __file__, "sub", str(port), ind, str(n)], stdout=subprocess.PIPE, text=True)
            a.stdout.readline()
            b = subprocess.Popen([sys.executable, __file__, "pub", str(port), str(n)])
            print(a.stdout.readline().strip(), flush=True)
            a.wait(); b.kill(); b.wait()
