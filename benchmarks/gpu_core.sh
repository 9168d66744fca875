#!/usr/bin/env bash
# Core GPU run on the device machine (after `source .devtools/setup.sh`): CUDA tests of the core, then the large
# benchmark (300 frames x 30 scales, streamed) with CPU and CUDA query timings. Results go to $OUT.
set -uo pipefail
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
lscpu | grep -m1 'Model name'
python3 -m pytest -q -p no:cacheprovider tests/test_kmeans.py tests/test_query.py tests/test_synthetic.py -m gpu 2>&1 | tail -5
python3 benchmarks/core_benchmark.py --preset large --device cuda --query-devices cpu cuda --skip-patch --quiet \
    --feature-device cuda --workdir /tmp/bench --output "$OUT/core_large_gpu.json" 2>&1 | tail -60
