#!/usr/bin/env python3
"""Sweeps whose clients read nothing of them: the server's resident memory.

Starts `raceline serve` on 127.0.0.1 (the binary given, default target/release/raceline;
the extra arguments go to `serve`), sends Monza once to learn its hash, then N sweeps of it by
hash at step 0.1 m with the path (397 values of `accel_mps2`, 8 MB an answer), each from a
client with a 4 KiB receive buffer that reads only the status line and keeps the connection.
Prints the server's resident and peak memory every 2.5 s for 30 s. Measured, not asserted.

    python3 examples/unread_sweeps.py [BINARY] [N] [SERVE_ARGS...]
"""
import json
import os
import socket
import subprocess
import sys
import time
import urllib.request

binary = sys.argv[1] if len(sys.argv) > 1 else "target/release/raceline"
count = int(sys.argv[2]) if len(sys.argv) > 2 else 1
tracks = os.environ.get("RACELINE_TRACKS", "../shared/tracks")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


http, grpc = free_port(), free_port()
server = subprocess.Popen([binary, "serve", "--http", f"127.0.0.1:{http}", "--grpc", f"127.0.0.1:{grpc}",
                           *sys.argv[3:]], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def memory(key):
    for line in open(f"/proc/{server.pid}/status"):
        if line.startswith(key):
            return int(line.split()[1]) // 1024


try:
    time.sleep(1.5)
    monza = open(os.path.join(tracks, "Monza.csv"), "rb").read()
    request = urllib.request.Request(f"http://127.0.0.1:{http}/v1/optimize?step_m=0.1", data=monza,
                                     headers={"content-type": "text/csv"})
    track_hash = json.loads(urllib.request.urlopen(request, timeout=300).read())["track_hash"]
    body = json.dumps({"track": {"hash": track_hash}, "options": {"step_m": 0.1, "include": ["path"]},
                       "vary": {"accel_mps2": {"from": 5, "to": 14.9, "step": 0.025}}}).encode()
    held = []
    start = time.time()
    for i in range(count):
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.settimeout(60)
        s.connect(("127.0.0.1", http))
        s.sendall(f"POST /v1/sweep HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n"
                  f"content-length: {len(body)}\r\n\r\n".encode() + body)
        print(f"sweep {i}: {s.recv(64)[:12].decode()}", flush=True)
        held.append(s)
    for _ in range(12):
        time.sleep(2.5)
        print(f"{time.time() - start:5.1f} s  resident {memory('VmRSS'):6} MiB  peak {memory('VmHWM'):6} MiB",
              flush=True)
finally:
    server.terminate()
    server.wait()
