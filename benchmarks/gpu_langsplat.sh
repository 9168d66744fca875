#!/usr/bin/env bash
# GPU run for vqff-langsplat (after `source .devtools/setup.sh`): gsplat JIT compile happens in the first test.
set -uo pipefail
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name --format=csv,noheader
python3 -m pytest -q -p no:cacheprovider tests/test_rasterize.py tests/test_langsplat_model.py tests/test_local.py -m gpu 2>&1 | tail -15
python3 benchmarks/langsplat_benchmark.py --preset gpu --device cuda --quiet --region-images 4 --latent-dims 8 \
    --workdir /tmp/langsplat --output "$OUT/langsplat_gpu.json" 2>&1 | tail -40
