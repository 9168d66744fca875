#!/usr/bin/env bash
# `ns-vqff eval` on the GPU machine (after `source .devtools/setup.sh`): the eval tests, then the synthetic scene
# (a) at the CPU table's size, for a side-by-side, and (b) at LERF's scale (300 frames x 30 scales x 512-d), both
# with the paper's full sweeps on CUDA. Reports, Markdown and plots go to $OUT/eval_{cpu_size,large}/.
#
# setup.sh writes random AlexNet weights under the pretrained name (so that nerfstudio models build); the eval
# rejects them (hash check) and reports LPIPS as unavailable, so TORCH_HOME is left as it is.
set -uo pipefail
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
lscpu | grep -m1 'Model name'
python3 -m pytest -q -p no:cacheprovider tests/test_eval.py -m "not slow" 2>&1 | tail -3
python3 -m vqff_ns.eval.cli --synthetic --device cuda --output-dir "$OUT/eval_cpu_size" --alpha-sweep 0.02 0.1 \
    2>&1 | tail -25
python3 -m vqff_ns.eval.cli --synthetic --device cuda --output-dir "$OUT/eval_large" --alpha-sweep 0.02 0.1 \
    --scene.num-frames 300 --scene.num-scales 30 2>&1 | tail -25
rm -f "$OUT"/eval_*/*.vqff  # the quantized scenes are rebuilt by the command; keep $OUT small
cat "$OUT/eval_large/report.md"
