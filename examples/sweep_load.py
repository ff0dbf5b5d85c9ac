#!/usr/bin/env python3
"""A 10 000-variant sweep of Monza over REST, and single optimizations while it runs.

Starts `raceline serve` on 127.0.0.1 (the binary given, default target/release/raceline),
sends Monza once to learn its hash and warm the line stage, then streams
`POST /v1/sweep` by hash (`accel_mps2` from 5 to 14.999 by 0.001: 10 000 variants,
metrics only) while another thread sends single optimizations that must run their line
stage (each a new `margin_m`), one every 0.25 s. Prints the sweep's wall time and
variants/s alone and with the singles, and the singles' median and worst latency, during
the sweep and alone (the same requests with nothing else running). Measured, not asserted:
machines here are shared.

    python3 examples/sweep_load.py [BINARY] [TRACKS_DIR]
"""
import json
import os
import statistics
import sys
import threading
import time
import urllib.request

import local_server

binary = sys.argv[1] if len(sys.argv) > 1 else "target/release/raceline"
tracks = sys.argv[2] if len(sys.argv) > 2 else os.environ.get("RACELINE_TRACKS", "../shared/tracks")


server, http, _ = local_server.start(binary)
base = f"http://127.0.0.1:{http}"


def post(path, body, timeout=120):
    req = urllib.request.Request(base + path, data=json.dumps(body).encode(),
                                 headers={"content-type": "application/json"})
    return urllib.request.urlopen(req, timeout=timeout)


try:
    for _ in range(200):
        try:
            urllib.request.urlopen(base + "/healthz", timeout=1)
            break
        except OSError:
            time.sleep(0.05)
    csv = open(os.path.join(tracks, "Monza.csv")).read()
    doc = json.load(post("/v1/optimize?include=metrics", {"track": {"csv": csv}}))
    track = {"hash": doc["track_hash"]}

    def single(k):
        t0 = time.perf_counter()
        json.load(post("/v1/optimize?include=metrics", {"track": track, "vehicle": {"margin_m": 0.001 * k}}))
        return (time.perf_counter() - t0) * 1e3

    alone = [single(k) for k in range(1, 11)]
    sweep = {"track": track, "vary": {"accel_mps2": {"from": 5, "to": 14.999, "step": 0.001}}}

    def run_sweep(body):
        t0 = time.perf_counter()
        n = sum(1 for _ in post("/v1/sweep", body))
        return n, time.perf_counter() - t0

    n, wall = run_sweep(sweep)
    print(f"sweep alone: {n} variants in {wall:.2f} s, {n / wall:.0f} variants/s")
    # the same sweep (other accelerations: no line of it is cached yet but the first) with a
    # single optimization every 0.25 s
    during, done = [], threading.Event()

    def singles():
        k = 100
        while not done.wait(0.25):
            during.append(single(k))
            k += 1

    t = threading.Thread(target=singles)
    t.start()
    n, wall = run_sweep({**sweep, "vehicle": {"brake_mps2": 19}})
    done.set()
    t.join()
    print(f"sweep with singles: {n} variants in {wall:.2f} s, {n / wall:.0f} variants/s")
    print(f"single optimize (line stage + speed stage) alone: median {statistics.median(alone):.1f} ms, "
          f"max {max(alone):.1f} ms over {len(alone)}")
    print(f"single optimize during the sweep: median {statistics.median(during):.1f} ms, "
          f"max {max(during):.1f} ms over {len(during)}")
finally:
    server.terminate()
    server.wait()
