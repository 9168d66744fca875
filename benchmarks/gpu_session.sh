#!/usr/bin/env bash
# All GPU figures of docs/benchmarks.md in stages that fit the device tool's 10-minute calls, run back to back on
# one warm machine (after `source .devtools/setup.sh`, which reinstalls gsplat: each call rebuilds its kernels, ~3 min,
# so the stages that rasterize build them first, untimed):
#
#   bash benchmarks/gpu_session.sh lerf        # vqff-lerf: train (time-boxed), held-out cosine, 30-scale render,
#                                              # then the export benchmark
#   bash benchmarks/gpu_session.sh lerf-export # the same export timing on a short run (24 frames)
#   bash benchmarks/gpu_session.sh lerf-profile # issue 19: short training, the export render profiled (reference vs
#                                              # fused path, quality guard), then the export both ways
#   bash benchmarks/gpu_session.sh langsplat   # vqff-langsplat: train, export benchmark; then semantic lifting
#   bash benchmarks/gpu_session.sh lifting     # semantic lifting alone (splatfacto, naive vs semantic figures)
#   bash benchmarks/gpu_session.sh eval        # ns-vqff eval tables
#   bash benchmarks/gpu_session.sh tests       # the gpu-marked tests
#   bash benchmarks/gpu_session.sh lossless    # issue 18: export time --preset lossless vs paper (short vqff-lerf run),
#                                              # then the ablation at LERF's size (paper, lossless, 1/2-resolution rows)
#   bash benchmarks/gpu_session.sh grounding   # issue 16 item 4: vqff-lerf (default preset, DINO on) through the
#                                              # world-CLIP pyramid at LERF's sizes, exported at 30 scales, queried
#   bash benchmarks/gpu_session.sh finish      # right after lerf: lifting, gpu tests, vqff-langsplat export again
#   bash benchmarks/gpu_session.sh speed       # issue 25: training it/s with torch vs Triton hash grids (same
#                                              # iterations), the render profile + quality guard, the export with
#                                              # the baseline (reference:torch) and the new default (fused:triton),
#                                              # the lossless preset's export time, the kernel tests
#   bash benchmarks/gpu_session.sh speed-head  # issue 25 (~9 min): the gpu kernel tests, the CLIP head's kernel bench,
#                                              # a time-boxed run, exports (lossless, paper) and the render profile +
#                                              # guard with both kernel arrangements. SESSION_S (deadline, 540),
#                                              # SKIP_HEAD_BENCH=1, HEAD_EXPORT_PATHS, HEAD_PROFILE_PATHS; with
#                                              # VQFF_COMPOSITE_WEIGHT_LOADS=descriptors the renders load the weight
#                                              # tiles through TMA descriptors
#   bash benchmarks/gpu_session.sh speed-split # issue 25 (~6 min): the split's gpu tests, benchmarks/split_bench.py
#                                              # (torch vs the segment kernels), a time-boxed run, its exports
#                                              # (lossless, paper) with the defaults. SESSION_S (420), SPLIT_EXPORT_PATHS
#   bash benchmarks/gpu_session.sh speed-norms # issue 25 (~8 min): the CLIP head kernel at 2 programs an SM and with
#                                              # the triangular factor's norms: gpu tests, head bench, render + guard
#                                              # and lossless exports with the defaults and the bench's fastest
#                                              # (SESSION_S, 540)
#   bash benchmarks/gpu_session.sh speed-export # issue 25 (~6 min): GPU clocks logged, a time-boxed run, its render
#                                              # one view vs 40 back to back, the lossless export with 16 / 4 / 1
#                                              # superpixel threads, EXPANDABLE_PRESETS with expandable
#                                              # segments (SESSION_S, 520; SEQUENCE_VIEWS, PROFILE_STACKS,
#                                              # WORKER_PRESETS, EXPORT_WORKERS, EXPORT_OVERLAP,
#                                              # SKIP_RENDER_PROFILE, SKIP_EXPANDABLE)
#
# Each step has its own timeout so that a stage ends (and its results come back) inside the call's limit. Results
# go to $OUT as a few files (the tool returns at most 8): JSON reports, logs and one tar of the figures.
set -uo pipefail
export PYTHONUNBUFFERED=1
OUT=${OUT:-bench_out}
mkdir -p "$OUT"
stage=${1:?usage: gpu_session.sh speed-norms|speed-export|speed-split|speed-head|lerf|lerf-export|lerf-profile|langsplat|lifting|eval|tests|lossless|grounding|finish|speed}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/machine.txt"
lscpu | grep -m1 'Model name' | tee -a "$OUT/machine.txt"
python3 -c "import torch; print('torch', torch.__version__)" | tee -a "$OUT/machine.txt"
# Seed point clouds are read by vqff_ns's own PLY reader (vqff_ns/data/ply.py): no open3d needed here.

# Steps that several stages run; the arguments are the steps' timeouts in seconds.
langsplat_train_export() {
    timeout "$1" python3 benchmarks/langsplat_benchmark.py --preset gpu --device cuda --quiet --latent-dims 8 \
        --skip-parity --iterations "${LANGSPLAT_ITERS:-3000}" --workdir /tmp/langsplat \
        --output "$OUT/langsplat_train.json" 2>"$OUT/langsplat_train.log" | tail -12
    local cfg
    cfg=$(find /tmp/langsplat -name config.yml | sort | tail -1)
    [ -n "$cfg" ] && timeout "$2" python3 benchmarks/export_benchmark.py --load-config "$cfg" --downscale 1 \
        --work-dir /tmp/export_langsplat --output "$OUT/export_langsplat_gpu.json" --quiet 2>"$OUT/export_langsplat.log"
    tail -5 "$OUT/export_langsplat.log"
}
# The speed-* stages take each step's timeout off one deadline so that the results come back inside the call:
# start_deadline SECONDS, then `timeout "$(left MAX)"` (MAX or what is left, at least 5).
start_deadline() { deadline=$((SECONDS + $1)); }
left() { local t=$((deadline - SECONDS)); [ "$t" -gt "$1" ] && echo "$1" || echo $((t > 5 ? t : 5)); }
# A time-boxed gpu-preset vqff-lerf run with the Triton grids (SPEED_ITERS, LERF_BUDGET_S); sets cfg to its config.
# The scene is written first, with its own timeout (58 s on one slow host: inside the run's it cost a call).
timeboxed_lerf_run() {
    timeout "$(left 120)" python3 benchmarks/lerf_benchmark.py --preset gpu --scene-dir /tmp/lerf_scene --scene-only \
        2>"$OUT/lerf_scene.log" | tail -1
    timeout "$(left 130)" python3 benchmarks/lerf_benchmark.py --preset gpu --device cuda --skip-naive \
        --iterations "${SPEED_ITERS:-400}" --time-budget-s "${LERF_BUDGET_S:-40}" --kernel-backend triton \
        --scene-dir /tmp/lerf_scene --work-dir /tmp/lerf_runs --output "$OUT/lerf_train.json" \
        2>"$OUT/lerf_train.log" | grep -E "iterations/s|held-out cosine"
    cfg=$(find /tmp/lerf_runs/gpu -name config.yml | sort | tail -1)
}
run_lifting() {
    timeout "$1" python3 benchmarks/lifting_benchmark.py --preset gpu --device cuda --quiet \
        --output-dir /tmp/lifting 2>"$OUT/lifting.log" | tail -20
    cp /tmp/lifting/lifting.json "$OUT/" 2>/dev/null
    (cd /tmp/lifting && tar cf "$OUT/lifting_figures.tar" ./*.png)
}

case $stage in
speed)
    # Issue 25, one call (~8 min on an H100): the gpu preset (60 views 240x320, 30 CLIP scales + DINO) trained
    # SPEED_ITERS iterations with each kernel backend (the same seed and scene), held-out cosine of both; the Triton
    # run's render profiled and guarded; its export with the baseline and the new path; the lossless preset.
    [ -n "${SKIP_KERNEL_TESTS:-}" ] || { timeout 120 python3 -m pytest -q -p no:cacheprovider tests/test_kernels.py \
        tests/test_lerf_render_fast.py tests/test_local.py tests/test_kmeans.py -m gpu \
        >"$OUT/kernel_tests.log" 2>&1; tail -3 "$OUT/kernel_tests.log"; }
    # The composite kernel's launch configurations timed on this GPU; the fastest is used for the rest of the stage.
    if [ -z "${SKIP_COMPOSITE_BENCH:-}" ]; then
        timeout "${COMPOSITE_BENCH_TIMEOUT_S:-150}" python3 benchmarks/composite_kernel_bench.py \
            --output "$OUT/composite_kernel_bench.json" 2>"$OUT/composite_bench.log" >"$OUT/composite_bench_stdout.log"
        grep -h '"route"' "$OUT/composite_bench_stdout.log" | cut -c1-200
        best=$(grep '^BEST=' "$OUT/composite_bench_stdout.log" | cut -d= -f2)
        best_head=$(grep '^BEST_HEAD=' "$OUT/composite_bench_stdout.log" | cut -d= -f2)
        [ -n "$best" ] && export VQFF_COMPOSITE_BLOCKS="$best" && echo "VQFF_COMPOSITE_BLOCKS=$best"
        [ -n "$best_head" ] && export VQFF_COMPOSITE_HEAD_BLOCKS="$best_head" && echo "VQFF_COMPOSITE_HEAD_BLOCKS=$best_head"
    fi
    for backend in ${SPEED_BACKENDS:-torch triton}; do
        timeout "${TRAIN_TIMEOUT_S:-170}" python3 benchmarks/lerf_benchmark.py --preset gpu --device cuda --skip-naive \
            --iterations "${SPEED_ITERS:-500}" --time-budget-s "${LERF_BUDGET_S:-80}" --kernel-backend $backend \
            --scene-dir /tmp/lerf_scene --work-dir /tmp/lerf_runs_$backend --output "$OUT/lerf_train_$backend.json" \
            --profile-steps "${TRAIN_PROFILE_STEPS:-0}" --profile-table "$OUT/train_profile_$backend.txt" \
            --sync-steps "${TRAIN_SYNC_STEPS:-0}" \
            2>"$OUT/lerf_train_$backend.log" | grep -E "iterations/s|held-out cosine" ; echo "  ($backend)"
    done
    cfg=$(find /tmp/lerf_runs_triton/gpu -name config.yml | sort | tail -1)
    [ -n "$cfg" ] || cfg=$(find /tmp/lerf_runs_torch/gpu -name config.yml | sort | tail -1)
    [ -n "${SKIP_PROFILE:-}" ] || timeout "${PROFILE_TIMEOUT_S:-130}" python3 benchmarks/lerf_render_profile.py --load-config "$cfg" \
        --output "$OUT/lerf_render_profile.json" --profile-table "$OUT/lerf_render_profile.txt" \
        ${PROFILE_ARGS:-} 2>"$OUT/lerf_profile.log" | tail -22
    [ -n "${SKIP_QUANT_PROFILE:-}" ] || timeout "${QUANT_PROFILE_TIMEOUT_S:-120}" python3 \
        benchmarks/quantize_stage_profile.py --load-config "$cfg" --output "$OUT/quantize_stage_profile.json" \
        2>"$OUT/quantize_profile.log" | cut -c1-400
    [ -n "${SKIP_EXPORTS:-}" ] && { (cd "$OUT" && tar cf logs.tar ./*.log && rm -f ./*.log); exit 0; }
    timeout "${EXPORT_TIMEOUT_S:-150}" python3 benchmarks/export_benchmark.py --load-config "$cfg" --downscale 1 \
        --render-frames 4 --feature-render-paths ${EXPORT_PATHS:-reference:torch fused:triton} --presets paper \
        --work-dir /tmp/export_lerf --output "$OUT/export_lerf_gpu.json" --quiet 2>"$OUT/export_lerf.log" | tail -6
    timeout "${PRESETS_TIMEOUT_S:-70}" python3 benchmarks/export_benchmark.py --load-config "$cfg" --downscale 1 \
        --render-frames 1 --repeats 1 --feature-render-paths ${LOSSLESS_PATHS:-fused:triton} --presets lossless \
        --work-dir /tmp/export_lossless --output "$OUT/export_lossless_gpu.json" --quiet 2>"$OUT/export_lossless.log" \
        | tail -4
    (cd "$OUT" && tar cf logs.tar ./*.log ./*.txt && rm -f ./*.log ./*.txt)
    ;;
speed-head)
    # Issue 25, session 14 (~9 min): the composite-head kernel's column blocks timed against the layered route, a
    # time-boxed gpu-preset run, its exports (lossless and paper presets) with the head's hidden layers in the
    # kernel ('all') and with cuBLAS ('last'), then the render profile and quality guard of both.
    start_deadline "${SESSION_S:-540}"
    if [ -z "${SKIP_HEAD_BENCH:-}" ]; then  # set it to go straight to the run, the exports and the guard
        timeout "$(left 60)" python3 -m pytest -q -p no:cacheprovider tests/test_kernels.py -m gpu -k composite \
            >"$OUT/kernel_tests.log" 2>&1; tail -1 "$OUT/kernel_tests.log"
        timeout "$(left 110)" python3 benchmarks/composite_kernel_bench.py --head-only \
            --output "$OUT/composite_kernel_bench.json" 2>"$OUT/composite_bench.log" | cut -c1-220
    fi
    timeboxed_lerf_run
    [ -n "$cfg" ] && timeout "$(left 230)" python3 benchmarks/export_benchmark.py --load-config "$cfg" --downscale 1 \
        --render-frames 1 --repeats 1 --feature-render-paths ${HEAD_EXPORT_PATHS:-fused:triton:0:all fused:triton} \
        --presets lossless paper --work-dir /tmp/export_head --output "$OUT/export_head.json" --quiet \
        2>"$OUT/export_head.log" | tail -8
    [ -n "$cfg" ] && timeout "$(left 200)" python3 benchmarks/lerf_render_profile.py --load-config "$cfg" \
        --paths ${HEAD_PROFILE_PATHS:-fused fused_all_layers} --skip profile --views 4 --output "$OUT/lerf_render_profile.json" \
        2>"$OUT/lerf_profile.log" | tail -14
    (cd "$OUT" && tar cf logs.tar ./*.log && rm -f ./*.log)
    ;;
speed-norms)
    # Issue 25, session 18 (~8 min): the composite gpu tests (the triangular factor's norms compiled against the
    # float64 definition), the head bench (128 rows on 8 warps vs 64 rows on 4 warps - two programs an SM -, the Gram
    # matrix's norms vs the last layer's triangular factor), a time-boxed run, then its render (timing, 20 views back
    # to back, guard) and the lossless export twice (the first of a process is its warm-up) with the defaults and
    # with the bench's fastest pointer-load configuration (VQFF_COMPOSITE_PART / _HEAD_BLOCKS / _NORMS).
    # CANDIDATE (e.g. VQFF_COMPOSITE_WEIGHT_LOADS=descriptors) replaces the bench's fastest; SKIP_KERNEL_TESTS=1.
    start_deadline "${SESSION_S:-540}"
    [ -n "${SKIP_KERNEL_TESTS:-}" ] || timeout "$(left 60)" python3 -m pytest -q -p no:cacheprovider \
        tests/test_kernels.py -m gpu -k composite >"$OUT/kernel_tests.log" 2>&1; tail -1 "$OUT/kernel_tests.log"
    timeout "$(left 110)" python3 benchmarks/composite_kernel_bench.py --head-only \
        --output "$OUT/composite_kernel_bench.json" 2>"$OUT/composite_bench.log" | cut -c1-220
    best=$(python3 -c "
import json
runs = [r for r in json.load(open('$OUT/composite_kernel_bench.json'))['head']['runs']
        if r.get('route') == 'composite_head' and 'ms' in r and not r['weight_descriptors']]
r = min(runs, key=lambda r: r['ms'])
print(r['part'], ','.join(map(str, r['config'])), 'factor' if r.get('factored') else 'gram')
" 2>/dev/null)
    echo "fastest head run: ${best:-none}"
    timeboxed_lerf_run
    for variant in default candidate; do
        if [ "$variant" = candidate ] && [ -n "${CANDIDATE:-}" ]; then
            export "${CANDIDATE?}"
        elif [ "$variant" = candidate ]; then
            [ -n "$best" ] || break
            read -r part config norms <<<"$best"
            export VQFF_COMPOSITE_PART=$part VQFF_COMPOSITE_HEAD_BLOCKS="$config;128,8,1;64,4,1" VQFF_COMPOSITE_NORMS=$norms
        fi
        [ -n "$cfg" ] && timeout "$(left 70)" python3 benchmarks/lerf_render_profile.py \
            --load-config "$cfg" --paths fused_all_layers --skip stages profile --views 4 --sequence 20 \
            --output "$OUT/lerf_render_$variant.json" 2>"$OUT/lerf_render_$variant.log" | tail -4
        [ -n "$cfg" ] && timeout "$(left 90)" python3 benchmarks/export_benchmark.py \
            --load-config "$cfg" --downscale 1 --render-frames 1 --repeats 1 --presets lossless lossless \
            --work-dir /tmp/export_$variant --output "$OUT/export_$variant.json" --quiet 2>"$OUT/export_$variant.log" | head -6
    done
    unset VQFF_COMPOSITE_PART VQFF_COMPOSITE_HEAD_BLOCKS VQFF_COMPOSITE_NORMS VQFF_COMPOSITE_WEIGHT_LOADS
    (cd "$OUT" && tar cf logs.tar ./*.log && rm -f ./*.log)
    ;;
speed-split)
    # Issue 25, session 16 (~6 min): the split's kernels (kernels/segments.py) - the gpu tests of the split and the
    # kernels, the split bench (torch code vs the kernels on one gpu-preset-sized frame, side by side), then a
    # time-boxed gpu-preset run and its exports with the defaults (lossless and paper presets).
    start_deadline "${SESSION_S:-420}"
    timeout "$(left 90)" python3 -m pytest -q -p no:cacheprovider tests/test_split.py tests/test_kernels.py -m gpu \
        >"$OUT/kernel_tests.log" 2>&1; tail -1 "$OUT/kernel_tests.log"
    timeout "$(left 90)" python3 benchmarks/split_bench.py --output "$OUT/split_bench.json" 2>"$OUT/split_bench.log"
    timeboxed_lerf_run
    [ -n "$cfg" ] && timeout "$(left 200)" python3 benchmarks/export_benchmark.py --load-config "$cfg" --downscale 1 \
        --render-frames 1 --repeats 1 --feature-render-paths ${SPLIT_EXPORT_PATHS:-fused:triton} \
        --presets lossless paper --work-dir /tmp/export_split --output "$OUT/export_split.json" --quiet \
        2>"$OUT/export_split.log" | tail -6
    (cd "$OUT" && tar cf logs.tar ./*.log && rm -f ./*.log)
    ;;
speed-export)
    # Issue 25, sessions 16-17 (~6 min): where the export's render loses time against the render alone (0.177-0.190
    # s/frame in the lossless export, 0.158 s/view profiled with RGB): the GPU's clocks, power and throttle reasons
    # logged all along (gpu_clocks.csv); a time-boxed run; its render timed best-of-3 on one view and over 40
    # distinct views back to back (the CLIP maps written in place, and copied as before session 17); the lossless
    # export (its superpixels on the dataset images, all of a batch
    # submitted at once) with the default, 4 and 1 superpixel threads (1: inline, nothing beside the render; the
    # caching allocator's counters in each JSON); then EXPANDABLE_PRESETS with expandable segments.
    start_deadline "${SESSION_S:-520}"
    nvidia-smi --query-gpu=timestamp,clocks.sm,clocks.mem,power.draw,temperature.gpu,utilization.gpu,clocks_event_reasons.active \
        --format=csv -lms 250 >"$OUT/gpu_clocks.csv" 2>/dev/null &
    smi=$!
    trap 'kill "$smi" 2>/dev/null' EXIT
    timeboxed_lerf_run
    [ -n "$cfg" ] && [ -z "${SKIP_RENDER_PROFILE:-}" ] && timeout "$(left 120)" python3 benchmarks/lerf_render_profile.py --load-config "$cfg" \
        --output "$OUT/lerf_render_sequence.json" --paths fused_all_layers --skip stages --views 4 \
        --profile-table "$OUT/lerf_render_profile.txt" --top 40 --profile-stacks "${PROFILE_STACKS:-0}" \
        --sequence "${SEQUENCE_VIEWS:-40}" --sequence-chunks 38400 76800 2>"$OUT/lerf_render_sequence.log" | tail -4
    [ -n "$cfg" ] && timeout "$(left 240)" python3 benchmarks/export_benchmark.py --load-config "$cfg" --downscale 1 \
        --render-frames 1 --repeats 1 --presets ${WORKER_PRESETS:-lossless} --superpixel-workers ${EXPORT_WORKERS:-0 4 1} \
        --overlap-superpixels ${EXPORT_OVERLAP:-on} \
        --work-dir /tmp/export_workers --output "$OUT/export_workers.json" --quiet 2>"$OUT/export_workers.log" | head -12
    [ -n "$cfg" ] && [ -z "${SKIP_EXPANDABLE:-}" ] && PYTORCH_CUDA_ALLOC_CONF=expandable_segments:True timeout "$(left 120)" python3 \
        benchmarks/export_benchmark.py --load-config "$cfg" --downscale 1 --render-frames 1 --repeats 1 \
        --presets ${EXPANDABLE_PRESETS:-lossless paper} --work-dir /tmp/export_expandable \
        --output "$OUT/export_expandable.json" --quiet \
        2>"$OUT/export_expandable.log" | head -6
    kill "$smi" 2>/dev/null
    (cd "$OUT" && tar cf logs.tar ./*.log && rm -f ./*.log)
    ;;
lerf)
    # vqff-lerf needs no gsplat: its kernels build in the background meanwhile (on the CPU cores, mostly during
    # training), for the next call on the same warm machine (a setup.sh that keeps the installed gsplat).
    timeout 300 python3 benchmarks/gsplat_warmup.py >"$OUT/gsplat_warmup.log" 2>&1 &
    # Training is time-boxed so that the export fits in the same call.
    timeout 330 python3 benchmarks/lerf_benchmark.py --preset gpu --device cuda \
        --iterations "${LERF_ITERS:-4000}" --time-budget-s "${LERF_BUDGET_S:-150}" \
        --scene-dir /tmp/lerf_scene --work-dir /tmp/lerf_runs --output "$OUT/lerf_gpu.json" 2>"$OUT/lerf_train.log"
    cfg=$(find /tmp/lerf_runs/gpu -name config.yml | sort | tail -1)
    timeout 220 python3 benchmarks/export_benchmark.py --load-config "$cfg" --downscale 1 --render-frames 12 \
        --work-dir /tmp/export_lerf --output "$OUT/export_lerf_gpu.json" 2>"$OUT/export_lerf.log"
    tail -5 "$OUT/export_lerf.log"
    wait
    ;;
lerf-export)
    # Short of device time: a time-boxed vqff-lerf run on 24 frames, amortized renders only, then the export.
    timeout 200 python3 benchmarks/lerf_benchmark.py --preset gpu-export --device cuda --skip-naive \
        --time-budget-s "${LERF_BUDGET_S:-25}" --scene-dir /tmp/lerf_scene --work-dir /tmp/lerf_runs \
        --output "$OUT/lerf_gpu_export_run.json" 2>"$OUT/lerf_train.log"
    cfg=$(find /tmp/lerf_runs/gpu-export -name config.yml | sort | tail -1)
    timeout 200 python3 benchmarks/export_benchmark.py --load-config "$cfg" --downscale 1 \
        --work-dir /tmp/export_lerf --output "$OUT/export_lerf_gpu.json" 2>"$OUT/export_lerf.log"
    tail -5 "$OUT/export_lerf.log"
    ;;
lerf-profile)
    # Issue 19, one call: a time-boxed vqff-lerf run (gpu preset), the profile of its 30-scale render (reference and
    # fused paths, stage timings, torch.profiler tables, tolerance sweep, quality guard vs the float32 render), then
    # the export with the reference path (the baseline) and the fused one, and their query results compared
    # (OVERLAPS="on off": each also without the fused render's superpixels overlapping the next frame's render;
    # twice the exports: raise EXPORT_TIMEOUT_S and lower the others to stay inside the call's 600 s).
    timeout "${LERF_TIMEOUT_S:-240}" python3 benchmarks/lerf_benchmark.py --preset gpu --device cuda --skip-naive \
        --time-budget-s "${LERF_BUDGET_S:-75}" --scene-dir /tmp/lerf_scene --work-dir /tmp/lerf_runs \
        --output "$OUT/lerf_gpu.json" 2>"$OUT/lerf_train.log"
    cfg=$(find /tmp/lerf_runs/gpu -name config.yml | sort | tail -1)
    timeout "${PROFILE_TIMEOUT_S:-120}" python3 benchmarks/lerf_render_profile.py --load-config "$cfg" \
        --output "$OUT/lerf_render_profile.json" --profile-table "$OUT/lerf_render_profile.txt" \
        ${PROFILE_ARGS:-} 2>"$OUT/lerf_profile.log"
    timeout "${EXPORT_TIMEOUT_S:-220}" python3 benchmarks/export_benchmark.py --load-config "$cfg" --downscale 1 \
        --render-frames 4 --feature-render-paths ${RENDER_PATHS:-reference fused} \
        --overlap-superpixels ${OVERLAPS:-on} --work-dir /tmp/export_lerf \
        --output "$OUT/export_lerf_gpu.json" --quiet 2>"$OUT/export_lerf.log"
    tail -3 "$OUT/export_lerf.log"
    # PRESETS=1: also issue 18's export time, --preset lossless vs paper, on the same run at 1/2 resolution.
    if [ -n "${PRESETS:-}" ] && [ -n "$cfg" ]; then
        timeout "${PRESETS_TIMEOUT_S:-100}" python3 benchmarks/export_benchmark.py --load-config "$cfg" --downscale 2 \
            --presets paper lossless --render-frames 1 --repeats 3 --work-dir /tmp/export_presets \
            --output "$OUT/export_presets_gpu.json" --quiet 2>"$OUT/export_presets.log" | tail -8
    fi
    (cd "$OUT" && tar cf logs.tar ./*.log && rm -f ./*.log)
    ;;
langsplat)
    # setup.sh reinstalls gsplat on every call, so its sources are newer than last call's objects and ninja rebuilds
    # them (~170 s) on the first rasterization: do that before anything is timed.
    python3 benchmarks/gsplat_warmup.py
    langsplat_train_export 300 120
    run_lifting 300
    ;;
lifting)
    python3 benchmarks/gsplat_warmup.py
    run_lifting 400
    ;;
eval)
    timeout 60 python3 -m pytest -q -p no:cacheprovider tests/test_eval.py -m "not slow" 2>&1 | tail -3
    timeout 150 python3 -m vqff_ns.eval.cli --synthetic --device cuda --output-dir /tmp/eval_cpu_size \
        --alpha-sweep 0.02 0.1 >"$OUT/eval_cpu_size.log" 2>&1
    timeout 300 python3 -m vqff_ns.eval.cli --synthetic --device cuda --output-dir /tmp/eval_large \
        --alpha-sweep 0.02 0.1 --scene.num-frames 300 --scene.num-scales 30 >"$OUT/eval_large.log" 2>&1
    for d in eval_cpu_size eval_large; do
        [ -d /tmp/$d ] && (cd /tmp/$d && tar cf "$OUT/$d.tar" --exclude='*.vqff' .)
    done
    ;;
tests)
    python3 benchmarks/gsplat_warmup.py
    timeout 400 python3 -m pytest -q -p no:cacheprovider tests -m gpu 2>&1 | tee "$OUT/gpu_tests.log" | tail -15
    ;;
lossless)
    # Issue 18 in one call: the export time of --preset lossless vs paper on a short vqff-lerf run (24 frames of
    # 240x320, features rendered at 1/2 = 120x160, 30 scales + DINO), then the ablation at LERF's size.
    # ABLATION_ONLY=1: the ablation alone (after `PRESETS=1 ... lerf-profile`, which measured the export time).
    if [ -z "${ABLATION_ONLY:-}" ]; then
        timeout 150 python3 benchmarks/lerf_benchmark.py --preset gpu-export --device cuda --skip-naive \
            --time-budget-s "${LERF_BUDGET_S:-25}" --scene-dir /tmp/lerf_scene --work-dir /tmp/lerf_runs \
            --output "$OUT/lerf_gpu_export_run.json" 2>"$OUT/lerf_train.log"
        cfg=$(find /tmp/lerf_runs/gpu-export -name config.yml | sort | tail -1)
        [ -n "$cfg" ] && timeout 150 python3 benchmarks/export_benchmark.py --load-config "$cfg" --downscale 2 \
            --presets paper lossless --render-frames 2 --repeats 3 --work-dir /tmp/export_presets \
            --output "$OUT/export_presets_gpu.json" --quiet 2>"$OUT/export_presets.log" | tail -12
    fi
    timeout "${LOSSLESS_TIMEOUT_S:-270}" python3 benchmarks/lossless_benchmark.py --preset gpu --device cuda --quiet \
        --rows ${ROWS:-0 10 7 9} --workdir /tmp/lossless --output "$OUT/lossless_gpu.json" 2>"$OUT/lossless.log" | tail -30
    (cd "$OUT" && tar cf logs.tar ./*.log && rm -f ./*.log)
    ;;
grounding)
    timeout "${GROUNDING_TIMEOUT_S:-540}" python3 benchmarks/grounding_benchmark.py --device cuda --lerf-variant default \
        --dino --rays 4096 --threads 16 --iterations "${GROUNDING_ITERS:-1500}" --frames 60 --height 240 --width 320 \
        --tile-sizes 7 --tile-min 0.05 --export-scales 30 --superpixels 1024 --work-dir /tmp/grounding \
        --output "$OUT/grounding_gpu.json" 2>"$OUT/grounding.log" | tail -20
    ;;
finish)
    # After `lerf` on the same warm machine (gsplat already built): semantic lifting, the gpu-marked tests, then the
    # vqff-langsplat export again (superpixel threads). Logs go into one tar (the tool returns at most 8 files).
    python3 benchmarks/gsplat_warmup.py
    run_lifting 300
    timeout 120 python3 -m pytest -q -p no:cacheprovider tests -m gpu 2>&1 | tee "$OUT/gpu_tests.log" | tail -8
    langsplat_train_export 150 60
    (cd "$OUT" && tar cf logs.tar ./*.log && rm -f ./*.log)
    ;;
*)
    echo "unknown stage $stage" >&2
    exit 2
    ;;
esac
ls -la "$OUT"
