#!/usr/bin/env bash
# The workbench in a real browser (issue 11): Debian's headless Chromium and ChromeDriver
# (apt), Selenium (PyPI), against a live `raceline serve` on 127.0.0.1 that the test starts
# itself. Saves screenshots and the measured timings under docs/workbench/ (the README shows
# the committed ones). Bounded: the test cuts itself off after 240 s.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
    echo "browser: installing Debian's chromium and chromium-driver"
    sudo_if() { if [ "$(id -u)" -ne 0 ]; then sudo "$@"; else "$@"; fi; }
    sudo_if apt-get update -qq
    DEBIAN_FRONTEND=noninteractive sudo_if apt-get install -y -qq chromium chromium-driver >/dev/null
fi
PIP_ROOT_USER_ACTION=ignore python3 -m pip install --quiet --disable-pip-version-check selenium==4.27.1

cargo build --release --bin raceline
bin="${CARGO_TARGET_DIR:-target}/release/raceline"
out="${WORKBENCH_OUT:-docs/workbench}"
echo "browser: $(chromium --version 2>/dev/null | head -n1), $(chromedriver --version | head -n1)"
timeout 300 python3 tests/browser/workbench.py --bin "$bin" --out "$out" \
    --machine "${RACELINE_MACHINE:-CI runner ($(nproc) cores)}"
