# The servers the tests run against, sourced by scripts/test.sh. s3s-fs is built under the
# cargo target dir ($CARGO_TARGET_DIR or target/) once (cargo install --locked, pinned) and
# reused while its version stays the same; PostgreSQL comes from Debian's package.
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

#   pg_ensure       PostgreSQL's server binaries (initdb, postgres, pg_isready), for the tests
#                   of the metadata in PostgreSQL (tests/it/common/pg.rs; each test makes its
#                   own cluster on a loopback port). Debian's postgresql package when they are
#                   missing (apt-get, as root). Exports CODEMERGE_TEST_PG_BIN.
pg_ensure() {
  local bin
  bin="$(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1)"
  if [ -z "$bin" ] || [ ! -x "$bin/initdb" ]; then
    if [ "$(id -u)" != 0 ]; then
      echo "test servers: PostgreSQL's server binaries are missing; install Debian's postgresql package" >&2
      return 1
    fi
    echo "test servers: installing Debian's postgresql package" >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql >&2 \
      || { apt-get update -q >&2 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q postgresql >&2; } \
      || return 1
    bin="$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -n 1)"
  fi
  # The tests run the server as the postgres user when they run as root (initdb refuses root).
  if [ "$(id -u)" = 0 ] && ! id postgres >/dev/null 2>&1; then
    echo "test servers: the postgres user is missing (it comes with the postgresql package)" >&2
    return 1
  fi
  export CODEMERGE_TEST_PG_BIN="$bin"
}
