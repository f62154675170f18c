# Python virtual environments under the cargo target dir ($CARGO_TARGET_DIR or target/), so
# nothing Python is installed outside it (`cargo clean` removes them too) and a fresh machine
# needs only python3 with its venv module. Sourced by scripts/test.sh and scripts/schemathesis.sh;
# run directly, it builds the test venv and prints its python, for the benchmark drivers:
#
#   py=$(bash scripts/venv.sh) && $py bench/leverage.py
#
# venv_ensure DIR KEY PIP_ARGS... makes DIR a venv holding what `pip install PIP_ARGS...`
# installs, and reuses it while KEY is the one it was built for (KEY: what decides the contents,
# e.g. the hash of a requirements file or a pinned version). A venv whose KEY changed, whose
# python no longer runs (python3 upgraded) or whose build was interrupted is built again from
# scratch. Concurrent runs on the same DIR wait for each other (flock).

venv_hash() { # FILE...: one hash of the files' contents, to use in a KEY
  python3 -c 'import hashlib, sys
h = hashlib.sha256()
for f in sys.argv[1:]:
    h.update(open(f, "rb").read())
print(h.hexdigest())' "$@"
}

venv_ensure() {
  local dir="$1" key="$2"
  shift 2
  cache_ensure "$dir" "$key" venv_runs venv_build "$@"
}

venv_runs() { "$1/bin/python" -c ''; }

venv_build() { # DIR PIP_ARGS...
  local dir="$1"
  shift
  echo "venv: building $dir (pip install $*)" >&2
  if ! python3 -m venv "$dir" >&2; then
    echo "venv: python3 -m venv failed; on Debian/Ubuntu: apt-get install python3-venv" >&2
    return 1
  fi
  "$dir/bin/python" -m pip install --quiet --disable-pip-version-check "$@" >&2
}

# cache_ensure DIR KEY CHECK BUILD ARGS...: runs `BUILD DIR ARGS...` into an empty DIR unless
# DIR was built for KEY and `CHECK DIR` succeeds; the flock and the key written last are what
# venv_ensure's description says.
cache_ensure() {
  local dir="$1" key="$2" check="$3" build="$4"
  shift 4
  mkdir -p "$(dirname "$dir")" || return 1
  (
    if command -v flock >/dev/null; then
      exec 9>"$dir.lock"
      flock 9
    fi
    # The key is written last, so a build that did not finish is never reused.
    if [ "$(cat "$dir/.codemerge-key" 2>/dev/null)" = "$key" ] && "$check" "$dir" 2>/dev/null; then
      exit 0
    fi
    # Every step checks its own status: this may run where `set -e` is off (in a `$(...)`).
    rm -rf "$dir" || exit 1
    "$build" "$dir" "$@" || exit 1
    printf '%s\n' "$key" >"$dir/.codemerge-key" || exit 1
  )
}

# The venv of the Python test suites (tests/e2e, clients/python/tests) and the benchmark
# drivers (bench/*.py): tests/requirements.txt and the Python client, editable. Run from the
# repository root; prints the venv's absolute path. The repository's path is part of the key
# because the client is installed editable: a target dir shared by two clones must not run one
# clone's tests with the other's client.
venv_test() {
  local dir="${CARGO_TARGET_DIR:-target}/test-venv"
  case "$dir" in /*) ;; *) dir="$PWD/$dir" ;; esac
  local key
  key="$(venv_hash tests/requirements.txt clients/python/pyproject.toml)" || return 1
  venv_ensure "$dir" "$key $PWD" -r tests/requirements.txt -e clients/python || return 1
  echo "$dir"
}

# The venv of the client's torch tests (clients/python/tests/test_torch.py) and of the CNN TTA
# demo (demo/tta_cnn.py): the test venv's packages plus torch and transformers as pinned in
# clients/python/requirements-torch.txt and the demo's demo/requirements.txt (mlxtend, scipy,
# Pillow, matplotlib and what they bring: 85 MB of wheels, 0.4 GB installed, beside torch's
# 3 GB). Apart from the test venv because PyPI's torch is the CUDA build (building this venv on
# a fresh machine takes minutes, see that file), which nothing else needs. Prints its path.
venv_torch() {
  local dir="${CARGO_TARGET_DIR:-target}/torch-venv"
  case "$dir" in /*) ;; *) dir="$PWD/$dir" ;; esac
  local key
  key="$(venv_hash tests/requirements.txt clients/python/requirements-torch.txt clients/python/pyproject.toml demo/requirements.txt)" || return 1
  venv_ensure "$dir" "$key $PWD" -r tests/requirements.txt -r clients/python/requirements-torch.txt -r demo/requirements.txt -e clients/python || return 1
  echo "$dir"
}

# transformers 4.x for clients/python/tests/test_transformers4.py: the three packages pinned in
# clients/python/requirements-transformers4.txt, `pip install --no-deps --target`ed into a folder
# beside the torch venv (transformers-4/, 16 MB of wheels, 135 MB installed, about 15 s), which
# the torch venv's python puts in front of its own 5.x with PYTHONPATH; everything else they
# import is the venv's. TORCH_VENV is venv_torch's path; prints the folder's.
venv_transformers4() {
  local torch_venv="$1"
  local dir="${CARGO_TARGET_DIR:-target}/transformers-4"
  case "$dir" in /*) ;; *) dir="$PWD/$dir" ;; esac
  local key
  key="$(venv_hash clients/python/requirements-transformers4.txt "$torch_venv/.codemerge-key")" || return 1
  cache_ensure "$dir" "$key" true pip_target_build "$torch_venv/bin/python" -r clients/python/requirements-transformers4.txt || return 1
  echo "$dir"
}

pip_target_build() { # DIR PYTHON PIP_ARGS...
  local dir="$1" python="$2"
  shift 2
  echo "venv: installing into $dir (pip install --no-deps --target $dir $*)" >&2
  "$python" -m pip install --quiet --disable-pip-version-check --no-deps --target "$dir" "$@" >&2
}

if [ "${BASH_SOURCE[0]}" = "$0" ]; then
  set -euo pipefail
  cd "$(dirname "$0")/.."
  venv="$(venv_test)"
  echo "$venv/bin/python"
fi
