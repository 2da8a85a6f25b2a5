#!/usr/bin/env bash
# Coverage-guided fuzzing of every reader of outside bytes (issue 15) with libFuzzer, on the
# stable toolchain (sanitizer-coverage instrumentation, no sanitizer), for a bounded time each.
#
#   scripts/fuzz.sh [SECONDS_PER_TARGET] [TARGET...]     (default 30 s, every target)
#
# Each target starts from its committed corpus (fuzz/corpus/<target>) and the inputs of every
# crash found before (fuzz/regressions/<target>); what it finds new stays in a scratch copy.
# A crash (a panic, an abort, a harness violation such as an allocation over the resource
# bound, a hang over 10 s, or RSS over 2 GiB) fails the run and its input is copied to
# fuzz/regressions/<target>/, where the stable test fuzz/tests/corpus.rs runs it from then on.
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-30}
[ $# -gt 0 ] && shift
all=(memory trajectory config deploy_config thresholds policy_toml observation can_frame candump_line recording manifest)
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=("${all[@]}")

host=$(rustc -vV | sed -n 's/^host: //p')
# --target keeps the instrumentation off build scripts and proc macros (they would not link).
RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares --cfg fuzzing" \
  cargo build --release --locked --manifest-path fuzz/libfuzzer/Cargo.toml \
  --target "$host" --target-dir target/fuzz
bin=target/fuzz/$host/release/fuzz-target

scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
failed=()
for t in "${targets[@]}"; do
  mkdir -p "$scratch/$t/corpus" "$scratch/$t/artifacts"
  cp fuzz/corpus/"$t"/* "$scratch/$t/corpus/"
  if [ -d fuzz/regressions/"$t" ]; then cp fuzz/regressions/"$t"/* "$scratch/$t/corpus/"; fi
  echo "== fuzz $t (${secs} s)"
  if ! AUTOINTERVENE_FUZZ_TARGET=$t "$bin" "$scratch/$t/corpus" \
      -max_total_time="$secs" -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 \
      -artifact_prefix="$scratch/$t/artifacts/" 2> "$scratch/$t/log"; then
    tail -n 40 "$scratch/$t/log"
    mkdir -p fuzz/regressions/"$t"
    for a in "$scratch/$t/artifacts"/*; do
      [ -e "$a" ] || continue
      cp "$a" fuzz/regressions/"$t"/
      echo "kept fuzz/regressions/$t/$(basename "$a")"
    done
    failed+=("$t")
  else
    grep -E "^stat::(number_of_executed_units|average_exec_per_sec|new_units_added|peak_rss_mb)" "$scratch/$t/log" | tr '\n' ' '
    echo
  fi
done
if [ ${#failed[@]} -gt 0 ]; then
  echo "fuzzing found crashes in: ${failed[*]}" >&2
  exit 1
fi
echo "== fuzzing: no crash in ${#targets[@]} targets"
