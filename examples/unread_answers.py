#!/usr/bin/env python3
"""Clients that read nothing of their answers: the server's resident memory.

Starts `raceline serve` on 127.0.0.1 (the binary given, default target/release/raceline;
the extra arguments go to `serve`) and, from one client, sends K distinct optimizations of a
dense long track one after another, each on a connection of its own with a 4 KiB receive
buffer, reading only the status line of each answer and keeping the connection. The track is
Monza with 86 points per segment of its CSV (99 675 points), scaled by 3.4 (19.7 km), at
step 0.1 m + 0.001 m per request, 5 000 control points, with the path, the reference path
and the spline: a 55 MB document each, every input within its bound. Prints, per request,
the status (and the error code of a refusal) and the server's resident and peak memory.
Measured, not asserted: machines here are shared.

    python3 examples/unread_answers.py [BINARY] [K] [SERVE_ARGS...]
"""
import os
import socket
import subprocess
import sys
import time

binary = sys.argv[1] if len(sys.argv) > 1 else "target/release/raceline"
count = int(sys.argv[2]) if len(sys.argv) > 2 else 24
tracks = os.environ.get("RACELINE_TRACKS", "../shared/tracks")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


http, grpc = free_port(), free_port()
server = subprocess.Popen([binary, "serve", "--http", f"127.0.0.1:{http}", "--grpc", f"127.0.0.1:{grpc}",
                           *sys.argv[3:]], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def memory(key):
    for line in open(f"/proc/{server.pid}/status"):
        if line.startswith(key):
            return int(line.split()[1]) // 1024


try:
    time.sleep(1.5)
    csv = dense_track()
    held = []
    start = time.time()
    for j in range(count):
        query = f"/v1/optimize?step_m={0.1 + 0.001 * j:.3f}&control_points=5000&include=path,reference_path,spline"
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        s.settimeout(300)
        s.connect(("127.0.0.1", http))
        s.sendall(f"POST {query} HTTP/1.1\r\nhost: x\r\ncontent-type: text/csv\r\n"
                  f"content-length: {len(csv)}\r\n\r\n".encode() + csv)
        head = s.recv(64)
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
finally:
    server.terminate()
    server.wait()
