#!/usr/bin/env bash
# One time-limited run of the ML45 image experiment (experiments/metaworld_image.py, scale gpu) on a GPU
# host, ending by itself within LIMIT seconds; run it again (same WORKDIR) to go on:
#
#   OUT=out LIMIT=560 bash experiments/metaworld_image_gpu.sh
#   SCALE=tiny OUT=/tmp/out WORKDIR=/tmp/mwi bash experiments/metaworld_image_gpu.sh   # the same path on a CPU
#
# In order, each step skipped once it is done in WORKDIR: the collection (resumed where a
# run ended), bench/train_step.py's synthetic-batch rate of the same preset and batch (once
# per WORKDIR), Phase I and Phase II (stopped at a logged step with a checkpoint when the
# run's time runs out, continued by the next run), the evaluation (started only when EVAL_S
# seconds are left), the report. Logs and the small results (stage markers, histories,
# evaluations, the collection summary, the synthetic rates) go to $OUT as at most 4 files.
# Needs the project's dependencies (tools/offline_install.sh), MUJOCO_GL=egl and, without the
# MiniLM weights, DM_PROMPT_FEATURES (dm_jax/prompts/precomputed.py).
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/metaworld_image_out}
WORKDIR=${WORKDIR:-/tmp/mwi}
LIMIT=${LIMIT:-560}
EVAL_S=${EVAL_S:-260}
COLLECT_S=${COLLECT_S:-330}
PY=${PY:-python3}
SCALE=${SCALE:-gpu}
ONLY="ml45_images dualmind_p1 dualmind dualmind_eval"
mkdir -p "$OUT" "$WORKDIR"
export PYTHONUNBUFFERED=1
exec > >(tee -a "$OUT/run.log") 2>&1
left() { echo $((LIMIT - SECONDS)); }
exp() { "$PY" -m experiments.metaworld_image --scale "$SCALE" --workdir "$WORKDIR" --only $ONLY --no-progress "$@"; }
echo "=== run $(date -u +%FT%TZ), workdir $WORKDIR: $(ls "$WORKDIR/stages" 2>/dev/null | tr '\n' ' ')"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader

if [ ! -f "$WORKDIR/stages/collect.ml45_images.json" ]; then
  timeout "$(( $(left) < COLLECT_S ? $(left) : COLLECT_S ))" "$PY" -m experiments.metaworld_image --scale "$SCALE" \
    --workdir "$WORKDIR" --only ml45_images --no-progress --stage collect
  echo "collect exit $? at ${SECONDS}s"
fi
if [ ! -f "$WORKDIR/train_step_synthetic.json" ] && [ "$(left)" -gt 240 ]; then
  # the scale's preset, batch and precision
  read -r preset batch bf16 < <("$PY" -c "from experiments.metaworld_image import SCALES as S; s = S['$SCALE']; \
print(s['preset'], s['batch'], '--bf16' if s['bf16'] else '')")
  env MUJOCO_GL=disable "$PY" bench/train_step.py --preset "$preset" $bf16 --phase both --batch "$batch" --steps 20 \
    --out "$WORKDIR/train_step_synthetic.json.tmp" && mv "$WORKDIR/train_step_synthetic.json.tmp" "$WORKDIR/train_step_synthetic.json"
  echo "synthetic bench exit $? at ${SECONDS}s"
fi
rc=0
if [ -f "$WORKDIR/stages/collect.ml45_images.json" ] && [ "$(left)" -gt 90 ]; then
  for stage in phase1 phase2; do
    exp --stage "$stage" --deadline "$(( $(left) - 45 ))"
    rc=$?
    echo "$stage exit $rc at ${SECONDS}s"
    [ $rc -eq 0 ] || break
  done
fi
if [ $rc -eq 0 ] && [ -f "$WORKDIR/stages/phase2.dualmind.json" ] && [ "$(left)" -gt "$EVAL_S" ]; then
  exp --stage eval && exp --stage report
  echo "eval + report exit $? at ${SECONDS}s"
fi
(cd "$WORKDIR" && tar czf - stages eval results train/*/history.jsonl data/*/collect_summary.json \
  train_step_synthetic.json 2>/dev/null) >"$OUT/results.tgz"
du -sh "$WORKDIR"/data/* 2>/dev/null
echo "=== run end at ${SECONDS}s: $(ls "$WORKDIR/stages" 2>/dev/null | tr '\n' ' ')"
