#!/usr/bin/env bash
# Why the quick start's maze agent fails, and what each remedy changes: DualMind at the
# quick start's budget (tiny preset, Phase I 300 steps, Phase II 2000 steps, batch 16,
# lr 1e-3) trained on variants of its data and context, each evaluated on development
# episodes (seed 1000 onwards, never the reported protocol's seeds 0-2) sampled from the
# 4-way softmax, next to the same model prompted by decoy goal images (another episode's
# goal in the same scene and band): if the two rows agree, the policy ignores its prompt.
#
#   bash experiments/maze_remedies.sh                       # every variant (about 5 min each on 2 CPU cores)
#   VARIANTS="base dart" bash experiments/maze_remedies.sh  # some of them
#
# Variants (name: expert episodes per scene, expert noise, context length):
#   base: 60, 0, 6    the quick start's data and model
#   dart: 60, 0.25, 6 a noisy expert (envs.maze.collect --noise): recoveries from off-path states
#   ctx2: 60, 0, 2    a 2-step context: less action history to copy from
#   data: 240, 0, 6   four times the episodes
# Every stage resumes from what it wrote; a finished variant is skipped. Results: one JSON
# per variant and a summary table under $OUT.
set -euo pipefail
cd "$(dirname "$0")/.."
W=${WORKDIR:-runs/maze_remedies}
OUT=${OUT:-results/maze_remedies}
PY=${PY:-python}
VARIANTS=${VARIANTS:-base dart ctx2 data}
EVAL_EPISODES=${EVAL_EPISODES:-10}
STEPS1=${STEPS1:-300}
STEPS2=${STEPS2:-2000}
mkdir -p "$W" "$OUT"

spec() {
  case $1 in
    base) echo 60 0.0 6 ;;
    dart) echo 60 0.25 6 ;;
    ctx2) echo 60 0.0 2 ;;
    data) echo 240 0.0 6 ;;
    *) echo "unknown variant $1 (valid: base dart ctx2 data)" >&2; exit 2 ;;
  esac
}

for v in $VARIANTS; do
  read -r episodes noise context < <(spec "$v")
  [ -f "$OUT/$v.json" ] && { echo "[$v] done: $OUT/$v.json"; continue; }
  t0=$SECONDS
  data="$W/data_e${episodes}_n${noise}"
  $PY -m envs.maze.collect --preset tiny --episodes "$episodes" --noise "$noise" --out "$data" --batch 48 --no-progress
  common=(--data "$data" --preset tiny --context "$context" --batch-size 16 --lr 1e-3 --log-every 20 --no-progress)
  $PY -m train.phase1 --workdir "$W/$v/phase1" --steps "$STEPS1" --ckpt-every 100 --resume "${common[@]}"
  $PY -m train.phase2 --workdir "$W/$v/phase2" --steps "$STEPS2" --ckpt-every 500 --resume \
    --init-from "$W/$v/phase1" "${common[@]}"
  $PY -m eval.habitat --checkpoint "$W/$v/phase2" --episodes "$EVAL_EPISODES" --seeds 1 --first-seed 1000 \
    --sample --decoy-goals --reference --json "$OUT/$v.json.tmp" --markdown "$OUT/$v.md" >/dev/null
  mv "$OUT/$v.json.tmp" "$OUT/$v.json"
  echo "[$v] $((SECONDS - t0)) s"
done

$PY - "$OUT" $VARIANTS <<'EOF'
import json, os, sys
out, names = sys.argv[1], sys.argv[2:]
lines = ["| variant | prompt | SR | SPL | geodesic left (m) | called STOP | steps |", "|---|---|---|---|---|---|---|"]
for v in names:
    path = os.path.join(out, f"{v}.json")
    if not os.path.exists(path):
        continue
    for r in json.load(open(path))["rows"]:
        if r["scene"] == "overall":
            prompt = "decoy goal" if "decoy" in r["policy"] else "own goal"
            lines.append(f"| {v} | {prompt} | {r['success']:.3f} | {r['spl']:.3f} | {r['distance_to_goal']:.2f} | "
                         f"{r['stopped']:.2f} | {r['steps']:.1f} |")
open(os.path.join(out, "summary.md"), "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
EOF
