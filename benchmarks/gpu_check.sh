#!/usr/bin/env bash
# One GPU, a few minutes: `pi05` at full size in bf16 -- bf16 vs fp32 agreement, chunk latency
# (goal <= 40 ms on an H100), the step under torch.compile, LoRA training steps/s at batch 32.
# Stages and tolerances: benchmarks/gpu_check.py. Each stage's result is written as it ends.
#   benchmarks/gpu_check.sh                                             # GPU: results/bench/gpu_check_pi05.json
#   benchmarks/gpu_check.sh --reduced --device cpu --json /tmp/g.json   # a CPU try at reduced size
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-16}"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || true
exec timeout 540 python benchmarks/gpu_check.py --compile \
    --json results/bench/gpu_check_pi05.json "$@"
