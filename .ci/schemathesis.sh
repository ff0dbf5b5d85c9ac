#!/usr/bin/env bash
# The OpenAPI document against a live `raceline serve` on 127.0.0.1 (issue 9): validate the
# served /openapi.json with openapi-spec-validator, then let schemathesis generate requests
# from it for every operation (a bounded number of examples each, a fixed seed) and check
# the answers: no 5xx but the documented ones (`not_a_server_error`), documented statuses,
# content types and response schemas. Any finding fails CI. Installs its tools from PyPI;
# builds the release binary if it is not there; stops the server on exit.
set -euo pipefail
cd "$(dirname "$0")/.."

PIP_ROOT_USER_ACTION=ignore python3 -m pip install --quiet --disable-pip-version-check \
    schemathesis==4.32.5 openapi-spec-validator==0.9.0

cargo build --release --bin raceline
bin="${CARGO_TARGET_DIR:-target}/release/raceline"

# two free loopback ports (other builds may share this machine)
read -r http_port grpc_port < <(python3 - <<'PY'
import socket
socks = [socket.socket() for _ in range(2)]
for s in socks:
    s.bind(("127.0.0.1", 0))
print(*(s.getsockname()[1] for s in socks))
PY
)
base="http://127.0.0.1:${http_port}"
work="$(mktemp -d)"
# a small sweep bound keeps each generated sweep short (a grid may name 100 000 variants)
RUST_LOG=warn "$bin" serve --http "127.0.0.1:${http_port}" --grpc "127.0.0.1:${grpc_port}" --max-sweep-variants 50 \
    >"$work/server.log" 2>&1 &
server=$!
stop_server() {
    kill "$server" 2>/dev/null || true
    wait "$server" 2>/dev/null || true
    rm -rf "$work"
}
trap stop_server EXIT

if ! python3 - "$base/healthz" <<'PY'
import sys, time, urllib.request
for _ in range(300):
    try:
        urllib.request.urlopen(sys.argv[1], timeout=1)
        sys.exit(0)
    except OSError:
        time.sleep(0.1)
sys.exit("raceline serve did not come up within 30 s")
PY
then
    # say why: the server's own log (a port taken, a bad flag) and whether it still runs
    kill -0 "$server" 2>/dev/null && echo "the server is still running" || echo "the server exited"
    cat "$work/server.log"
    exit 1
fi

echo "openapi: openapi-spec-validator on $base/openapi.json"
python3 -c 'import sys, urllib.request; sys.stdout.buffer.write(urllib.request.urlopen(sys.argv[1]).read())' \
    "$base/openapi.json" >"$work/openapi.json"
openapi-spec-validator "$work/openapi.json"

echo "openapi: schemathesis against $base (bounded examples per operation)"
started=$(date +%s)
# --request-timeout above the job deadline (20 s by default): a slow random track must come
# back as the documented 504, not as a client-side timeout.
run_schemathesis() {
    timeout 900 schemathesis run "$base/openapi.json" \
        --checks not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance \
        --phases examples,coverage,fuzzing \
        --max-examples "${SCHEMATHESIS_MAX_EXAMPLES:-40}" \
        --seed 9 \
        --generation-database none \
        --workers 1 \
        --request-timeout 30 \
        --no-color \
        --suppress-health-check all 2>&1 | tee "$work/schemathesis.log"
    return "${PIPESTATUS[0]}"
}
status=0
run_schemathesis || status=$?
# One worker: CPython 3.11's AST constructor keeps its recursion depth in per-interpreter
# state, so two hypothesis threads parsing lambda sources at once can trip its consistency
# check ("AST constructor recursion depth mismatch", seen twice in CI with --workers 2): an
# interpreter error, not a finding. Should it still happen, only that error, with no check
# failing, earns one more run.
if [ "$status" -ne 0 ] \
    && grep -q "AST constructor recursion depth mismatch" "$work/schemathesis.log" \
    && ! grep -q "FAILURES" "$work/schemathesis.log"; then
    echo "openapi: schemathesis hit the CPython AST bug (no check failed); running it once more"
    status=0
    run_schemathesis || status=$?
fi
echo "openapi: schemathesis took $(( $(date +%s) - started )) s"
if [ "$status" -ne 0 ]; then
    echo "schemathesis found problems (exit $status); the server's warnings and errors:"
    tail -n 50 "$work/server.log"
    exit "$status"
fi
echo "openapi: document valid, schemathesis found nothing"
