#!/usr/bin/env bash
# The project's test command. It does its own set-up, so a fresh machine needs only cargo and
# python3 with its venv module (nextest is used when installed):
#   1. the Python venv of the tests under the cargo target dir ($CARGO_TARGET_DIR or target/,
#      test-venv: tests/requirements.txt and the client in clients/python), built once and
#      rebuilt when either of those files changes (scripts/venv.sh);
#   2. the S3 server the object-storage tests run against (s3s-fs, built once into the target
#      dir: scripts/test_servers.sh);
#   3. the Rust suite: unit tests, maths against numpy fixtures, HTTP integration against the
#      real binary, on local files and on the S3 server;
#   4. the Python end-to-end test (tests/e2e/e2e_test.py: checkpoints written and read with the
#      `safetensors` package, merges checked against numpy) and the client's tests
#      (clients/python/tests/test_client.py), with the venv's python against the debug binary.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/venv.sh
source scripts/test_servers.sh
venv="$(venv_test)"
s3s_fs_ensure

if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run --no-fail-fast
else
  cargo test --no-fail-fast
fi
cargo build --bin codemerge
bin="${CARGO_TARGET_DIR:-target}/debug/codemerge"
"$venv/bin/python" tests/e2e/e2e_test.py "$bin"
"$venv/bin/python" clients/python/tests/test_client.py "$bin"
