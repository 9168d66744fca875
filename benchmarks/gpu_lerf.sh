#!/usr/bin/env bash
# GPU run for vqff-lerf + export (after `source .devtools/setup.sh`): trains on the synthetic scene, times the
# amortized vs naive multi-scale render, then exports the run (30 CLIP scales + DINO) with per-stage timings.
set -uo pipefail
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader
python3 benchmarks/lerf_benchmark.py --preset gpu --device cuda --iterations "${LERF_ITERS:-500}" \
    --scene-dir /tmp/lerf_scene --work-dir /tmp/lerf_runs --output "$OUT/lerf_gpu.json" 2>&1 | tail -25
cfg=$(find /tmp/lerf_runs -name config.yml | head -1)
echo "run: $cfg"
timeout 150 ns-vqff export --load-config "$cfg" --output /tmp/lerf.vqff --downscale 1 2>&1 | tail -25
