#!/usr/bin/env bash
# The GPU check of issue 17, one script of a few minutes on one CUDA GPU (H100-class):
#   1. the CUDA tests (tests/test_cuda.py) and the CPU data-parallel tests (tests/test_distributed.py);
#   2. the CUDA speed bench: X-TRACK (the paper's) and X-TRACK-ctx, fp32 and bf16, training at batch 4096 and
#      inference at batch 32768 and 1, plus one DDP process over NCCL (--ddp 1);
#   3. short data-parallel runs of `xtrack train` on the GPU through torchrun: one process over NCCL, and two
#      processes sharing the GPU (gloo), each with its loss curve and the runtime it recorded.
# It prints the figures for docs/benchmarks.md (GPU name first) and ends non-zero if a step failed.
#
# Usage: bash bench/gpu_check.sh [WHEELS_DIR]
#   Runs in the repository root, with the first `python3` on PATH (PYTHON=... to choose another), which must
#   hold a CUDA build of torch and torch-geometric. xtrack itself is not installed: the script points
#   PYTHONPATH at a package folder linked to this checkout. WHEELS_DIR: wheels of what that python lacks
#   (offline GPU machines: polars), installed into a temporary folder.
#   GPU_CHECK_DRY=1 runs every step on the CPU with tiny batches (a check of the script, no figures).
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${PYTHON:-python3}
export PYTHONUNBUFFERED=1 COLUMNS=200
WORK=$(mktemp -d /tmp/xtrack-gpu-check.XXXXXX)
FAILED=()
step() {  # step NAME COMMAND...: run, report, remember failures
    local name=$1; shift
    echo "=== $name"
    local t0=$SECONDS
    if "$@"; then echo "--- $name: ok ($((SECONDS - t0)) s)"; else echo "--- $name: FAILED ($((SECONDS - t0)) s)"; FAILED+=("$name"); fi
}

if [ -n "${1:-}" ]; then
    $PY -m pip install -q --no-index --no-deps --no-compile --target "$WORK/site" "$1"/*.whl || exit 1
    export PYTHONPATH="$WORK/site${PYTHONPATH:+:$PYTHONPATH}"
fi
# the package layout of pyproject.toml (xtrack.model = model/, ...) as links to this checkout
mkdir -p "$WORK/pkg/xtrack"
for f in xtrack/*; do ln -s "$ROOT/$f" "$WORK/pkg/xtrack/"; done
for d in model pipeline viz cli; do ln -s "$ROOT/$d" "$WORK/pkg/xtrack/$d"; done
export PYTHONPATH="$WORK/pkg${PYTHONPATH:+:$PYTHONPATH}"

if [ "${GPU_CHECK_DRY:-0}" = 1 ]; then
    DEV=cpu; export XTRACK_CUDA_TEST_DEVICE=cpu
    BENCH=(--device cpu --reps 1 --batch-size 64); REPS_NOTE="dry run on the CPU: no figures"
else
    DEV=cuda
    BENCH=(--device cuda --reps 20); REPS_NOTE="best of 20 repetitions"
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
fi
$PY - <<'EOF' || exit 1
import sys, torch, xtrack.pipeline.train  # noqa: F401  (xtrack and its dependencies importable)
print(f"python {sys.version.split()[0]}, torch {torch.__version__}, cuda {torch.version.cuda}, "
      f"gpu {torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'none'}, "
      f"gpus {torch.cuda.device_count()}")
EOF

step "CUDA tests" $PY -m pytest -q -p no:cacheprovider tests/test_cuda.py
step "data-parallel tests (CPU, gloo)" $PY -m pytest -q -p no:cacheprovider tests/test_distributed.py

echo "=== speed ($REPS_NOTE)"
for preset in x-track x-track-ctx; do
    for precision in fp32 bf16; do
        step "bench $preset $precision" $PY bench/model_speed.py --preset $preset --precision $precision "${BENCH[@]}"
    done
done
step "bench x-track ddp 1 (NCCL on a GPU)" $PY bench/model_speed.py --preset x-track --ddp 1 "${BENCH[@]}"

# a windows file through the real pipeline (the end-to-end test's synthetic tracks, 25 train / 10 val windows)
$PY -c "import sys; sys.path.insert(0, 'tests'); from pathlib import Path; \
from test_train_predict_evaluate import build_windows; build_windows(Path(sys.argv[1]))" "$WORK" || exit 1
TRAIN=(train "$WORK/windows.parquet" --model x-track --epochs 3 --batch-size 8 --mirror-p 0.5 --device $DEV)
show_run() {  # the loss curve and the runtime a run recorded
    $PY -c "import json, sys, polars as pl; d = sys.argv[1]; print(pl.read_parquet(d + '/metrics.parquet')); \
print('runtime:', json.load(open(d + '/train_config.json')).get('runtime'))" "$1"
}
step "train, one process" $PY -m xtrack.cli.main "${TRAIN[@]}" --out "$WORK/run_plain"
show_run "$WORK/run_plain"
step "train, torchrun 1 process (NCCL on a GPU)" $PY -m torch.distributed.run --standalone --nproc-per-node 1 \
    -m xtrack.cli.main "${TRAIN[@]}" --out "$WORK/run_ddp1"
show_run "$WORK/run_ddp1"
step "train, --nproc 2 sharing the device (gloo)" $PY -m xtrack.cli.main "${TRAIN[@]}" --nproc 2 --out "$WORK/run_ddp2"
show_run "$WORK/run_ddp2"

rm -rf "$WORK"
if [ ${#FAILED[@]} -gt 0 ]; then echo "FAILED: ${FAILED[*]}"; exit 1; fi
echo "all steps passed"
