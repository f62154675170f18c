#!/usr/bin/env bash
# Long fuzzing runs with libFuzzer (cargo-fuzz) of the targets in fuzz/:
#   safetensors_stream  arbitrary bytes in arbitrary pieces through the StreamReader; never a
#                       panic, and what it accepts the reference crate accepts, byte for byte
#   entry_upload        arbitrary parts through the domain's EntryUpload; only 4xx errors, and
#                       no chunk file left behind
#
#   scripts/fuzz.sh [seconds per target, default 300] [target ...]
#
# cargo-fuzz needs a nightly compiler; RUSTC_BOOTSTRAP=1 lets the stable one take its flags.
# New corpus entries go to fuzz/corpus/T (not committed); a crash is written to fuzz/artifacts/T:
# copy it into fuzz/regressions/T so that tests/it/fuzz_replay.rs (in CI) replays it from then on.
set -euo pipefail
cd "$(dirname "$0")/../fuzz"
seconds="${1:-300}"
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(safetensors_stream entry_upload)
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
export RUSTC_BOOTSTRAP=1
for t in "${targets[@]}"; do
  mkdir -p "corpus/$t"
  dirs=("corpus/$t" "seeds/$t")
  [ -d "regressions/$t" ] && dirs+=("regressions/$t")
  cargo fuzz run "$t" "${dirs[@]}" -- -max_total_time="$seconds" -max_len=65536
done
