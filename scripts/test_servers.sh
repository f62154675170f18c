# The servers the tests run against, installed under the cargo target dir ($CARGO_TARGET_DIR
# or target/) so a fresh machine needs only cargo: sourced by scripts/test.sh. Each is built
# once (cargo install --locked, pinned) and reused while its version stays the same.
#
#   s3s_fs_ensure   s3s-fs, a real S3 server over a directory (objects as files), for the
#                   tests of chunks on object storage (tests/it/common/s3.rs): about 2 minutes
#                   to build the first time. Exports CODEMERGE_TEST_S3S_FS.

S3S_FS_VERSION=0.14.1 # 0.17 needs a newer Rust than this project's

s3s_fs_ensure() {
  local root="${CARGO_TARGET_DIR:-target}/test-servers"
  case "$root" in /*) ;; *) root="$PWD/$root" ;; esac
  local bin="$root/bin/s3s-fs"
  mkdir -p "$root" || return 1
  (
    if command -v flock >/dev/null; then
      exec 9>"$root/.lock"
      flock 9
    fi
    if [ "$(cat "$root/.s3s-fs-version" 2>/dev/null)" = "$S3S_FS_VERSION" ] && [ -x "$bin" ]; then
      exit 0
    fi
    echo "test servers: building s3s-fs $S3S_FS_VERSION into $root (about 2 minutes, once)" >&2
    cargo install --quiet --locked "s3s-fs@$S3S_FS_VERSION" --features binary --root "$root" >&2 || exit 1
    printf '%s\n' "$S3S_FS_VERSION" >"$root/.s3s-fs-version"
  ) || return 1
  export CODEMERGE_TEST_S3S_FS="$bin"
}
