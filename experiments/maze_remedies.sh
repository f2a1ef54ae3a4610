#!/usr/bin/env bash
# Why the quick start's maze agent fails, and what each remedy changes: DualMind with the
# quick start's recipe (tiny preset, batch 16, lr 1e-3; Phase I then Phase II from it)
# trained on variants of its data, context and steps. Each is evaluated closed loop on
# development episodes (seed 1000, never the reported protocol's seeds 0-2; actions sampled
# from the 4-way softmax) next to the same model prompted by decoy goal images (another
# episode's goal in the same scene and band; eval.habitat --decoy-goals), and teacher forced
# on its training data with its own, another window's and a blank goal (eval.prompt_use).
# If the rows agree, the policy does not use its goal image.
#
#   bash experiments/maze_remedies.sh                       # base .. long (2-9 min each on 2 CPU cores)
#   VARIANTS=il bash experiments/maze_remedies.sh           # IL-only (about an hour)
#   VARIANTS="base dart" bash experiments/maze_remedies.sh  # some of them
#
# Variants (name: expert episodes per scene, expert noise, context length, Phase I and
# Phase II steps):
#   base: 60, 0, 6, 300, 2000      the quick start's data and model
#   dart: 60, 0.25, 6, 300, 2000   a noisy expert (envs.maze.collect --noise): recoveries from off-path states
#   ctx2: 60, 0, 2, 300, 2000      a 2-step context: less action history to copy from
#   data: 240, 0, 6, 300, 2000     four times the episodes
#   long: 240, 0, 6, 1000, 8000    four times the episodes and the steps
#   tail: 60, 0, 6, 300, 2000      base with --tail-windows in Phase II: an episode's last steps
#                                  (the STOP among them) scored in as many windows as its middle ones
#   pointgoal: 60, 0, 6, 300, 2000 base with the goal's distance and bearing in the state vector
#                                  (envs.maze.collect --pointgoal; Habitat PointNav's GPS+compass):
#                                  a control, whether the pipeline navigates once the goal is legible
#   il:   60, 0, 6, 0, 2300        IL-only, no Phase I: the image encoder trained by BC itself
#                                  (on augmented frames), the same 2,300 steps in all as base;
#                                  not in the default list: 0.33 s a step on 2 cores shared with
#                                  another training run (about 44 min in all), against 0.02 s
#                                  for a cached Phase II step
# Every stage resumes from what it wrote; a finished variant is skipped. Results: one JSON
# per variant and a summary table under $OUT.
set -euo pipefail
cd "$(dirname "$0")/.."
W=${WORKDIR:-runs/maze_remedies}
OUT=${OUT:-results/maze_remedies}
PY=${PY:-python}
VARIANTS=${VARIANTS:-base dart ctx2 data long}
EVAL_EPISODES=${EVAL_EPISODES:-10}
mkdir -p "$W" "$OUT"

spec() {
  case $1 in
    base) echo 60 0.0 6 300 2000 ;;
    dart) echo 60 0.25 6 300 2000 ;;
    ctx2) echo 60 0.0 2 300 2000 ;;
    data) echo 240 0.0 6 300 2000 ;;
    long) echo 240 0.0 6 1000 8000 ;;
    tail) echo 60 0.0 6 300 2000 --tail-windows ;;
    pointgoal) echo 60 0.0 6 300 2000 ;;
    il) echo 60 0.0 6 0 2300 ;;
    *) echo "unknown variant $1 (valid: base dart ctx2 data long tail pointgoal il)" >&2; exit 2 ;;
  esac
}

for v in $VARIANTS; do
  read -r episodes noise context steps1 steps2 phase2_flags < <(spec "$v")
  collect_flags=()
  [ "$v" = pointgoal ] && collect_flags=(--pointgoal)
  data="$W/data_e${episodes}_n${noise}${collect_flags:+_pointgoal}"
  t0=$SECONDS
  if [ ! -f "$OUT/$v.json" ]; then
    $PY -m envs.maze.collect --preset tiny --episodes "$episodes" --noise "$noise" --out "$data" --batch 48 --no-progress \
      "${collect_flags[@]}"
    common=(--data "$data" --preset tiny --context "$context" --batch-size 16 --lr 1e-3 --log-every 20 --no-progress)
    if [ "$steps1" -gt 0 ]; then
      $PY -m train.phase1 --workdir "$W/$v/phase1" --steps "$steps1" --ckpt-every 100 --resume "${common[@]}"
      # shellcheck disable=SC2086  # phase2_flags: zero or more flags
      $PY -m train.phase2 --workdir "$W/$v/phase2" --steps "$steps2" --ckpt-every 500 --resume \
        --init-from "$W/$v/phase1" "${common[@]}" $phase2_flags
    else
      $PY -m train.phase2 --workdir "$W/$v/phase2" --steps "$steps2" --ckpt-every 500 --resume --variant il_only \
        "${common[@]}"
    fi
    $PY -m eval.habitat --checkpoint "$W/$v/phase2" --episodes "$EVAL_EPISODES" --seeds 1 --first-seed 1000 \
      --sample --decoy-goals --reference --json "$OUT/$v.json.tmp" --markdown "$OUT/$v.md" >/dev/null
    mv "$OUT/$v.json.tmp" "$OUT/$v.json"
  fi
  if [ ! -f "$OUT/$v.prompt_use.json" ]; then
    $PY -m eval.prompt_use --checkpoint "$W/$v/phase2" --data "$data" --batches 8 --json "$OUT/$v.prompt_use.json.tmp" \
      >/dev/null
    mv "$OUT/$v.prompt_use.json.tmp" "$OUT/$v.prompt_use.json"
  fi
  echo "[$v] $((SECONDS - t0)) s"
done

# the summary covers every variant with results under $OUT, whichever were run this time
$PY - "$OUT" base dart ctx2 data long tail pointgoal il <<'EOF'
import json, os, sys
out, names = sys.argv[1], sys.argv[2:]
lines = [
    "| variant | prompt | SR | SPL | geodesic left (m) | called STOP | steps | teacher-forced BC accuracy | teacher-forced accuracy at the expert's STOP |",
    "|---|---|---|---|---|---|---|---|---|",
]


def at_stop(row):  # prompt_use files written before its split by action have none
    return f"{row['by_action']['STOP']['accuracy']:.3f}" if "STOP" in row.get("by_action", {}) else ""


for v in names:
    path = os.path.join(out, f"{v}.json")
    if not os.path.exists(path):
        continue
    tf = json.load(open(os.path.join(out, f"{v}.prompt_use.json")))["rows"]
    for r in json.load(open(path))["rows"]:
        if r["scene"] == "overall":
            decoy = "decoy" in r["policy"]
            tfr = tf["other" if decoy else "own"]
            lines.append(f"| {v} | {'decoy' if decoy else 'own'} goal | {r['success']:.3f} | {r['spl']:.3f} | "
                         f"{r['distance_to_goal']:.2f} | {r['stopped']:.2f} | {r['steps']:.1f} | "
                         f"{tfr['accuracy']:.3f} | {at_stop(tfr)} |")
    lines.append(f"| {v} | blank goal | | | | | | {tf['blank']['accuracy']:.3f} | {at_stop(tf['blank'])} |")
open(os.path.join(out, "summary.md"), "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
EOF
