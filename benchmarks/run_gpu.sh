#!/usr/bin/env bash
# Build + tests + benchmarks on a GPU machine in one call; logs and JSON go to $OUT.
#
# Everything a step writes is bundled into $OUT/results.tar.gz (folder horizonstream-gpu-logs)
# after every step (the device
# tool returns at most 8 files, and a call cut by its time limit returns only what is
# already there), with $OUT/summary.txt beside it (the lines worth reading first).
#
# Environment:
#   HS_TESTS         test groups separated by ';' (default: the whole suite); each group is one
#                    pytest call under HS_TEST_TIMEOUT (default 400 s); HS_PYTEST_ARGS
#                    (default "-q -rfs --tb=line") replaces the options of every group.
#   HS_SUITE         benchmark suites separated by spaces, each "suite" or "suite:dtype"
#                    (gated_delta:float32), optionally "@seconds" (gla@200: that suite's
#                    limit), else each under HS_BENCH_TIMEOUT (default 300 s);
#                    HS_BENCH_ARGS are added to every suite (e.g. --no-sweep).
#   HS_MODEL         model benchmark runs separated by ';', each the arguments of
#                    `python -m horizonstream.bench --device cuda` (e.g. "--preset release
#                    --size 518x154 --dtype bf16 --frames 200,1000"), each under
#                    HS_MODEL_TIMEOUT (default 300 s).
#   HS_PROFILE=1     per-kernel device time of each op at its bar shapes
#                    (`python -m horizonstream_kernels.profile`), under HS_PROFILE_TIMEOUT
#                    (default 240 s); HS_PROFILE_ARGS are added (e.g. "--only chunk_gla").
#   HS_NCU           a kernel-name regex: Nsight Compute's stall, occupancy and memory sections
#                    for its first HS_NCU_COUNT (default 1) launches while
#                    `python -m horizonstream_kernels.profile --device cuda $HS_NCU_ARGS` runs
#                    (e.g. HS_NCU=gd_prep16 HS_NCU_ARGS="--only chunk_gated_delta"), under
#                    HS_NCU_TIMEOUT (default 180 s); step "ncu" of HS_ORDER (appended when
#                    HS_NCU is set and HS_ORDER is not). HS_NCU_SOURCE=1: then the first such
#                    launch's source page as well (SASS with per-instruction stall samples,
#                    ncu_source.csv in the logs), under the same limit.
#   HS_ACCURACY=1    the output error of chunk_gated_delta and of fla's chunk_kda against fp64
#                    (benchmarks/gd_accuracy_vs_fla.py, fp32 and bf16, release flags), under
#                    HS_ACCURACY_TIMEOUT (default 120 s), HS_ACCURACY_ARGS added (--T, --H);
#                    step "accuracy" of HS_ORDER (appended when HS_ACCURACY=1 and HS_ORDER is not).
#   HS_TRACE=1       the block-by-block trace of the bf16 release forward (the transform beside
#                    the walk, before it, and plain: `python -m horizonstream_kernels.gd_trace`;
#                    HS_TRACE_ARGS="--dtype float32": the fp32 one),
#                    under HS_TRACE_TIMEOUT (default 120 s), HS_TRACE_ARGS added; step "trace" of
#                    HS_ORDER (appended when HS_TRACE=1 and HS_ORDER is not).
#   HS_ORDER         the steps in order, from "tests profile bench model ncu accuracy trace" (the default;
#                    "bench tests ..." when timings matter most).
#   HS_SKIP_TESTS=1  runs no tests.
#   HS_PREBUILT=1    no build: the extension that benchmarks/prebuild_for_gpu.sh built on the CPU
#                    machine, carried with its stamp, when the stamp matches the sources sent
#                    (else it builds as usual and says why).
#   HORIZONSTREAM_CUDA_SOURCES=gla (setup.py) builds only those CUDA files: a quicker call
#                    when one kernel is under work (the other ops then have no CUDA kernels).
# Baseline wheels (fla) are taken from .whl/ when present (../shared/tools/baseline-wheels.sh).
# Triton's compiled kernels and autotuning results and Inductor's cache (FlexAttention) are
# kept in .triton_cache/ and .inductor_cache/ and returned as $OUT/gpu_caches.tar.gz (when it
# fits in 16 MB) and $OUT/triton_autotune.tar.gz (always): unpack them in the repository root
# and name both folders in the next call's carry, so that fla's autotuning and
# FlexAttention's compile are not paid again.
set -uo pipefail
OUT=${OUT:-/tmp/horizonstream-gpu}
mkdir -p "$OUT"
# logs live outside $OUT (every file under $OUT comes back and counts towards the 8) and
# travel as one archive
LOGS=/tmp/horizonstream-gpu-logs
rm -rf "$LOGS"
mkdir -p "$LOGS"
SUMMARY="$OUT/summary.txt"
: > "$SUMMARY"
export PYTHONUNBUFFERED=1
export TRITON_CACHE_DIR="$PWD/.triton_cache" TRITON_CACHE_AUTOTUNING=1
export TORCHINDUCTOR_CACHE_DIR="$PWD/.inductor_cache"
mkdir -p "$TRITON_CACHE_DIR" "$TORCHINDUCTOR_CACHE_DIR"
# fla's Triton autotuning results from earlier runs (benchmarks/triton_autotune_h100.tar.gz: H100
# runs, and one fp32 backward kernel tuned on an H200 in run 30,
# committed: a few KB of *.autotune.json) seed the cache, so that fla's first call of a shape
# picks its configuration without re-timing every candidate (its fp32 backward took > 250 s of
# a call to autotune, and cut the row). Files already in .triton_cache are kept. Triton still
# compiles the chosen kernels; the keys hold the kernel source's hash, so another fla or
# Triton version just autotunes again.
[ -f benchmarks/triton_autotune_h100.tar.gz ] && tar -xzf benchmarks/triton_autotune_h100.tar.gz --skip-old-files 2> /dev/null

say() { echo "$@" | tee -a "$SUMMARY"; }
bundle() {
  # a part file per process: the background bundler below and a step's own call may overlap
  local part="$OUT/.results.part.$BASHPID"
  tar -czf "$part" -C "$(dirname "$LOGS")" "$(basename "$LOGS")" 2> /dev/null && mv -f "$part" "$OUT/results.tar.gz"
  rm -f "$part"
}
bundle_caches() {
  # Triton's autotuning results (*.autotune.json, a few KB) always come back, on their own: the
  # whole cache (compiled kernels) and Inductor's cache are often past the 16 MiB a returned
  # file may have, and a dropped archive cost run 4 every autotuning result of fla.
  # (a failed tar leaves no .part behind: every file under $OUT comes back and counts)
  (find .triton_cache -name '*.autotune.json' -print0 2> /dev/null \
    | tar -czf "$OUT/triton_autotune.tar.gz.part" --null -T - 2> /dev/null) \
    && mv "$OUT/triton_autotune.tar.gz.part" "$OUT/triton_autotune.tar.gz"
  rm -f "$OUT/triton_autotune.tar.gz.part"
  tar -czf "$OUT/gpu_caches.tar.gz.part" .triton_cache .inductor_cache 2> /dev/null \
    && mv "$OUT/gpu_caches.tar.gz.part" "$OUT/gpu_caches.tar.gz"
  rm -f "$OUT/gpu_caches.tar.gz.part"
  # the device tool returns files up to 16 MiB: then Inductor's cache alone, else nothing more
  if [ -f "$OUT/gpu_caches.tar.gz" ] && [ "$(stat -c %s "$OUT/gpu_caches.tar.gz")" -gt 16000000 ]; then
    rm -f "$OUT/gpu_caches.tar.gz"
    tar -czf "$OUT/gpu_caches.tar.gz.part" .inductor_cache 2> /dev/null \
      && mv "$OUT/gpu_caches.tar.gz.part" "$OUT/gpu_caches.tar.gz"
    rm -f "$OUT/gpu_caches.tar.gz.part"
    if [ ! -f "$OUT/gpu_caches.tar.gz" ] || [ "$(stat -c %s "$OUT/gpu_caches.tar.gz")" -gt 16000000 ]; then
      rm -f "$OUT/gpu_caches.tar.gz"
      say "caches: Inductor's over 16 MB, not returned (Triton's autotuning results are)"
    else
      say "caches: Triton's compiled kernels over 16 MB, not returned (autotuning results and Inductor's are)"
    fi
  fi
}

# every 20 s as well: a call cut by the tool's time limit in the middle of a step still
# returns that step's log up to the last 20 s
( while sleep 20; do bundle; done ) &
BUNDLER=$!
trap 'kill $BUNDLER 2> /dev/null' EXIT

say "$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader)"
say "commit $(git rev-parse --short HEAD 2> /dev/null || echo '?') $(git status --porcelain 2> /dev/null | wc -l | tr -d ' ') changed files"
if ls .whl/*.whl > /dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl \
    && export PYTHONPATH=/tmp/site
fi
start=$(date +%s)
prebuilt=horizonstream_kernels/_C.cpython-"$(python3 -c 'import sys; print(f"{sys.version_info[0]}{sys.version_info[1]}")')"-x86_64-linux-gnu.so
use_prebuilt=0
if [ "${HS_PREBUILT:-0}" = 1 ]; then
  if [ ! -f "$prebuilt" ] || [ ! -f horizonstream_kernels/_C.prebuilt.sha256 ]; then
    say "HS_PREBUILT=1 but no carried $prebuilt and stamp: building"
  elif [ "$(bash benchmarks/prebuild_for_gpu.sh --stamp)" != "$(cat horizonstream_kernels/_C.prebuilt.sha256)" ]; then
    say "HS_PREBUILT=1 but the carried module was built from other sources (stamp differs): building"
    bash benchmarks/prebuild_for_gpu.sh --stamp-input > "$LOGS/stamp_input.txt"  # (to compare with the one here)
  elif ! err=$(PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} python3 -c \
      "import horizonstream_kernels as hk; assert hk.has_cuda_kernels(), 'no CUDA kernels in it'" 2>&1); then
    # (e.g. a C library older than the one it was linked against)
    say "HS_PREBUILT=1 but the carried module does not load here (${err##*$'\n'}): building"
  else
    use_prebuilt=1
  fi
fi
if [ $use_prebuilt = 1 ]; then
  say "build: none, the carried $prebuilt (HS_PREBUILT=1, its stamp matches the sources)"
elif ! MAX_JOBS=16 TORCH_CUDA_ARCH_LIST=9.0 python3 setup.py build_ext --inplace > "$LOGS/build.log" 2>&1; then
  tail -60 "$LOGS/build.log" | tee -a "$SUMMARY"
  bundle
  exit 1
else
  say "build: $(( $(date +%s) - start )) s"
fi
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
say "$(python3 -c "import horizonstream_kernels as hk, torch; print('cuda kernels built:', hk.has_cuda_kernels(), '| torch', torch.__version__)" 2>&1)"
bundle

run_tests() {
  IFS=';' read -ra groups <<< "${HS_TESTS:-tests}"
  local n=0
  for group in "${groups[@]}"; do
    n=$((n + 1))
    say "== tests [$n]: $group"
    # shellcheck disable=SC2086
    timeout "${HS_TEST_TIMEOUT:-400}" python3 -m pytest -p no:cacheprovider ${HS_PYTEST_ARGS:--q -rfs --tb=line} \
      $group > "$LOGS/tests_$n.log" 2>&1
    local rc=$?
    [ $rc = 124 ] && say "   (cut by HS_TEST_TIMEOUT)"
    grep -E "^(FAILED|ERROR)|passed|failed|error" "$LOGS/tests_$n.log" | tail -25 | tee -a "$SUMMARY"
    bundle
  done
}

run_benchmarks() {
  for entry in ${HS_SUITE-gla local_attention}; do  # HS_SUITE="" runs none
    local limit=${HS_BENCH_TIMEOUT:-300}
    if [[ $entry == *@* ]]; then limit=${entry##*@}; entry=${entry%@*}; fi
    local suite=${entry%%:*}
    local dtype_args=() tag=$suite
    if [ "$entry" != "$suite" ]; then dtype_args=(--dtype "${entry#*:}"); tag="${suite}_${entry#*:}"; fi
    say "== bench $entry"
    # shellcheck disable=SC2086
    timeout "$limit" python3 -m horizonstream_kernels.bench --device cuda --suite "$suite" \
      ${dtype_args[@]+"${dtype_args[@]}"} ${HS_BENCH_ARGS:-} --json "$LOGS/bench_cuda_$tag.json" \
      > "$LOGS/bench_cuda_$tag.log" 2>&1
    [ $? = 124 ] && say "   (cut by its time limit, $limit s)"
    # each row is a progress line "[i/n] op pass impl shape" followed by its timing line
    awk '/^\[/ { if (p != "") print p " | (no timing)"; p = $0; next }
         /^    [0-9]/ { print p " |" $0; p = "" }
         END { if (p != "") print p " | (unfinished)" }' "$LOGS/bench_cuda_$tag.log" >> "$SUMMARY"
    grep -E 'x$|Error|error' "$LOGS/bench_cuda_$tag.log" | tail -30 | tee -a "$SUMMARY" > /dev/null
    bundle
    bundle_caches
  done
}

run_model() {
  [ -z "${HS_MODEL:-}" ] && return
  IFS=';' read -ra runs <<< "$HS_MODEL"
  local n=0
  for args in "${runs[@]}"; do
    n=$((n + 1))
    say "== model [$n]: $args"
    # shellcheck disable=SC2086
    timeout "${HS_MODEL_TIMEOUT:-300}" python3 -m horizonstream.bench --device cuda $args \
      --json "$LOGS/model_$n.json" > "$LOGS/model_$n.log" 2>&1
    [ $? = 124 ] && say "   (cut by HS_MODEL_TIMEOUT)"
    tail -12 "$LOGS/model_$n.log" | tee -a "$SUMMARY" > /dev/null
    bundle
  done
}

run_profile() {
  [ "${HS_PROFILE:-0}" = 1 ] || return
  say "== profile ${HS_PROFILE_ARGS:-}"
  # shellcheck disable=SC2086
  timeout "${HS_PROFILE_TIMEOUT:-240}" python3 -m horizonstream_kernels.profile --device cuda ${HS_PROFILE_ARGS:-} \
    --json "$LOGS/profile.json" > "$LOGS/profile.log" 2>&1
  [ $? = 124 ] && say "   (cut by HS_PROFILE_TIMEOUT)"
  grep -v "USDT\|^$" "$LOGS/profile.log" >> "$SUMMARY"
  bundle
}

run_ncu() {
  [ -z "${HS_NCU:-}" ] && return
  say "== ncu -k regex:$HS_NCU ${HS_NCU_ARGS:-}"
  # shellcheck disable=SC2086
  timeout "${HS_NCU_TIMEOUT:-180}" ncu --target-processes all -k "regex:$HS_NCU" -c "${HS_NCU_COUNT:-1}" \
    --section SpeedOfLight --section Occupancy --section LaunchStats --section WarpStateStats \
    --section SchedulerStats --section MemoryWorkloadAnalysis --section ComputeWorkloadAnalysis \
    python3 -m horizonstream_kernels.profile --device cuda ${HS_NCU_ARGS:-} > "$LOGS/ncu.log" 2>&1
  [ $? = 124 ] && say "   (cut by HS_NCU_TIMEOUT)"
  grep -E "^  [a-z_].*\(|Duration|Registers Per|Achieved Occupancy|Theoretical Occupancy|Block Limit|Warp Cycles Per Issued|Stall|No Eligible|Issued Warp|Compute \(SM\) Throughput|Memory Throughput|DRAM Throughput|L1/TEX Hit|L2 Hit|==ERROR|==WARNING" \
    "$LOGS/ncu.log" | head -80 >> "$SUMMARY"
  bundle
  if [ "${HS_NCU_SOURCE:-0}" = 1 ]; then
    # the same launch's per-instruction warp-state samples (SASS, CSV), for where a kernel waits
    say "== ncu source page (SASS with stall samples): ncu_source.csv"
    # shellcheck disable=SC2086
    timeout "${HS_NCU_TIMEOUT:-180}" ncu --target-processes all -k "regex:$HS_NCU" -c 1 \
      --section SourceCounters --section WarpStateStats --page source --print-source sass --csv \
      python3 -m horizonstream_kernels.profile --device cuda ${HS_NCU_ARGS:-} > "$LOGS/ncu_source.csv" 2>&1
    [ $? = 124 ] && say "   (cut by HS_NCU_TIMEOUT)"
    say "   $(wc -l < "$LOGS/ncu_source.csv") lines"
    bundle
  fi
}

run_accuracy() {
  [ "${HS_ACCURACY:-0}" = 1 ] || return
  say "== accuracy: chunk_gated_delta and fla's chunk_kda against fp64 ${HS_ACCURACY_ARGS:-}"
  # shellcheck disable=SC2086
  timeout "${HS_ACCURACY_TIMEOUT:-120}" python3 benchmarks/gd_accuracy_vs_fla.py ${HS_ACCURACY_ARGS:-} \
    --json "$LOGS/gd_accuracy.json" > "$LOGS/gd_accuracy.log" 2>&1
  [ $? = 124 ] && say "   (cut by HS_ACCURACY_TIMEOUT)"
  grep -v "^$" "$LOGS/gd_accuracy.log" | tail -6 >> "$SUMMARY"
  bundle
}

run_trace() {
  [ "${HS_TRACE:-0}" = 1 ] || return
  say "== trace: the release forward block by block ${HS_TRACE_ARGS:-}"
  # shellcheck disable=SC2086
  timeout "${HS_TRACE_TIMEOUT:-120}" python3 -m horizonstream_kernels.gd_trace ${HS_TRACE_ARGS:-} \
    --json "$LOGS/gd_trace.json" > "$LOGS/gd_trace.log" 2>&1
  [ $? = 124 ] && say "   (cut by HS_TRACE_TIMEOUT)"
  grep -v "^$" "$LOGS/gd_trace.log" | tail -20 >> "$SUMMARY"
  bundle
}

# HS_ORDER: the steps in order (default: the profile — our kernels only, no autotuning —
# before the baselines' benchmarks, so a call cut by its time limit still returns it)
default_order="tests profile bench model"
[ -n "${HS_NCU:-}" ] && default_order="$default_order ncu"
[ "${HS_ACCURACY:-0}" = 1 ] && default_order="$default_order accuracy"
[ "${HS_TRACE:-0}" = 1 ] && default_order="$default_order trace"
for step in ${HS_ORDER:-$default_order}; do
  case $step in
    tests) [ "${HS_SKIP_TESTS:-0}" = 1 ] || run_tests ;;
    profile) run_profile ;;
    bench) run_benchmarks ;;
    model) run_model ;;
    ncu) run_ncu ;;
    accuracy) run_accuracy ;;
    trace) run_trace ;;
    *) say "HS_ORDER: unknown step $step" ;;
  esac
done
bundle_caches
