#!/usr/bin/env bash
# One call on the GPU machine, run from the source tree (no install): the GPU tests and/or the
# benchmarks, full logs and result files under $OUT, a short summary last.
#
#   bash benchmarks/gpu_check.sh all [MODULE...]          # tests, then the benchmarks
#   bash benchmarks/gpu_check.sh tests                    # GPU tests only
#   bash benchmarks/gpu_check.sh bench [MODULE...]        # benchmarks whose module names match
#   bash benchmarks/gpu_check.sh compare TREE [MODULE...] # TREE against this tree
#   bash benchmarks/gpu_check.sh check TREE [MODULE...]   # the GPU tests and compare
#   bash benchmarks/gpu_check.sh tune [TOOL...]           # benchmarks/tune_<TOOL>.py, each under
#                                                         # TUNE_S seconds (default 240;
#                                                         # TOOL default attention_gluon_backward)
#   TESTS="tests/test_geo_rope_triton.py" bash benchmarks/gpu_check.sh all geo_rope
#   QUICK=1 ...                                           # compare/check at the quick shapes
#   HEAD_DIMS="D128 D64" ...                              # compare/check these attention groups
#   ROUNDS=3 ...                                          # compare/check rounds (default 2)
#   BENCH_ROUNDS=3 ...                                    # bench/all: each case's fastest of 3
#   BENCH_GROUPS="D128 D64" ...                           # bench/all: these case groups only
#   PAIWORLD_COMMIT=abc1234 ...                           # the commit of a tree without .git
#   NEW_KERNEL_TESTS="tests/a.py" NEW_KERNEL_S=300 ...    # run alone first, under a timeout
#
# compare: another source tree (e.g. `git archive` of an earlier commit) timed with its own
# harness, then this tree, module by module (default geo_rope relation cross_view), the
# paiworld peers and SDPA cuDNN only (PEERS, comma-separated substrings of peer names,
# overrides), the two trees alternately ROUNDS times; the rows are paired, each at its fastest
# round (benchmarks/compare.py). Both trees' kernels are compiled
# first, side by side (with the GPU tests in `check`), so the timed runs compile nothing.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/paiworld_gpu_check}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
mode=${1:-all}
shift || true
status=0

{ nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv
  python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__)"
  echo "commit ${PAIWORLD_COMMIT:-$(git rev-parse --short HEAD 2>/dev/null)}"
} | tee "$OUT/env.txt"
python -c "import paiworld.kernels.attention.op" || exit 1

NEW_KERNEL_TESTS=${NEW_KERNEL_TESTS:-}
run_tests() {
  # On a CUDA machine the triton-backend parity tests run on the GPU, plus the gpu-marked ones.
  # Autotuning compiles every candidate of each new shape key: with pytest-xdist (in the
  # device image) the test files' compiles run in parallel worker processes.
  # NEW_KERNEL_TESTS (kernels not yet run on a GPU, which may hang on a barrier) run first on
  # their own, under NEW_KERNEL_S seconds, so a hang costs that much and the rest still runs.
  local workers=() ignore=() file status=0
  # One worker per core but two (the compiles are CPU-bound; the GPU has room for the
  # workers' contexts), at most 14.
  local n
  n=$(( $(nproc) - 2 ))
  (( n > 14 )) && n=14
  (( n < 1 )) && n=1
  python -c "import xdist" 2>/dev/null && workers=(-n "$n")
  for file in $NEW_KERNEL_TESTS; do
    ignore+=(--ignore "$file")
    [[ -z ${TESTS:-} || " ${TESTS} " == *" $file "* ]] || continue
    timeout "${NEW_KERNEL_S:-300}" python -m pytest "$file" -q -x -rfs -p no:cacheprovider \
      > "$OUT/gpu_tests_$(basename "$file" .py).log" 2>&1 || status=1
    tail -n 3 "$OUT/gpu_tests_$(basename "$file" .py).log"
  done
  # shellcheck disable=SC2086
  python -m pytest ${TESTS:-tests} "${ignore[@]}" -q -rfs -p no:cacheprovider "${workers[@]}" \
    -k "triton or gpu or cuda" > "$OUT/gpu_tests.log" 2>&1 || status=1
  return $status
}

peers() { IFS=',' read -r -a PEER_LIST <<< "${PEERS:-triton,auto,sdpa cudnn (no rope)}"; }
HEAD_DIMS=${HEAD_DIMS:-D128 D64 D256 D32}  # the attention groups compare times
ROUNDS=${ROUNDS:-2}  # compare: the two trees timed alternately this many times

warm_trees() {  # TREE MODULE...: one process per tree, module and attention head dim
  local tree=$1 dir module group name pids=()
  shift
  peers
  for dir in "$tree" .; do
    for module in "$@"; do
      local groups=("")
      [[ $module == cross_view ]] && read -r -a groups <<< "$HEAD_DIMS"
      for group in "${groups[@]}"; do
        name="warm_$(basename "$dir")_${module}_${group}"
        python benchmarks/compare.py run "$dir" --warm --out "$OUT/$name.json" ${QUICK:+--quick} \
          --only "$module" --peers "${PEER_LIST[@]}" ${group:+--groups "$group"} \
          > "$OUT/$name.log" 2>&1 &
        pids+=($!)
      done
    done
  done
  wait "${pids[@]}"
}

time_trees() {  # TREE MODULE...: module by module, so what ran is kept if a call is cut short;
  # each module's two trees alternately, ROUNDS times (diff takes each row's fastest round)
  local tree=$1 module round
  shift
  peers
  for module in "$@"; do
    local groups=()
    [[ $module == cross_view ]] && read -r -a groups <<< "$HEAD_DIMS"
    for round in $(seq "$ROUNDS"); do
      python benchmarks/compare.py run "$tree" --out "$OUT/before_$module.$round.json" \
        ${QUICK:+--quick} --only "$module" --peers "${PEER_LIST[@]}" \
        ${groups[0]:+--groups "${groups[@]}"} > "$OUT/before_$module.$round.log" 2>&1 || status=1
      python -m benchmarks.run --only "$module" --peers "${PEER_LIST[@]}" ${QUICK:+--quick} \
        ${groups[0]:+--groups "${groups[@]}"} --out "$OUT/after_$module.$round" \
        > "$OUT/after_$module.$round.log" 2>&1 || status=1
    done
    grep -hE "Traceback|Error" "$OUT/before_$module".*.log "$OUT/after_$module".*.log | head -n 10
  done
}

if [[ $mode == tests || $mode == all ]]; then
  run_tests || status=1
  tail -n 40 "$OUT/gpu_tests.log"
fi
if [[ $mode == bench || $mode == all ]]; then
  only=()
  [[ $# -gt 0 ]] && only=(--only "$@")
  groups=()
  [[ -n ${BENCH_GROUPS:-} ]] && read -r -a groups <<< "$BENCH_GROUPS"
  python -m benchmarks.run --out "$OUT" --rounds "${BENCH_ROUNDS:-1}" "${only[@]}" \
    ${groups[0]:+--groups "${groups[@]}"} > "$OUT/bench.log" 2>&1 || status=1
  grep -E "Traceback|Error" "$OUT/bench.log" | head -n 20
  echo "=== summary ==="
  [[ $mode == all ]] && tail -n 3 "$OUT/gpu_tests.log"
  cat "$OUT/results.md" 2>/dev/null || tail -n 40 "$OUT/bench.log"
fi
if [[ $mode == tune ]]; then
  tools=("$@")
  [[ ${#tools[@]} -eq 0 ]] && tools=(attention_gluon_backward)
  for tool in "${tools[@]}"; do
    timeout "${TUNE_S:-240}" python -m "benchmarks.tune_$tool" > "$OUT/tune_$tool.txt" 2>&1 \
      || status=1
  done
  echo "=== summary ==="
  for tool in "${tools[@]}"; do
    grep -E "Traceback|Error" "$OUT/tune_$tool.txt" | head -n 5
    sed -n '/^=== /,$p' "$OUT/tune_$tool.txt"
  done
fi
if [[ $mode == compare || $mode == check ]]; then
  tree=$1
  shift
  modules=("$@")
  [[ ${#modules[@]} -eq 0 ]] && modules=(geo_rope relation cross_view)
  tests_pid=
  if [[ $mode == check ]]; then
    run_tests &
    tests_pid=$!
  fi
  warm_trees "$tree" "${modules[@]}"
  if [[ -n $tests_pid ]]; then
    wait "$tests_pid" || status=1
  fi
  time_trees "$tree" "${modules[@]}"
  echo "=== summary ==="
  [[ $mode == check ]] && grep -E "passed|failed|error" "$OUT/gpu_tests.log" | tail -n 15
  for module in "${modules[@]}"; do
    befores=() afters=()
    for round in $(seq "$ROUNDS"); do
      befores+=("$OUT/before_$module.$round.json")
      afters+=("$OUT/after_$module.$round/results.json")
    done
    python benchmarks/compare.py diff "$(IFS=,; echo "${befores[*]}")" \
      "$(IFS=,; echo "${afters[*]}")" || status=1
  done
fi
exit $status
