#!/usr/bin/env bash
# Runs every fuzz target (fuzz/, cargo-fuzz + libFuzzer, nightly toolchain) for SECONDS each
# (default 600) from a corpus seeded with real inputs (scripts/fuzz_seed.py); findings land in
# fuzz/artifacts/<target>/ and make this script fail. One target at a time, on JOBS cores.
#   usage: scripts/fuzz.sh [TARGET ...]    (default: request frame manifest npy)
#   needs: rustup toolchain install nightly; cargo install cargo-fuzz
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_EACH=${SECONDS_EACH:-600}
JOBS=${JOBS:-1}
targets=("${@:-request frame manifest npy}")
[ -d fuzz/corpus/request ] || .venv/bin/python scripts/fuzz_seed.py
mkdir -p fuzz/logs
# Several jobs run as forked workers whose logs libFuzzer writes to fuzz-N.log in the cwd.
parallel=(); [ "$JOBS" -gt 1 ] && parallel=(-jobs="$JOBS" -workers="$JOBS")
for t in ${targets[*]}; do
  echo "fuzzing $t for ${SECONDS_EACH}s"
  cargo +nightly fuzz run "$t" -- -max_total_time="$SECONDS_EACH" -timeout=10 -rss_limit_mb=2048 \
    "${parallel[@]}" -print_final_stats=1 > "fuzz/logs/$t.log" 2>&1 || {
      echo "fuzz target $t found a crash, hang or leak: see fuzz/logs/$t.log and fuzz/artifacts/$t/"
      exit 1
    }
  grep -E 'stat::number_of_executed_units|stat::peak_rss_mb|cov:' "fuzz/logs/$t.log" | tail -3
done
