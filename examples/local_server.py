"""`raceline serve` on 127.0.0.1 for the measurement scripts beside this file
(`sweep_load.py`, `unread_clients.py`, `unfinished_heads.py`): free ports for both
listeners, its logs discarded, and its memory as `/proc` reports it."""
import socket
import subprocess


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(binary, *serve_args):
    """Start `binary serve` with `serve_args` after the listen addresses; returns the
    process and its REST and gRPC ports."""
    http, grpc = free_port(), free_port()
    server = subprocess.Popen([binary, "serve", "--http", f"127.0.0.1:{http}", "--grpc", f"127.0.0.1:{grpc}",
                               *serve_args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return server, http, grpc


def memory_mib(server, key="VmRSS"):
    """`key` of the server's `/proc/PID/status` (VmRSS: resident, VmHWM: its peak), MiB."""
    for line in open(f"/proc/{server.pid}/status"):
        if line.startswith(key):
            return int(line.split()[1]) // 1024
