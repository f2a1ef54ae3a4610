#!/usr/bin/env bash
# The GPU benchmarks, by part, on any CUDA machine with the project installed:
#
#   bash bench/gpu.sh train native eval          # JSON results under $OUT (default bench_out/)
#
# Parts:
#   train       bench/train_step.py, paper preset, bf16, batch 128: Phase I with XLA attention (kernel profile,
#               optimised HLO, kernels named by bench/hlo_fusions.py), then Phase II
#   cudnn       the Phase I row with cuDNN's fused attention (tokens padded once to a multiple of 8), exact GELU
#   pallas      the Phase I row with the Pallas (Triton) flash-attention kernel
#   lean        the Phase I row with XLA attention whose score tensors stay bf16 (vit.lean_attention)
#   ptanh       the Phase I row with Pallas attention and the tanh GELU
#   ctanh       the Phase I row with cuDNN attention and the tanh GELU
#   tanh        the Phase I row with XLA attention and the tanh GELU
#   notriton    the Phase I row with XLA's Triton GEMM fusions off (cuBLAS for every GEMM)
#   multi       data-parallel Phase I and II on 1, 2 and all GPUs (MULTI_DEVICES), 32 samples a GPU, scaling
#               efficiency, then 50 updates at global batch 64 on each device count against the 1-GPU loss curve
#   native      bench/metaworld_step.py: metaworld's env.step vs NativeEnv on 1 and all cores (3 tasks)
#   native45    the same over all 45 ML45 tasks, batch 64
#   mjx         MJX (JAX route) pick-place at 1k / 8k / 32k envs, solver 50/50 and 10/10, the 1k rows profiled
#   mjxgraph    the mjx part's 10/10 rows with XLA command buffers (CUDA graphs) around while loops and conditionals
#   mjx3        MJX on 3 tasks at 1k / 8k / 64k envs, solver as shipped
#   mix         MJX over all of ML45 at once (64k envs split over the 45 tasks)
#   parity      bench/metaworld_mjx_parity.py: MJX vs native vs metaworld expert success, MT50 x 10
#   warp        MJX's Warp route: WarpEnv steps/s on 3 tasks at 1k / 8k / 64k, then physics + ray-cast frames
#   warpmix     WarpEnv over all of ML45 at once (64k envs split over the 45 tasks)
#   warpparity  WarpEnv vs native vs metaworld expert success, MT50 x 10 (native from docs/data)
#   collectwarp the collect part with --backend warp, 3 tasks x 512 episodes in waves of 256
#   evalwarp    the eval part with --backend warp (MuJoCo Warp physics and ray-cast frames), no reference loop
#   render      bench/metaworld_render.py over 1 / 8 / 16 processes, tiled and per-frame, then 8 threads in 1 / 2
#   collect     bench/metaworld_collect.py: envs.metaworld.collect, 3 tasks x 64 episodes, images then state
#   collectmany the image rows of collect with the 3 tasks side by side (--tasks-at-once 3, 12 render processes)
#   eval        bench/eval_wall.py: an untrained paper-size image model, eval.metaworld over ML45 x 10 seeds
#               in EVAL_LANES lanes (default 2), against a sequential loop over metaworld's envs
#
# Python: $PY (default python3) with the project's dependencies; the Warp parts use $WARP_PY (default
# .venv-warp/bin/python, which `make test-warp` builds from requirements-warp.txt). Rendering parts use
# MuJoCo's EGL renderer (MUJOCO_GL=egl): the machine needs the EGL loader of its NVIDIA driver. Do not
# export the CPU-only XLA_FLAGS=--xla_cpu_use_fusion_emitters=false here: a CUDA jaxlib aborts on it.
# Parts run one after another: two JAX processes on one card each preallocate 75% of its memory, and
# the second runs out. A failing part is reported and the next one runs; the exit code is 1 if any failed.
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-bench_out}
PY=${PY:-python3}
WARP_PY=${WARP_PY:-.venv-warp/bin/python}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
TASKS3="reach-v3 pick-place-v3 door-open-v3"
FAILED=()

# run CMD...: prints and runs CMD; a non-zero exit marks the current part as failed
run() {
  echo "+ $*"
  "$@" || { echo "exit $?: $*"; FAILED+=("$part"); }
}
# state-only parts need no renderer; the Warp parts leave part of the card to MuJoCo Warp's own buffers
state() { run env MUJOCO_GL=disable "$@"; }
egl() { run env MUJOCO_GL=egl "$@"; }
warp() { run env MUJOCO_GL=egl XLA_PYTHON_CLIENT_MEM_FRACTION=0.6 $WARP_PY "$@"; }
phase1() {  # phase1 NAME [bench/train_step.py options]: the paper Phase I row at batch 128
  local name=$1; shift
  state "$PY" bench/train_step.py --preset paper --bf16 --phase 1 --batch 128 --steps 10 "$@" \
    --out "$OUT/train_$name.json"
}

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
for part in "$@"; do
  echo "=== $part $(date -u +%FT%TZ)"
  case $part in
    train)
      phase1 xla --attention xla --profile "$OUT/prof_xla"
      run "$PY" bench/hlo_fusions.py "$OUT/train_xla.json" "$OUT/prof_xla/paper_p1_b128_xla.hlo.txt.gz" --top 30
      state "$PY" bench/train_step.py --preset paper --bf16 --phase 2 --batch 128 --steps 10 --attention xla \
        --out "$OUT/train_xla_p2.json" ;;
    cudnn) phase1 cudnn --attention cudnn --profile "$OUT/prof_cudnn" ;;
    pallas) phase1 pallas --attention pallas --profile "$OUT/prof_pallas" ;;
    lean) phase1 lean --attention lean --profile "$OUT/prof_lean" ;;
    ptanh) phase1 pallas_tanh --attention pallas --gelu tanh ;;
    ctanh) phase1 cudnn_tanh --attention cudnn --gelu tanh --profile "$OUT/prof_ctanh" ;;
    tanh) phase1 tanh --attention xla --gelu tanh ;;
    notriton)
      XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_triton_gemm=false" phase1 notriton --attention xla ;;
    multi)
      counts=${MULTI_DEVICES:-$(printf '%s\n' 1 2 "$(nvidia-smi -L | wc -l)" | sort -nu | tr '\n' ' ')}
      for phase in 1 2; do
        state "$PY" bench/train_step.py --preset paper --bf16 --phase $phase --batch 32 --steps 10 --devices $counts \
          --loss-steps 50 --loss-batch 64 --out "$OUT/train_multi_p$phase.json"
      done ;;
    native)
      state "$PY" bench/metaworld_step.py --tasks $TASKS3 --skip mjx --native-batch 256 --steps 40 \
        --metaworld-steps 300 --out "$OUT/metaworld_step_native.json" ;;
    native45)
      state "$PY" bench/metaworld_step.py --tasks ML45 --skip mjx --native-batch 64 --steps 20 \
        --metaworld-steps 300 --out "$OUT/metaworld_step_native_ml45.json" ;;
    mjx)
      state "$PY" bench/metaworld_step.py --tasks pick-place-v3 --skip metaworld native --batch 1024 8192 32768 \
        --caps 50/50 10/10 --compile-threads 8 --steps 10 --profile "$OUT/prof_mjx" --out "$OUT/mjx_step.json" ;;
    mjxgraph)  # CUDA graphs also around the solver's loops and conditionals: the MJX step is ~26k small kernels
      graphs=FUSION,CUBLAS,CUBLASLT,CUDNN,CUSTOM_CALL,WHILE,CONDITIONAL
      XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=$graphs" \
        state "$PY" bench/metaworld_step.py --tasks pick-place-v3 --skip metaworld native --batch 1024 8192 32768 \
        --caps 10/10 --compile-threads 4 --steps 10 --profile "$OUT/prof_mjx_graph" --out "$OUT/mjx_step_graph.json" ;;
    mjx3)
      state "$PY" bench/metaworld_step.py --tasks $TASKS3 --skip metaworld native --batch 1024 8192 65536 \
        --compile-threads 9 --steps 10 --out "$OUT/mjx_step3.json" ;;
    mix)
      state "$PY" bench/metaworld_step.py --tasks ML45 --skip metaworld native --batch --mix 65536 \
        --compile-threads 16 --steps 10 --out "$OUT/mjx_mix.json" ;;
    parity)
      state "$PY" bench/metaworld_mjx_parity.py --tasks MT50 --seeds 10 --compile-threads 16 \
        --out "$OUT/mjx_parity.json" ;;
    warp)
      warp bench/metaworld_step.py --impl warp --tasks $TASKS3 --skip metaworld native --batch 1024 8192 65536 \
        --compile-threads 1 --steps 20 --out "$OUT/warp_step.json"
      warp bench/metaworld_warp_render.py --tasks pick-place-v3 --batch 256 1024 4096 --steps 20 \
        --png-dir "$OUT/png" --out "$OUT/warp_render.json" ;;
    warpmix)
      warp bench/metaworld_step.py --impl warp --tasks ML45 --skip metaworld native --batch --mix 65536 \
        --compile-threads 8 --steps 10 --out "$OUT/warp_mix.json" ;;
    warpparity)
      warp bench/metaworld_mjx_parity.py --impl warp --tasks MT50 --seeds 10 --compile-threads 8 \
        --native-ref docs/data/native_ref_mt50_mujoco317.npz --out "$OUT/warp_parity.json" ;;
    collectwarp)
      warp bench/metaworld_collect.py --tasks $TASKS3 --episodes 512 --batch 256 --backend warp \
        --out "$OUT/collect_warp.json" ;;
    evalwarp)
      warp bench/eval_wall.py --tasks ML45 --seeds 10 --backend warp --reference-tasks 0 \
        --out "$OUT/eval_ml45_warp.json" ;;
    render)
      egl "$PY" bench/metaworld_render.py --procs 1 8 16 --threads 1 --batch 16 --steps 60 --tiled on off \
        --farm-procs 8 16 --farm-batch 256 --out "$OUT/render.json"
      egl "$PY" bench/metaworld_render.py --procs 1 2 --threads 8 --batch 64 --steps 50 --tiled on \
        --out "$OUT/render_threads.json" ;;
    collect)
      egl "$PY" bench/metaworld_collect.py --tasks $TASKS3 --episodes 64 --batch 64 --render-procs 8 \
        --out "$OUT/collect.json" ;;
    collectmany)
      egl "$PY" bench/metaworld_collect.py --tasks $TASKS3 --episodes 64 --batch 64 --render-procs 12 \
        --tasks-at-once 3 --obs image --out "$OUT/collect_at_once.json" ;;
    eval)
      lanes=${EVAL_LANES:-2}
      egl "$PY" bench/eval_wall.py --tasks ML45 --seeds 10 --render-procs 12 --lanes "$lanes" \
        --out "$OUT/eval_ml45_lanes$lanes.json" ;;
    *) echo "unknown part $part"; FAILED+=("$part") ;;
  esac
done
if [ ${#FAILED[@]} -gt 0 ]; then
  echo "=== failed: ${FAILED[*]}"
  exit 1
fi
echo "=== done $(date -u +%FT%TZ)"
