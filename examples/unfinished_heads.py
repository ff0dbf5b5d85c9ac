#!/usr/bin/env python3
"""Clients that send a long request head and never finish it: the server's resident memory.

Starts `raceline serve` on 127.0.0.1 (the binary given, default target/release/raceline;
`--max-connections` 1024, the default), opens N connections (default 1000) and sends on each
a request line, then one header field of SIZE bytes (default 400 000) without the blank line
that ends a head. Prints the server's resident memory before, while the connections are
held, and after they are closed, and how many of them the server answered (431) and closed
by then. Memory is MiB (/proc's KiB / 1024). Measured, not asserted: machines here are
shared. The whole run takes a few seconds, well inside the 10 s header timeout.

    python3 examples/unfinished_heads.py [BINARY] [N] [SIZE]
"""
import socket
import sys
import time

import local_server

binary = sys.argv[1] if len(sys.argv) > 1 else "target/release/raceline"
count = int(sys.argv[2]) if len(sys.argv) > 2 else 1000
size = int(sys.argv[3]) if len(sys.argv) > 3 else 400_000


server, http, _ = local_server.start(binary)


def resident():
    return local_server.memory_mib(server)


def wait_listening():
    for _ in range(100):
        try:
            socket.create_connection(("127.0.0.1", http), timeout=1).close()
            return
        except OSError:
            time.sleep(0.05)
    raise SystemExit("the server did not start")


try:
    wait_listening()
    time.sleep(0.2)
    print(f"resident before: {resident()} MiB")
    field = b"x-pad: " + b"a" * size
    held = []
    for _ in range(count):
        s = socket.create_connection(("127.0.0.1", http), timeout=5)
        s.sendall(b"GET /healthz HTTP/1.1\r\nhost: raceline\r\n")
        held.append(s)
    for s in held:
        try:
            s.sendall(field)
        except OSError:
            pass  # refused and closed while the field was being sent
    time.sleep(1.5)
    print(f"resident holding {count} heads of {size} bytes: {resident()} MiB")
    refused = 0
    for s in held:
        s.setblocking(False)
        try:
            refused += s.recv(12).startswith(b"HTTP/1.1 431")
        except OSError:
            pass
        s.close()
    time.sleep(1)
    print(f"answered 431: {refused}; resident after closing them: {resident()} MiB")
finally:
    server.terminate()
    server.wait()
