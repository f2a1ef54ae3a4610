#!/usr/bin/env bash
# One time-limited run of the ML45 image experiment (experiments/metaworld_image.py, scale gpu) on a GPU
# host, ending by itself within LIMIT seconds; run it again (same WORKDIR) to go on:
#
#   OUT=out LIMIT=560 bash experiments/metaworld_image_gpu.sh
#   SCALE=tiny OUT=/tmp/out WORKDIR=/tmp/mwi bash experiments/metaworld_image_gpu.sh   # the same path on a CPU
#   TRAININGS=il_only EVALS=il_only_eval OUT=out bash experiments/metaworld_image_gpu.sh  # one method's runs
#
# On a host without the project's packages installed, with the wheels, EGL packages and MiniLM
# features copied beside the checkout (tools/README.md), INSTALL=1 installs them first.
#
# In order, each step skipped once it is done in WORKDIR: the collection (resumed where a run
# ended); DualMind's Phase I and Phase II, then IL-only (each stopped at a logged step with a
# checkpoint when the run's time runs out, continued by the next run), each method evaluated
# as soon as it is trained, an evaluation started only when EVAL_S seconds are left; the
# report of the evaluations done; last, when SYNTH_S
# seconds are left, bench/train_step.py's synthetic-batch rate of the same preset and batch,
# for the real-against-synthetic comparison. Logs and the small results (stage markers,
# histories, evaluations, the collection summary, the synthetic rates) go to $OUT.
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/metaworld_image_out}
WORKDIR=${WORKDIR:-/tmp/mwi}
LIMIT=${LIMIT:-560}
EVAL_S=${EVAL_S:-200}
SYNTH_S=${SYNTH_S:-150}
COLLECT_S=${COLLECT_S:-330}
PY=${PY:-python3}
SCALE=${SCALE:-gpu}
# the runs to train and evaluate, in order: by default both methods
TRAININGS=${TRAININGS:-dualmind_p1 dualmind il_only}
EVALS=${EVALS:-dualmind_eval il_only_eval}
mkdir -p "$OUT" "$WORKDIR"
export PYTHONUNBUFFERED=1
exec > >(tee -a "$OUT/run.log") 2>&1
if [ "${INSTALL:-0}" = 1 ]; then
  bash tools/offline_install.sh && eval "$(bash tools/offline_install.sh --env)"
  export MUJOCO_GL=${MUJOCO_GL:-egl}
  [ -f .gpu_carry/minilm_mt50.npz ] && export DM_PROMPT_FEATURES=${DM_PROMPT_FEATURES:-$PWD/.gpu_carry/minilm_mt50.npz}
fi
left() { echo $((LIMIT - SECONDS)); }
exp() { "$PY" -m experiments.metaworld_image --scale "$SCALE" --workdir "$WORKDIR" --no-progress "$@"; }
echo "=== run $(date -u +%FT%TZ), workdir $WORKDIR: $(ls "$WORKDIR/stages" 2>/dev/null | tr '\n' ' ')"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null

if [ ! -f "$WORKDIR/stages/collect.ml45_images.json" ]; then
  timeout "$(( $(left) < COLLECT_S ? $(left) : COLLECT_S ))" "$PY" -m experiments.metaworld_image --scale "$SCALE" \
    --workdir "$WORKDIR" --only ml45_images --no-progress --stage collect
  echo "collect exit $? at ${SECONDS}s"
fi
evaluate() {  # $1: an evaluation, run unless done, when EVAL_S seconds are left
  [ -f "$WORKDIR/stages/eval.$1.json" ] && return 0
  [ "$(left)" -gt "$EVAL_S" ] || return 1
  exp --only ml45_images $TRAININGS "$1" --stage eval
  echo "$1 exit $? at ${SECONDS}s"
}
if [ -f "$WORKDIR/stages/collect.ml45_images.json" ]; then
  for t in $TRAININGS; do
    phase=$([ "$t" = dualmind_p1 ] && echo 1 || echo 2)
    if [ ! -f "$WORKDIR/stages/phase$phase.$t.json" ]; then
      [ "$(left)" -gt 90 ] || break
      exp --only ml45_images "$t" --stage "phase$phase" --deadline "$(( $(left) - 45 ))"
      rc=$?
      echo "$t exit $rc at ${SECONDS}s"
      [ $rc -eq 0 ] || break
    fi
    # a method's evaluation as soon as its last training is done, so a run cut short keeps
    # each finished method whole
    case " $EVALS " in *" ${t}_eval "*) evaluate "${t}_eval" ;; esac
  done
  for e in $EVALS; do
    [ -f "$WORKDIR/stages/phase2.${e%_eval}.json" ] && { evaluate "$e" || break; }
  done
fi
evaluated=$(for e in $EVALS; do [ -f "$WORKDIR/stages/eval.$e.json" ] && echo "$e"; done)
if [ -n "$evaluated" ]; then
  exp --only ml45_images $TRAININGS $evaluated --stage report
  echo "report exit $? at ${SECONDS}s"
fi
last_eval=${EVALS##* }
if [ -f "$WORKDIR/stages/eval.$last_eval.json" ] && [ ! -f "$WORKDIR/train_step_synthetic.json" ] \
  && [ "$(left)" -gt "$SYNTH_S" ]; then
  # the scale's preset, batch and precision
  read -r preset batch bf16 < <("$PY" -c "from experiments.metaworld_image import SCALES as S; s = S['$SCALE']; \
print(s['preset'], s['batch'], '--bf16' if s['bf16'] else '')")
  env MUJOCO_GL=disable timeout "$(( $(left) - 20 ))" "$PY" bench/train_step.py --preset "$preset" $bf16 --phase both \
    --batch "$batch" --steps 20 --out "$WORKDIR/train_step_synthetic.json.tmp" \
    && mv "$WORKDIR/train_step_synthetic.json.tmp" "$WORKDIR/train_step_synthetic.json"
  echo "synthetic bench exit $? at ${SECONDS}s"
fi
(cd "$WORKDIR" && tar czf - stages eval results train/*/history.jsonl train/*/timing.jsonl \
  data/*/collect_summary.json train_step_synthetic.json 2>/dev/null) >"$OUT/results.tgz"
du -sh "$WORKDIR"/data/* 2>/dev/null
echo "=== run end at ${SECONDS}s: $(ls "$WORKDIR/stages" 2>/dev/null | tr '\n' ' ')"
