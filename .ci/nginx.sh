#!/usr/bin/env bash
# Scale-out with real parts (issue 12): two replicas behind Debian's NGINX on loopback, with
# and without track affinity (deploy/nginx/raceline.conf.template), a 5 tracks x 20 variants
# sweep run twice through it; prints the second sweep's cache hit rate and the resent
# points of each setup (measured, not asserted; it fails only on a wrong answer).
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v nginx >/dev/null && [ ! -x /usr/sbin/nginx ]; then
    echo "nginx: installing Debian's nginx"
    sudo_if() { if [ "$(id -u)" -ne 0 ]; then sudo "$@"; else "$@"; fi; }
    sudo_if apt-get update -qq
    DEBIAN_FRONTEND=noninteractive sudo_if apt-get install -y -qq nginx >/dev/null
fi
cargo build --release --bin raceline
timeout 600 python3 deploy/nginx/affinity.py --bin "${CARGO_TARGET_DIR:-target}/release/raceline"
