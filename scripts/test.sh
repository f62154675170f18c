#!/usr/bin/env bash
# The project's test command. It does its own set-up, so a fresh machine needs only cargo,
# python3 with its venv module, and node with npm (nextest is used when installed):
#   1. the Python venv of the tests under the cargo target dir ($CARGO_TARGET_DIR or target/,
#      test-venv: tests/requirements.txt and the client in clients/python), built once and
#      rebuilt when either of those files changes (scripts/venv.sh);
#   1b. the venv of the client's torch tests and the CNN TTA demo (torch-venv: the same plus
#      torch and transformers from clients/python/requirements-torch.txt and the demo's
#      demo/requirements.txt; PyPI's torch is the CUDA build, about 3 GB of wheels, so the first
#      build takes minutes and later runs reuse it), and beside it transformers-4 (transformers
#      4.57 and the hub and tokenizers it needs, clients/python/requirements-transformers4.txt:
#      16 MB of wheels, about 15 s the first time);
#   2. the servers the storage tests run against (scripts/test_servers.sh): s3s-fs, an S3
#      server built once into the target dir, and PostgreSQL's server binaries (Debian's
#      postgresql package, installed with apt-get when missing);
#   3. the Rust suite: unit tests, maths against numpy fixtures, HTTP integration against the
#      real binary, on the embedded engines and on PostgreSQL + S3;
#   4. the Python end-to-end test (tests/e2e/e2e_test.py: checkpoints written and read with the
#      `safetensors` package, merges checked against numpy) and the client's tests
#      (clients/python/tests/test_client.py), with the venv's python against the debug binary,
#      and the client's torch tests (clients/python/tests/test_torch.py: a small CNN, a
#      ResNet-18 and tiny BF16 GPT-2 and Llama pushed, merged and loaded back) with torch-venv's, the same python with
#      transformers 4.57 in front (clients/python/tests/test_transformers4.py: merged shards
#      through 4.x's from_pretrained, about 13 s), and the CNN TTA demo's
#      quick run (demo/tta_cnn.py --quick: one seed, a short stream, every teacher through the
#      server), whose results demo/check_tta_results.py checks for form, not for a winner;
#   5. the dashboard's test in headless Chromium (scripts/ui_test.sh: Debian's chromium,
#      installed with apt-get when missing, and playwright-core from npm into the target dir).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/venv.sh
source scripts/test_servers.sh
venv="$(venv_test)"
torch_venv="$(venv_torch)"
transformers4="$(venv_transformers4 "$torch_venv")"
s3s_fs_ensure
pg_ensure

if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run --no-fail-fast
else
  cargo test --no-fail-fast
fi
cargo build --bin codemerge
bin="${CARGO_TARGET_DIR:-target}/debug/codemerge"
"$venv/bin/python" tests/e2e/e2e_test.py "$bin"
"$venv/bin/python" clients/python/tests/test_client.py "$bin"
HF_HUB_OFFLINE=1 "$torch_venv/bin/python" clients/python/tests/test_torch.py "$bin"
PYTHONPATH="$transformers4" HF_HUB_OFFLINE=1 "$torch_venv/bin/python" clients/python/tests/test_transformers4.py "$bin"
tta_out="${CARGO_TARGET_DIR:-target}/tta-cnn-quick"
"$torch_venv/bin/python" demo/tta_cnn.py --quick --bin "$bin" --seeds 1 --out "$tta_out"
"$torch_venv/bin/python" demo/check_tta_results.py "$tta_out"
bash scripts/ui_test.sh "$bin"
