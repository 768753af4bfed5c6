"""Benchmarks of the Python client (docs/PERFORMANCE.md, "Python client"); not tests.

    python3 clients/python/bench.py closures CONFIG PUBLISHER [--rate 1000] [--count 10000]
        Starts PUBLISHER (the Rust example ``closure_publisher``: CONFIG RATE COUNT) on a
        prefix no mapper serves and receives its closures with ``Client.closures()`` in the
        usual ``wait`` loop: the share received, losses, order, and the delivery latency
        (publisher's ``sent_ns`` to the Python receipt, CLOCK_MONOTONIC).
    python3 clients/python/bench.py queries CONFIG [--seq 150] [--k 5] [--count 5000]
        ``query_seq`` round trips against the running mapper of CONFIG, one after the other:
        p50 / p90 / p99 / max in microseconds.

Run both through scripts/bench-python-client.sh, which builds and starts what they need.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from dejavu_client import Client  # noqa: E402


def percentiles(us: np.ndarray) -> str:
    p50, p90, p99 = np.percentile(us, [50, 90, 99])
    return f"p50 {p50:.0f} us, p90 {p90:.0f} us, p99 {p99:.0f} us, max {us.max():.0f} us"


def closures(a: argparse.Namespace) -> int:
    client = Client(a.config, name="dejavu-bench-python-receiver")
    pub = subprocess.Popen([a.publisher, a.config, str(a.rate), str(a.count)],
                           stdout=subprocess.PIPE, text=True)
    seen = np.zeros(a.count, dtype=bool)
    latency = []
    dup = out_of_order = 0
    last = -1
    idle_since = None
    t0 = time.monotonic()
    while True:
        client.wait(0.2)
        now_ns = time.monotonic_ns()
        batch = client.closures()
        for c in batch:
            if c.query_seq >= a.count or seen[c.query_seq]:
                dup += 1
                continue
            seen[c.query_seq] = True
            out_of_order += c.query_seq < last
            last = c.query_seq
            latency.append(now_ns - c.sent_ns)
        if seen.all():
            break
        if pub.poll() is not None:
            idle_since = idle_since or time.monotonic()
            if batch:
                idle_since = time.monotonic()
            if time.monotonic() - idle_since > 2.0:
                break
    secs = time.monotonic() - t0
    pub_out, _ = pub.communicate()
    got = int(seen.sum())
    print(pub_out.strip())
    print(
        f"received {got} of {a.count} closures ({100.0 * got / a.count:.2f} %), "
        f"{a.count - got} lost, {dup} duplicates, {out_of_order} out of order, in {secs:.2f} s"
    )
    if latency:
        print("delivery latency (publisher send -> Python receipt): "
              + percentiles(np.array(latency) / 1e3))
    return 0 if got == a.count and pub.returncode == 0 else 1


def queries(a: argparse.Namespace) -> int:
    client = Client(a.config, name="dejavu-bench-python-queries", closures=False)
    for _ in range(100):  # warm-up: ports, caches
        client.query_seq(a.seq, a.k)
    rtt = np.empty(a.count)
    cpu0 = time.process_time()
    for i in range(a.count):
        t = time.perf_counter_ns()
        r = client.query_seq(a.seq, a.k)
        rtt[i] = time.perf_counter_ns() - t
    cpu_us = (time.process_time() - cpu0) / a.count * 1e6
    assert len(r.matches) == a.k, r
    print(f"query_seq({a.seq}, k={a.k}) round trip over {a.count} queries "
          f"(map of {r.stats.frames} frames, dim {r.stats.dim}): {percentiles(rtt / 1e3)}; "
          f"the Python process's CPU time {cpu_us:.0f} us per query")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    c = sub.add_parser("closures")
    c.add_argument("config")
    c.add_argument("publisher")
    c.add_argument("--rate", type=float, default=1000.0)
    c.add_argument("--count", type=int, default=10000)
    q = sub.add_parser("queries")
    q.add_argument("config")
    q.add_argument("--seq", type=int, default=150)
    q.add_argument("--k", type=int, default=5)
    q.add_argument("--count", type=int, default=5000)
    a = ap.parse_args()
    return closures(a) if a.what == "closures" else queries(a)


if __name__ == "__main__":
    sys.exit(main())
