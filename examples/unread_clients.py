#!/usr/bin/env python3
"""Clients that read nothing of their answers: the server's resident memory.

Starts `raceline serve` on 127.0.0.1 (the binary given, default target/release/raceline;
the extra arguments go to `serve`); every client has a 4 KiB receive buffer, reads only the
status line of its answer and keeps its connection. Memory is MiB (/proc's KiB / 1024).
Measured, not asserted: machines here are shared.

- `answers`: from one client, N distinct optimizations (default 24) of a dense long track one
  after another, each on a connection of its own: Monza with 86 points per segment of its CSV
  (99 675 points) scaled by 3.4 (19.7 km), at step 0.1 m + 0.001 m per request, 5 000
  control points, with the path, the reference path and the spline (a 55 MB document each,
  every input within its bound). Prints each status (and a refusal's error code) and the
  server's resident and peak memory.
- `sweeps`: Monza once to learn its hash, then N sweeps of it by hash (default 1) at step
  0.1 m with the path (397 values of `accel_mps2`, 8 MB an answer). Prints the server's
  resident and peak memory every 2.5 s for 30 s.
- `large-sweeps`: the same, of the dense track of `answers` at 5 000 control points with the
  path, the reference path and the spline (20 values of `accel_mps2`, 56 MB an answer).

    python3 examples/unread_clients.py answers|sweeps|large-sweeps [BINARY] [N] [SERVE_ARGS...]
"""
import json
import os
import socket
import sys
import time
import urllib.request

import local_server

mode = sys.argv[1] if len(sys.argv) > 1 else "answers"
binary = sys.argv[2] if len(sys.argv) > 2 else "target/release/raceline"
count = int(sys.argv[3]) if len(sys.argv) > 3 else (24 if mode == "answers" else 1)
tracks = os.environ.get("RACELINE_TRACKS", "../shared/tracks")


server, http, _ = local_server.start(binary, *sys.argv[4:])


def memory(key):
    return local_server.memory_mib(server, key)


def unread(path, content_type, body):
    """POST `body` to `path` on a connection that reads only the answer's status line: the
    socket (kept open by the caller) and the first bytes of the answer."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.settimeout(300)
    s.connect(("127.0.0.1", http))
    s.sendall(f"POST {path} HTTP/1.1\r\nhost: x\r\ncontent-type: {content_type}\r\n"
              f"content-length: {len(body)}\r\n\r\n".encode() + body)
    return s, s.recv(64)


def dense_track():
    rows = [[float(v) for v in line.split(",")]
            for line in open(os.path.join(tracks, "Monza.csv"))
            if line.strip() and not line.startswith("#")]
    out = ["# x_m,y_m,w_tr_right_m,w_tr_left_m"]
    for a, b in zip(rows, rows[1:]):
        for k in range(86):
            t = k / 86
            x, y, wr, wl = (p + t * (q - p) for p, q in zip(a, b))
            out.append(f"{3.4 * x:.4f},{3.4 * y:.4f},{wr:.4f},{wl:.4f}")
    x, y, wr, wl = rows[-1]
    out.append(f"{3.4 * x:.4f},{3.4 * y:.4f},{wr:.4f},{wl:.4f}")
    return ("\n".join(out) + "\n").encode()


def answers(start):
    csv = dense_track()
    held = []
    for j in range(count):
        query = f"/v1/optimize?step_m={0.1 + 0.001 * j:.3f}&control_points=5000&include=path,reference_path,spline"
        s, head = unread(query, "text/csv", csv)
        if b" 200" in head[:13]:
            held.append(s)
            what = "200"
        else:
            time.sleep(0.2)
            head += s.recv(4096)
            at = head.find(b'"code":"')
            what = head[9:12].decode() + " " + head[at + 8:head.find(b'"', at + 8)].decode()
            s.close()
        print(f"{time.time() - start:6.1f} s  request {j:2}: {what:24} resident {memory('VmRSS'):5} MiB"
              f"  peak {memory('VmHWM'):5} MiB", flush=True)
    print(f"{len(held)} answers unread; peak resident {memory('VmHWM')} MiB")


def sweeps(start, large=False):
    if large:
        csv, options = dense_track(), {"control_points": 5000, "include": ["path", "reference_path", "spline"]}
        query, accel = "&control_points=5000", {"from": 5, "to": 14.9, "step": 0.5}
    else:
        csv, options = open(os.path.join(tracks, "Monza.csv"), "rb").read(), {"include": ["path"]}
        query, accel = "", {"from": 5, "to": 14.9, "step": 0.025}
    request = urllib.request.Request(f"http://127.0.0.1:{http}/v1/optimize?step_m=0.1{query}", data=csv,
                                     headers={"content-type": "text/csv"})
    track_hash = json.loads(urllib.request.urlopen(request, timeout=300).read())["track_hash"]
    print(f"after the optimize: resident {memory('VmRSS')} MiB  peak {memory('VmHWM')} MiB", flush=True)
    body = json.dumps({"track": {"hash": track_hash}, "options": {"step_m": 0.1, **options},
                       "vary": {"accel_mps2": accel}}).encode()
    held = []
    for i in range(count):
        s, head = unread("/v1/sweep", "application/json", body)
        print(f"sweep {i}: {head[:12].decode()}", flush=True)
        held.append(s)
    for _ in range(12):
        time.sleep(2.5)
        print(f"{time.time() - start:5.1f} s  resident {memory('VmRSS'):6} MiB  peak {memory('VmHWM'):6} MiB",
              flush=True)


try:
    time.sleep(1.5)
    {"answers": answers, "sweeps": sweeps,
     "large-sweeps": lambda start: sweeps(start, large=True)}[mode](time.time())
finally:
    server.terminate()
    server.wait()
