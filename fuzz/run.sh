#!/usr/bin/env bash
# Bounded fuzzing of farsight's input handling; not part of CI's default path.
#
#   bash fuzz/run.sh [SECONDS_PER_TARGET] [TARGET ...]     (default 60 s; all five targets)
#
# Targets (bodies in fuzz/targets.rs): image_decode (PNG/JPEG header checks and OpenCV's
# decoders, image and depth), raw_input (raw pixel and float32 depth buffers), kitti_parse
# (calib and label text, lidar projection), request (protobuf DetectRequest through every check
# and decode the server does before the pipeline).
#
# 1. Seeds: tests/fuzz_stable.rs writes valid inputs and near misses to fuzz/corpus/<target>/.
# 2. libFuzzer (coverage-guided, AddressSanitizer, debug assertions) through cargo-fuzz, when a
#    nightly toolchain and cargo-fuzz are installed (`cargo install cargo-fuzz`); crashing
#    inputs land in fuzz/artifacts/<target>/. The first build takes a while (every dependency
#    with sanitizer flags, in fuzz/target).
# 3. Always: the stable-toolchain harness (random mutation of the seeds, no coverage) for the
#    same time per target; crashing inputs land in target/fuzz-stable/<target>/.
# Exit status: non-zero if any run found a crash.
set -euo pipefail
cd "$(dirname "$0")/.."

secs=${1:-60}
shift || true
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
    targets=(image_decode raw_input kitti_parse request tracks)
fi
summary=()
failed=0

echo "== seeds"
FARSIGHT_FUZZ_CORPUS="$PWD/fuzz/corpus" cargo test -q --test fuzz_stable -- --ignored write_seed_corpus >/dev/null

if rustup toolchain list 2>/dev/null | grep -q '^nightly' && cargo fuzz --version >/dev/null 2>&1; then
    echo "== libFuzzer build (cargo +nightly fuzz build -a)"
    cargo +nightly fuzz build -a
    mkdir -p fuzz/artifacts
    for t in "${targets[@]}"; do
        echo "== libFuzzer $t for ${secs} s"
        log="fuzz/artifacts/$t.log"
        rc=0
        # Extra arguments after `--` go to libFuzzer; -fork would keep going past a crash.
        cargo +nightly fuzz run -a "$t" "fuzz/corpus/$t" -- \
            -max_total_time="$secs" -timeout=10 -rss_limit_mb=4096 -print_final_stats=1 >"$log" 2>&1 || rc=$?
        execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
        corpus=$(grep -oE '^#[0-9]+.*corp: [0-9]+' "$log" | tail -1 | grep -oE 'corp: [0-9]+' | grep -oE '[0-9]+' || true)
        crashes=$(find "fuzz/artifacts/$t" -maxdepth 1 -type f \( -name 'crash-*' -o -name 'oom-*' -o -name 'timeout-*' \) 2>/dev/null | wc -l)
        summary+=("libFuzzer   $t: ${execs:-?} executions, corpus ${corpus:-?}, ${crashes} crash/oom/timeout inputs (exit $rc)")
        if [ "$rc" -ne 0 ] || [ "$crashes" -ne 0 ]; then
            failed=1
            grep -E '^(==[0-9]+==|SUMMARY|thread .* panicked)' "$log" | head -5 || true
        fi
    done
else
    summary+=("libFuzzer   SKIPPED: needs a nightly toolchain and cargo-fuzz")
fi

for t in "${targets[@]}"; do
    echo "== stable harness $t for ${secs} s"
    rc=0
    out=$(FARSIGHT_FUZZ_SECONDS="$secs" FARSIGHT_FUZZ_TARGET="$t" \
        cargo test -q --test fuzz_stable -- --ignored fuzz_bounded --nocapture 2>/dev/null) || rc=$?
    line=$(printf '%s\n' "$out" | grep -E "^FUZZ-STABLE $t" || echo "FUZZ-STABLE $t: no result (exit $rc)")
    summary+=("stable      ${line#FUZZ-STABLE }")
    if [ "$rc" -ne 0 ]; then
        failed=1
        printf '%s\n' "$out" | grep -A1 "first crash" || true
    fi
done

echo
echo "== summary (${secs} s per target and engine)"
printf '%s\n' "${summary[@]}"
exit "$failed"
