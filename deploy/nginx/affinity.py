#!/usr/bin/env python3
"""Two raceline replicas behind NGINX (Debian's), with and without track affinity (issue 12).

Starts two `raceline serve` replicas and NGINX on free loopback ports, from
deploy/nginx/raceline.conf.template: once with `hash $http_x_raceline_track_hash consistent`,
once at random (no affinity). A client sweeps 5 tracks x 20 vehicle variants through NGINX, twice, as a
simulator would: the first request of a track sends its points; every later one names the
track by the answer's hash (`{"track": {"hash": …}}`) and sends it in `x-raceline-track-hash`;
an `unknown_track` answer (the replica does not hold that track) is answered by resending
the points. Reports, per setup, the second sweep's cache hit rate and how many requests had
to resend their points. Measured, not asserted: it fails only on a wrong status, an
answer for another track, or a request id lost on the way (a client's x-request-id must come
back; without one, the answer must carry NGINX's, the one its access log names the request
by). Loopback only, bounded in time.

    python3 deploy/nginx/affinity.py --bin target/release/raceline --tracks ../shared/tracks
"""

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request

HERE = os.path.dirname(os.path.abspath(__file__))
TRACKS = ["Monza", "Spa", "Suzuka", "Budapest", "Zandvoort"]


def free_ports(n):
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def wait_up(url, what):
    for _ in range(300):
        try:
            urllib.request.urlopen(url, timeout=1)
            return
        except OSError:
            time.sleep(0.1)
    sys.exit(f"{what} did not come up within 30 s")


def post(base, body, track_hash=None):
    headers = {"content-type": "application/json"}
    if track_hash:
        headers["x-raceline-track-hash"] = track_hash
    req = urllib.request.Request(base + "/v1/optimize?include=metrics", data=json.dumps(body).encode(),
                                 headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, r.headers.get("x-raceline-cache"), json.loads(r.read())
    except urllib.error.HTTPError as e:
        text = e.read()
        try:
            return e.code, None, json.loads(text)
        except ValueError:
            sys.exit(f"status {e.code} from the proxy, not the service: {text[:300]!r}")


def points(path):
    rows = [l.strip().split(",") for l in open(path) if l.strip() and not l.startswith("#")]
    return [{"x_m": float(a), "y_m": float(b), "w_tr_right_m": float(c), "w_tr_left_m": float(d)}
            for a, b, c, d in rows]


def sweep(base, tracks, variants, hashes, counts):
    """One pass over every track and variant; `hashes` carries what earlier answers said."""
    hits = 0
    for name, pts in tracks.items():
        for accel in variants:
            vehicle = {"accel_mps2": accel}
            h = hashes.get(name)
            if h is None:
                status, cache, doc = post(base, {"track": {"points": pts}, "vehicle": vehicle})
                counts["points"] += 1
            else:
                status, cache, doc = post(base, {"track": {"hash": h}, "vehicle": vehicle}, h)
                if status == 404 and doc["error"]["code"] == "unknown_track":
                    counts["resent"] += 1
                    status, cache, doc = post(base, {"track": {"points": pts}, "vehicle": vehicle}, h)
            if status != 200:
                sys.exit(f"{name} accel {accel}: status {status}: {doc}")
            if h is not None and doc["track_hash"] != h:
                sys.exit(f"{name}: the answer is for another track")
            hashes[name] = doc["track_hash"]
            hits += cache == "hit"
    return hits


def check_request_ids(base, access_log):
    """The client's x-request-id comes back through the proxy; without one, NGINX's own does,
    the one its access log names the request by."""
    req = urllib.request.Request(base + "/healthz", headers={"x-request-id": "through-nginx-1"})
    with urllib.request.urlopen(req, timeout=10) as r:
        kept = r.headers.get("x-request-id")
    with urllib.request.urlopen(base + "/readyz", timeout=10) as r:
        made = r.headers.get("x-request-id") or ""
    # NGINX writes a request's access-log line after it has sent the answer, so the line of the
    # request just answered may not be there yet: wait for it, boundedly.
    deadline = time.time() + 10
    while True:
        logged = [line.split("request_id=")[1].split()[0] for line in open(access_log)
                  if "request_id=" in line and ("/healthz" in line or "/readyz" in line)]
        if {kept, made} <= set(logged[-2:]) or time.time() > deadline:
            break
        time.sleep(0.05)
    if kept != "through-nginx-1" or len(made) != 32 or {kept, made} != set(logged[-2:]):
        sys.exit(f"request ids through the proxy: {kept!r} for 'through-nginx-1', {made!r} for none; "
                 f"the access log has {logged[-2:]}")


def run_setup(args, tracks, variants, affinity):
    work = tempfile.mkdtemp(prefix="raceline-nginx-")
    p1, g1, p2, g2, front = free_ports(5)
    replicas = [subprocess.Popen([args.bin, "serve", "--http", f"127.0.0.1:{p}", "--grpc", f"127.0.0.1:{g}"],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                 env={**os.environ, "RUST_LOG": "warn"})
                for p, g in ((p1, g1), (p2, g2))]
    conf = open(os.path.join(HERE, "raceline.conf.template")).read()
    for key, value in {
        "LISTEN": f"127.0.0.1:{front}",
        "REPLICA_1": f"127.0.0.1:{p1}",
        "REPLICA_2": f"127.0.0.1:{p2}",
        "BALANCE": "hash $http_x_raceline_track_hash consistent;" if affinity else "random;",
        "PREFIX": work,
    }.items():
        conf = conf.replace("${" + key + "}", value)
    path = os.path.join(work, "nginx.conf")
    with open(path, "w") as f:
        f.write(conf)
    nginx = subprocess.Popen([args.nginx, "-c", path, "-p", work], stdout=subprocess.DEVNULL,
                             stderr=open(os.path.join(work, "nginx.stderr"), "w"))
    try:
        for p in (p1, p2):
            wait_up(f"http://127.0.0.1:{p}/healthz", "raceline serve")
        wait_up(f"http://127.0.0.1:{front}/healthz", "nginx")
        base = f"http://127.0.0.1:{front}"
        check_request_ids(base, os.path.join(work, "access.log"))
        hashes = {}
        counts = {"points": 0, "resent": 0}
        t0 = time.time()
        first = sweep(base, tracks, variants, hashes, counts)
        second = sweep(base, tracks, variants, hashes, counts)
        n = len(tracks) * len(variants)
        return {
            "setup": "consistent hash on x-raceline-track-hash" if affinity else "random (no affinity)",
            "requests_per_sweep": n,
            "first_sweep_hits": first,
            "second_sweep_hit_rate": round(second / n, 3),
            "points_sent_first": counts["points"],
            "points_resent_after_unknown_track": counts["resent"],
            "wall_s": round(time.time() - t0, 1),
        }
    finally:
        nginx.send_signal(signal.SIGQUIT)
        for p in replicas:
            p.terminate()
        for p in [nginx] + replicas:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        shutil.rmtree(work, ignore_errors=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default=os.path.join(os.environ.get("CARGO_TARGET_DIR", "target"), "release", "raceline"))
    ap.add_argument("--tracks", default=os.environ.get("RACELINE_TRACKS", os.path.join(HERE, "..", "..", "..", "shared", "tracks")))
    ap.add_argument("--nginx", default=shutil.which("nginx") or "/usr/sbin/nginx")
    ap.add_argument("--variants", type=int, default=20)
    ap.add_argument("--out", help="also write the results as JSON here")
    args = ap.parse_args()
    signal.alarm(600)
    tracks = {t: points(os.path.join(args.tracks, f"{t}.csv")) for t in TRACKS}
    variants = [6.0 + 0.5 * k for k in range(args.variants)]
    results = [run_setup(args, tracks, variants, affinity) for affinity in (True, False)]
    for r in results:
        print(json.dumps(r))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)
            f.write("\n")


if __name__ == "__main__":
    main()
