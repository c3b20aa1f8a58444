#!/usr/bin/env bash
# One call on the GPU machine, run from the source tree (no install): the GPU tests and/or the
# benchmarks, full logs and result files under $OUT, a short summary last.
#
#   bash benchmarks/gpu_check.sh all [MODULE...]          # tests, then the benchmarks
#   bash benchmarks/gpu_check.sh tests                    # GPU tests only
#   bash benchmarks/gpu_check.sh bench [MODULE...]        # benchmarks whose module names match
#   bash benchmarks/gpu_check.sh compare TREE [MODULE...] # TREE's paiworld rows, then ours
#   TESTS="tests/test_geo_rope_triton.py" bash benchmarks/gpu_check.sh all geo_rope
#
# compare: another source tree (e.g. `git archive` of an earlier commit) timed with its own
# harness, then this tree, module by module (default geo_rope relation cross_view), the
# paiworld peers and SDPA cuDNN only (PEERS, comma-separated substrings of peer names,
# overrides); the rows are paired (benchmarks/compare.py).
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/paiworld_gpu_check}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
mode=${1:-all}
shift || true

{ nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv
  python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__)"
  git rev-parse --short HEAD 2>/dev/null; } | tee "$OUT/env.txt"
python -c "import paiworld.kernels.attention.op" || exit 1

status=0
if [[ $mode == tests || $mode == all ]]; then
  # On a CUDA machine the triton-backend parity tests run on the GPU, plus the gpu-marked ones.
  # Autotuning compiles every candidate of each new shape key: with pytest-xdist (in the
  # device image) the test files' compiles run in parallel worker processes.
  workers=()
  python -c "import xdist" 2>/dev/null && workers=(-n 8)
  # shellcheck disable=SC2086
  python -m pytest ${TESTS:-tests} -q -rs -p no:cacheprovider "${workers[@]}" \
    -k "triton or gpu or cuda" 2>&1 | tee "$OUT/gpu_tests.log" | tail -n 40
  status=${PIPESTATUS[0]}
fi
if [[ $mode == bench || $mode == all ]]; then
  only=()
  [[ $# -gt 0 ]] && only=(--only "$@")
  python -m benchmarks.run --out "$OUT" "${only[@]}" > "$OUT/bench.log" 2>&1
  bstatus=$?
  [[ $status -eq 0 ]] && status=$bstatus
  grep -E "Traceback|Error" "$OUT/bench.log" | head -n 20
  echo "=== summary ==="
  [[ $mode == all ]] && tail -n 3 "$OUT/gpu_tests.log"
  cat "$OUT/results.md" 2>/dev/null || tail -n 40 "$OUT/bench.log"
fi
if [[ $mode == compare ]]; then
  tree=$1
  shift
  modules=("$@")
  [[ ${#modules[@]} -eq 0 ]] && modules=(geo_rope relation cross_view)
  IFS=',' read -r -a peers <<< "${PEERS:-triton,auto,sdpa cudnn (no rope)}"
  # Both trees' kernels compiled first, side by side (one process per tree, module and
  # attention head dim), so that the timed runs find them in Triton's disk cache.
  for dir in "$tree" .; do
    for module in "${modules[@]}"; do
      groups=("")
      [[ $module == cross_view ]] && groups=(D128 D64 D256 D32)
      for group in "${groups[@]}"; do
        name="warm_$(basename "$dir")_${module}_${group}"
        python benchmarks/compare.py run "$dir" --warm --out "$OUT/$name.json" \
          --only "$module" --peers "${peers[@]}" ${group:+--groups "$group"} \
          > "$OUT/$name.log" 2>&1 &
      done
    done
  done
  wait
  # Then module by module, so what ran is kept if the call is cut short: TREE's rows, then
  # this tree's, the same peers (this tree's rows file included).
  for module in "${modules[@]}"; do
    python benchmarks/compare.py run "$tree" --out "$OUT/before_$module.json" \
      --only "$module" --peers "${peers[@]}" > "$OUT/before_$module.log" 2>&1 || status=1
    python -m benchmarks.run --only "$module" --peers "${peers[@]}" --out "$OUT/after_$module" \
      > "$OUT/after_$module.log" 2>&1 || status=1
    grep -hE "Traceback|Error" "$OUT/before_$module.log" "$OUT/after_$module.log" | head -n 10
  done
  echo "=== summary ==="
  for module in "${modules[@]}"; do
    python benchmarks/compare.py diff "$OUT/before_$module.json" \
      "$OUT/after_$module/results.json" || status=1
  done
fi
exit $status
