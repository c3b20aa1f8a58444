#!/usr/bin/env bash
# One call on the GPU machine: install from the source tree, run the GPU tests and/or the
# benchmarks, keep full logs under $OUT, print a short summary last.
#
#   bash benchmarks/gpu_check.sh all                  # tests, then every benchmark
#   bash benchmarks/gpu_check.sh tests                # GPU tests only
#   bash benchmarks/gpu_check.sh bench geo_rope ...   # benchmarks whose module names match
#   TESTS="tests/test_geo_rope_triton.py" bash benchmarks/gpu_check.sh all geo_rope
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/paiworld_gpu_check}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
mode=${1:-all}
shift || true

# The device's Python environment is not writable, so run from the source tree: the package
# maps kernels/ to paiworld.kernels, which a link reproduces in this throwaway copy.
[[ -e paiworld/kernels ]] || ln -s ../kernels paiworld/kernels
export PYTHONPATH=$PWD
python -c "import paiworld.kernels" || exit 1
{ nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm,clocks.max.sm --format=csv
  python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__)"
  git rev-parse --short HEAD 2>/dev/null; } | tee "$OUT/env.txt"

status=0
if [[ $mode == tests || $mode == all ]]; then
  # On a CUDA machine the triton-backend parity tests run on the GPU, plus the gpu-marked ones.
  # Autotuning compiles every candidate config of each new shape key: with pytest-xdist (in
  # the device image) the test files' compiles run in parallel worker processes.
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
exit $status
