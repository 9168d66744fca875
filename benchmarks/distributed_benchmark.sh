#!/usr/bin/env bash
# Multi-GPU scaling of `ns-vqff quantize` and `ns-vqff export` under torchrun (issue #9), plus a sharded-query check.
#
# Usage, on a multi-GPU machine, from the repository root with the package installed (e.g. after
# `source .devtools/setup.sh`):
#
#     bash benchmarks/distributed_benchmark.sh
#     GPUS="1 2 4" TASKS="quantize query" BATCH=8 bash benchmarks/distributed_benchmark.sh
#
# Environment (all optional):
#   GPUS         GPU counts to time, default "1 2 4 8" (counts above the machine's GPUs are skipped; 1 always runs,
#                it is the reference)
#   TASKS        any of "quantize export query", default all three
#   BATCH        frames per global-quantization batch, default 8 (the scene's 60 frames make 8 batches: work for 8 GPUs)
#   ITERS        vqff-lerf training iterations of the run that export renders, default 300 (timing only)
#   LOAD_CONFIG  export this trained run (its config.yml) instead of training one
#   EXPORT_ARGS  extra arguments of export (e.g. "--feature-sets clip"; "--output-name rgb" for a plain nerfacto run)
#   DOWNSCALE    render downscale of the export, default 4 (60x80 maps, like the scene's features)
#   PRESET       scene preset of lerf_benchmark.py, default gpu ("tiny": 12 small frames, a CPU check of this script)
#   QUERY_DEVICE device of the query ranks, default cuda
#   WORK         scratch folder, default /tmp/vqff_dist_bench;  OUT: table and logs, default bench_out/distributed
#
# Scene: the "gpu" preset (PRESET) of benchmarks/lerf_benchmark.py (60 frames of 240x320, ground-truth 512-d features at 8
# scales on 60x80 maps), which also trains the vqff-lerf run that export renders (30 CLIP scales + DINO). Every run is
# `torchrun --standalone --nproc_per_node N ns-vqff TASK ...`. "wall s" includes process start-up and model loading;
# "work s" is what the command reports (quantize: batches and assembly; export: rendering, quantization and assembly,
# model loading excluded); speed-up and efficiency are on work s against 1 GPU. "same" compares with the 1-GPU
# result: files byte for byte (cmp), query summaries (scale, mask area, max relevancy to 1e-6) and mask PNGs.
set -uo pipefail
export PYTHONUNBUFFERED=1 OMP_NUM_THREADS=${OMP_NUM_THREADS:-4}
GPUS=${GPUS:-"1 2 4 8"}
TASKS=${TASKS:-"quantize export query"}
BATCH=${BATCH:-8}
ITERS=${ITERS:-300}
DOWNSCALE=${DOWNSCALE:-4}
PRESET=${PRESET:-gpu}
QUERY_DEVICE=${QUERY_DEVICE:-cuda}
EXPORT_ARGS=${EXPORT_ARGS:-}
WORK=${WORK:-/tmp/vqff_dist_bench}
OUT=${OUT:-bench_out/distributed}
PY=${PY:-python3}
TORCHRUN=${TORCHRUN:-torchrun}
NS_VQFF=$(command -v ns-vqff) || { echo "ns-vqff is not on PATH: install the package first"; exit 1; }
mkdir -p "$WORK" "$OUT"
NGPU=$(nvidia-smi --list-gpus 2>/dev/null | wc -l)
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | sort | uniq -c
$PY -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'nccl', torch.cuda.nccl.version())"
if [[ $NGPU -lt 1 ]]; then echo "no GPU found (nvidia-smi)"; exit 1; fi
SCENE=$WORK/scene/$PRESET
RESULTS=$OUT/results.tsv
: >"$RESULTS"

# Scene (and, for export, a trained vqff-lerf run).
if [[ " $TASKS " == *" export "* && -z ${LOAD_CONFIG:-} ]]; then
    echo "training vqff-lerf for $ITERS iterations (log: $OUT/train.log)"
    $PY benchmarks/lerf_benchmark.py --preset "$PRESET" --device cuda --iterations "$ITERS" --scene-dir "$WORK/scene" \
        --work-dir "$WORK/runs" --output "$OUT/lerf_train.json" >"$OUT/train.log" 2>&1 || { tail -20 "$OUT/train.log"; exit 1; }
    LOAD_CONFIG=$(find "$WORK/runs" -name config.yml | sort | tail -1)
else
    $PY -c "
import sys; from pathlib import Path; sys.path.insert(0, 'benchmarks')
from lerf_benchmark import PRESETS, write_scene
write_scene(Path('$SCENE'), PRESETS['$PRESET']['scene'])"
fi
echo "scene: $SCENE  run: ${LOAD_CONFIG:-none}  batch size: $BATCH"
$PY -c "
import numpy as np; e = np.load('$SCENE/embeddings.npy')
np.save('$WORK/q.npy', e[2]); np.save('$WORK/neg.npy', np.delete(e, 2, axis=0))"

task_args() {  # task, output path
    case $1 in
        quantize) echo "quantize --images-dir $SCENE/images --features-dir $SCENE/features --output $2 --batch-size $BATCH" ;;
        export) echo "export --load-config $LOAD_CONFIG --output $2 --downscale $DOWNSCALE --batch-size $BATCH $EXPORT_ARGS" ;;
        query) echo "query --vqff $WORK/quantize_1.vqff --embedding $WORK/q.npy --negatives $WORK/neg.npy --device $QUERY_DEVICE --output-dir $2" ;;
    esac
}

same_query() {  # dir_a dir_b: summaries (timings aside) and mask PNGs equal
    $PY - "$1" "$2" <<'EOF'
import json, sys
from pathlib import Path
import numpy as np
from PIL import Image
a, b = (json.loads((Path(d) / "summary.json").read_text())["frames"] for d in sys.argv[1:3])
same = [f["name"] for f in a] == [f["name"] for f in b]
same &= [(f["scale_index"], f["mask_area"]) for f in a] == [(f["scale_index"], f["mask_area"]) for f in b]
same &= np.allclose([f["max_relevancy"] for f in a], [f["max_relevancy"] for f in b], atol=1e-6)
for f in a:
    pa, pb = (np.asarray(Image.open(Path(d) / f"{f['name']}.png")) for d in sys.argv[1:3])
    same &= bool((pa == pb).all())
print("yes" if same else "NO")
EOF
}

for task in $TASKS; do
    if [[ $task == query && ! -f $WORK/quantize_1.vqff ]]; then
        echo "query needs the 1-GPU quantize file: run with TASKS including quantize first"; continue
    fi
    for n in $GPUS; do
        if [[ $n -gt $NGPU ]]; then echo "skip $task on $n GPUs (the machine has $NGPU)"; continue; fi
        out=$WORK/${task}_$n.vqff
        [[ $task == query ]] && out=$WORK/query_$n
        rm -rf "$out" "$out.parts"
        log=$OUT/${task}_${n}gpu.log
        t0=$(date +%s.%N)
        # shellcheck disable=SC2046
        $TORCHRUN --standalone --nproc_per_node "$n" "$NS_VQFF" $(task_args "$task" "$out") >"$log" 2>&1
        rc=$?
        t1=$(date +%s.%N)
        if [[ $rc -ne 0 ]]; then echo "$task on $n GPUs failed (rc $rc), see $log"; tail -15 "$log"; continue; fi
        case $task in
            quantize) work=$(grep -oE 'frames, [0-9.]+ s' "$log" | tail -1 | grep -oE '[0-9.]+ s' | cut -d' ' -f1) ;;
            export) work=$(grep -oE 'frames in [0-9.]+ s' "$log" | tail -1 | grep -oE '[0-9.]+ s' | cut -d' ' -f1) ;;
            query) work=$($PY -c "import json; t = json.load(open('$out/summary.json'))['timings_s']; print(f\"{1e3 * (t['score_codebook'] + t['gather_tables']):.2f}ms\")") ;;
        esac
        if [[ $n -eq 1 ]]; then same=reference
        elif [[ $task == query ]]; then same=$(same_query "$WORK/query_1" "$out")
        elif cmp -s "$out" "$WORK/${task}_1.vqff"; then same=yes
        else same=NO; fi
        wall=$($PY -c "print(f'{$t1 - $t0:.1f}')")
        echo "$task on $n GPUs: wall $wall s, work ${work:-?}, same as 1 GPU: $same"
        printf '%s\t%s\t%s\t%s\t%s\n' "$task" "$n" "$wall" "${work:-nan}" "$same" >>"$RESULTS"
    done
done

$PY - "$RESULTS" "$BATCH" <<'EOF'
import sys
rows = [line.rstrip("\n").split("\t") for line in open(sys.argv[1]) if line.strip()]
print(f"\n### torchrun scaling (batch size {sys.argv[2]}; speed-up on work s vs 1 GPU)\n")
print("| task | GPUs | wall s | work s | speed-up | efficiency | same as 1 GPU |")
print("| --- | --- | --- | --- | --- | --- | --- |")
base = {}
for task, n, wall, work, same in rows:
    n = int(n)
    if work.endswith("ms"):  # query: milliseconds of scoring + gathers, no scaling expected
        print(f"| {task} | {n} | {wall} | {work} | - | - | {same} |")
        continue
    work = float(work)
    base.setdefault(task, work if n == 1 else None)
    ref = base[task]
    speed = f"{ref / work:.2f}x" if ref else "-"
    eff = f"{ref / work / n:.0%}" if ref else "-"
    print(f"| {task} | {n} | {wall} | {work:.1f} | {speed} | {eff} | {same} |")
EOF
echo "logs and results.tsv in $OUT"
