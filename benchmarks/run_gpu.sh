#!/usr/bin/env bash
# Build + tests + benchmarks on a GPU machine in one call; logs and JSON go to $OUT.
# Baseline wheels (fla) are taken from .whl/ when present (../shared/tools/baseline-wheels.sh).
set -uo pipefail
OUT=${OUT:-/tmp/horizonstream-gpu}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
if ls .whl/*.whl > /dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl \
    && export PYTHONPATH=/tmp/site
fi
start=$(date +%s)
if ! MAX_JOBS=16 TORCH_CUDA_ARCH_LIST=9.0 python3 setup.py build_ext --inplace > "$OUT/build.log" 2>&1; then
  tail -60 "$OUT/build.log"
  exit 1
fi
echo "build: $(( $(date +%s) - start )) s"
export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
python3 -c "import horizonstream_kernels as hk, torch; print('cuda kernels built:', hk.has_cuda_kernels(), '| torch', torch.__version__)"
run_tests() {
# HS_TESTS narrows the test run (default: the whole suite); groups separated by ';' run as
# separate pytest calls (each stops at its first failure, each under HS_TEST_TIMEOUT).
IFS=';' read -ra groups <<< "${HS_TESTS:-tests}"
n=0
for group in "${groups[@]}"; do
  n=$((n + 1))
  echo "== tests [$n]: $group"
  timeout "${HS_TEST_TIMEOUT:-400}" python3 -m pytest -q -rs -x $group 2>&1 | tee "$OUT/tests_$n.log" | tail -15
done
}

run_benchmarks() {
# HS_SUITE: space-separated benchmark suites, each run on its own (own JSON, own time limit
# HS_BENCH_TIMEOUT) so that one slow suite cannot take the others' results with it.
# An entry may name a dtype: "gated_delta:float32" runs that suite with --dtype float32.
for entry in ${HS_SUITE:-gla local_attention}; do
  suite=${entry%%:*}
  dtype_args=() tag=$suite
  if [ "$entry" != "$suite" ]; then dtype_args=(--dtype "${entry#*:}"); tag="${suite}_${entry#*:}"; fi
  echo "== bench $entry"
  timeout "${HS_BENCH_TIMEOUT:-300}" python3 -m horizonstream_kernels.bench --device cuda --suite "$suite" \
    ${dtype_args[@]+"${dtype_args[@]}"} ${HS_BENCH_ARGS:-} --json "$OUT/bench_cuda_$tag.json" 2>&1 \
    | tee "$OUT/bench_cuda_$tag.log" | grep -v '^\['
done

}

# HS_BENCH_FIRST=1 times before testing (when device time is short and timings matter most).
if [ "${HS_BENCH_FIRST:-0}" = 1 ]; then run_benchmarks; run_tests; else run_tests; run_benchmarks; fi
