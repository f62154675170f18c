#!/usr/bin/env bash
# schemathesis against api/openapi.yaml and the live debug server: every generated request
# (valid and invalid) must get an answer api/openapi.yaml documents — no 5xx, a documented
# status, content type, headers and body schema, 405 with `Allow` for undocumented methods.
#
#   scripts/schemathesis.sh [max-examples per operation, default 25]
#
# Installs a pinned schemathesis into a venv under the cargo target dir (once, with
# scripts/venv.sh; its python, which has `requests` through schemathesis, also stores the test
# data), builds and starts `codemerge serve` on a free loopback port with a temp data dir and
# an admin token (so the auth checks see 401 without it) holding codebook `fleet` (d' = 3, a
# base, entries 1 and 2), then runs it with scripts/schemathesis.toml.
#
# Every check runs but two: `positive_data_acceptance` and `negative_data_rejection` judge
# validation by the schema alone, and the API validates more (and less) than JSON Schema can
# say, by design: an unknown `seqs` entry or a `lambda` that underflows is 4xx though
# schema-valid, `1.0` is an integer to JSON Schema but not to the server, and `GET .../entries`
# ignores unknown query parameters (api/README.md). Neither touches "no 5xx, nothing outside
# api/openapi.yaml".
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/venv.sh
max_examples="${1:-25}"
version=4.32.5
target="${CARGO_TARGET_DIR:-target}"
venv="$target/schemathesis-venv"
venv_ensure "$venv" "schemathesis==$version" "schemathesis==$version"

cargo build --quiet --bin codemerge
data="$(mktemp -d)"
token="schemathesis-admin-$RANDOM$RANDOM"
printf '[{"token": "%s", "role": "admin"}]' "$token" >"$data.tokens"
port="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
RUST_LOG=warn "$target/debug/codemerge" serve --listen "127.0.0.1:$port" --data-dir "$data" \
  --tokens "$data.tokens" >"$data.log" 2>&1 &
server=$!
cleanup() {
  kill "$server" 2>/dev/null || true
  wait "$server" 2>/dev/null || true
  rm -rf "$data" "$data.log" "$data.tokens"
}
trap cleanup EXIT

"$venv/bin/python" - "$port" "$token" <<'PY'
import struct, sys, time, json
import requests
url = f"http://127.0.0.1:{sys.argv[1]}"
auth = {"Authorization": f"Bearer {sys.argv[2]}"}
for _ in range(200):
    try:
        if requests.get(url + "/healthz", timeout=1).ok:
            break
    except requests.ConnectionError:
        time.sleep(0.05)
else:
    sys.exit("the server did not start")

def checkpoint(values):
    header = json.dumps({"w": {"dtype": "F32", "shape": [len(values)],
                               "data_offsets": [0, 4 * len(values)]}}).encode()
    return struct.pack("<Q", len(header)) + header + struct.pack(f"<{len(values)}f", *values)

cb = url + "/v1/codebooks/fleet"
r = requests.put(cb, json={"fingerprint_dim": 3}, headers=auth); assert r.status_code == 201, r.text
r = requests.put(cb + "/base", data=checkpoint([0.5, -0.5, 1.0]), headers=auth); assert r.status_code == 201, r.text
for fp, w in [([1, 0, 2], [1.0, -1.0, 2.0]), ([0, 1, 1], [0.5, 1.0, -1.0])]:
    r = requests.post(cb + "/entries", files={
        "fingerprint": (None, json.dumps(fp), "application/json"),
        "checkpoint": ("c", checkpoint(w), "application/octet-stream")}, headers=auth)
    assert r.status_code == 201, r.text
PY

status=0
start="$(date +%s)"
"$venv/bin/schemathesis" --config-file scripts/schemathesis.toml run api/openapi.yaml \
  --url "http://127.0.0.1:$port" \
  --header "Authorization: Bearer $token" \
  --checks all \
  --exclude-checks positive_data_acceptance,negative_data_rejection \
  --max-examples "$max_examples" \
  --seed 1 \
  --workers 1 \
  --request-timeout 30 \
  --no-color || status=$?
echo "schemathesis took $(($(date +%s) - start)) s"
if [ "$status" -ne 0 ]; then
  echo "--- server log (last 50 lines)"
  tail -n 50 "$data.log"
fi
exit "$status"
