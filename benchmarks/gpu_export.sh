#!/usr/bin/env bash
# GPU run for #3/#5 (after `source .devtools/setup.sh`): trains vqff-lerf and/or vqff-langsplat on the synthetic
# scene, then benchmarks `ns-vqff export` on the runs (seconds/frame by stage, peak GPU memory, query vs render).
#   WHICH=lerf|langsplat|both LERF_ITERS=2000 LANGSPLAT_ITERS=3000 bash benchmarks/gpu_export.sh
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-bench_out}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
WHICH=${WHICH:-both}
if [[ $WHICH == lerf || $WHICH == both ]]; then
    python3 benchmarks/lerf_benchmark.py --preset gpu --device cuda --iterations "${LERF_ITERS:-2000}" \
        --scene-dir /tmp/lerf_scene --work-dir /tmp/lerf_runs --output "$OUT/lerf_gpu.json" 2>"$OUT/lerf_train.log" | tail -20
    cfg=$(find /tmp/lerf_runs -name config.yml | head -1)
    python3 benchmarks/export_benchmark.py --load-config "$cfg" --downscale "${EXPORT_DOWNSCALE:-1}" \
        --work-dir /tmp/export --output "$OUT/export_lerf_gpu.json" --quiet 2>"$OUT/export_lerf.log"
    tail -3 "$OUT/export_lerf.log"
fi
if [[ $WHICH == langsplat || $WHICH == both ]]; then
    python3 benchmarks/langsplat_benchmark.py --preset gpu --device cuda --quiet --latent-dims 8 --skip-parity \
        --iterations "${LANGSPLAT_ITERS:-3000}" --workdir /tmp/langsplat --output "$OUT/langsplat_train.json" \
        2>"$OUT/langsplat_train.log" | tail -12
    cfg=$(find /tmp/langsplat -name config.yml | head -1)
    python3 benchmarks/export_benchmark.py --load-config "$cfg" --downscale "${EXPORT_DOWNSCALE:-1}" \
        --work-dir /tmp/export --output "$OUT/export_langsplat_gpu.json" --quiet 2>"$OUT/export_langsplat.log"
    tail -3 "$OUT/export_langsplat.log"
fi
