#!/usr/bin/env bash
# The dashboard (/ui) in a real headless Chromium: tests/ui/ui_test.mjs starts the binary
# itself (a server without tokens and one with), pushes a few entries and checks the rendered
# pages; screenshots go to $target/ui-screenshots/.
#
#   scripts/ui_test.sh [path/to/codemerge]   (default: the debug binary, built first)
#
# Set-up, done here when missing: Debian's chromium package (apt-get, as root) and
# playwright-core (npm, into $target/ui-node; it drives the installed Chromium, it downloads
# no browser). CODEMERGE_UI_CHROMIUM overrides the browser's path.
set -euo pipefail
cd "$(dirname "$0")/.."
target="${CARGO_TARGET_DIR:-target}"
playwright_version=1.66.0

chromium_ensure() {
  if [ -n "${CODEMERGE_UI_CHROMIUM:-}" ]; then
    return
  fi
  if ! command -v chromium >/dev/null 2>&1; then
    if [ "$(id -u)" != 0 ]; then
      echo "ui test: chromium is missing; install Debian's chromium package" >&2
      return 1
    fi
    echo "ui test: installing Debian's chromium package" >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >&2 \
      || { apt-get update -q >&2 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >&2; } \
      || return 1
  fi
  CODEMERGE_UI_CHROMIUM="$(command -v chromium)"
  export CODEMERGE_UI_CHROMIUM
}

playwright_ensure() {
  local dir="$target/ui-node"
  if [ "$(cat "$dir/.version" 2>/dev/null)" != "$playwright_version" ]; then
    echo "ui test: installing playwright-core $playwright_version into $dir" >&2
    mkdir -p "$dir"
    npm install --prefix "$dir" --no-audit --no-fund --silent "playwright-core@$playwright_version" >&2
    echo "$playwright_version" >"$dir/.version"
  fi
  CODEMERGE_UI_NODE="$dir"
  export CODEMERGE_UI_NODE
}

bin="${1:-}"
if [ -z "$bin" ]; then
  cargo build --quiet --bin codemerge
  bin="$target/debug/codemerge"
fi
chromium_ensure
playwright_ensure
mkdir -p "$target/ui-screenshots"
node tests/ui/ui_test.mjs "$bin" "$target/ui-screenshots"
