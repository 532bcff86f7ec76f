#!/usr/bin/env bash
# Issue 6 acceptance, end to end: generate the synthetic data, train bevnet-small on the CPU within a
# wall-time budget, score it, its IV-Net adapters and the baselines (CC oracle & co.) on the test split,
# score training snapshots for a metric-versus-training-time curve, and report:
#   OUT/acceptance.md, OUT/curve.png, OUT/eval/*/ (metrics.json, table.md, per_image.csv, pictures/),
#   OUT/train/ (checkpoints, log.jsonl, loss_curves.png), and a section appended to benchmarks/README.md.
#
# Usage: benchmarks/run_acceptance.sh [CONFIG] [OUT]
#   CONFIG  default configs/acceptance-small.toml (its [synth] table makes the data, [notes.acceptance]
#           holds the budget and the list of baselines)
#   OUT     default runs/acceptance-YYYYmmdd-HHMMSS (must not hold a previous run)
# Environment:
#   TRAIN_MINUTES  training wall-time budget (default: the config's, 30)
#   THREADS        torch threads (default 2)
#   README         file to append the result to (default benchmarks/README.md; "" = none)
#   LABEL          heading of the appended section
#   SMOKE=1        a check of the whole pipeline in about 10 minutes: a small data set (8 scenes x 15
#                  images), 3 training minutes with short stages, 3 curve points; appends nothing unless
#                  README is set explicitly
set -euo pipefail
cd "$(dirname "$0")/.."
CONFIG=${1:-configs/acceptance-small.toml}
OUT=${2:-runs/acceptance-$(date +%Y%m%d-%H%M%S)}
THREADS=${THREADS:-2}
SMOKE=${SMOKE:-0}
USER_TRAIN_MINUTES=${TRAIN_MINUTES:-}
eval "$(python benchmarks/acceptance.py settings "$CONFIG")"   # DATA TRAIN_MINUTES BASELINES CURVE_POINTS PICTURES SPLIT
TRAIN_MINUTES=${USER_TRAIN_MINUTES:-$TRAIN_MINUTES}
EXTRA=()
DATA_SET=()
if [[ "$SMOKE" == 1 ]]; then
  TRAIN_MINUTES=${USER_TRAIN_MINUTES:-3}
  CURVE_POINTS=3
  PICTURES=1
  DATA="${DATA}-smoke"
  DATA_SET=(--set data.root="\"$DATA\"" --set synth.num_scenes=8 --set synth.images_per_scene=15)
  EXTRA=(--set stages.0.epochs=3 --set stages.1.epochs=1 --set checkpoint.snapshot_every_epochs=1)
  README=${README-}
  LABEL=${LABEL:-"Acceptance pipeline smoke run (${TRAIN_MINUTES} min)"}
else
  README=${README-benchmarks/README.md}
  LABEL=${LABEL:-"Acceptance: bevnet-small (${TRAIN_MINUTES} min CPU) vs the CC oracle"}
fi
if [[ -e "$OUT/train/last.pt" ]]; then
  echo "run_acceptance: $OUT already holds a run; give another OUT" >&2
  exit 2
fi
mkdir -p "$OUT/eval"
export OMP_NUM_THREADS=$THREADS
log() { echo "[$(date +%H:%M:%S)] $*"; }

log "1/5 data: $DATA"
timeout 20m python benchmarks/acceptance.py data "$CONFIG" "${DATA_SET[@]}"

log "2/5 training bevnet-small for at most $TRAIN_MINUTES min ($THREADS threads)"
T0=$(date +%s)
timeout $((TRAIN_MINUTES + 15))m sdca train "$CONFIG" --out "$OUT/train" --max-minutes "$TRAIN_MINUTES" \
  --set runtime.num_threads="$THREADS" --set runtime.device='"cpu"' "${DATA_SET[@]}" "${EXTRA[@]}" --quiet \
  | tee "$OUT/train-summary.json"
log "training took $(( $(date +%s) - T0 )) s (wall, including the start)"

log "3/5 baselines on the $SPLIT split: $BASELINES"
for b in $BASELINES; do
  timeout 15m sdca evaluate --baseline "$b" --data "$DATA" --split "$SPLIT" --out "$OUT/eval/$b" --quiet \
    --pictures "$PICTURES" | sed -n 3p
done

log "4/5 the trained model"
ev() {  # ev NAME CHECKPOINT [options]
  local name=$1 ck=$2; shift 2
  [[ -f "$ck" ]] || { echo "  (no $ck)"; return 0; }
  timeout 15m sdca evaluate "$ck" --data "$DATA" --split "$SPLIT" --out "$OUT/eval/$name" --quiet "$@" | sed -n 3p
}
BEST=$OUT/train/best.pt
if [[ -f "$BEST" ]]; then
  ev bevnet-best "$BEST" --pictures "$PICTURES"
else
  echo "  (no best.pt: the BEV branch was never validated; using last.pt)"
  BEST=$OUT/train/last.pt
fi
ev bevnet-last "$OUT/train/last.pt" --pictures "$PICTURES"
ev bevnet-best-tf "$BEST" --teacher-forcing
ev ivnet-head "$BEST" --baseline ivnet-head
ev ivnet-feet "$BEST" --baseline ivnet-feet
SWA=$(python benchmarks/acceptance.py average "$OUT" 5)  # mean weights of the last 5 snapshots
if [[ -n "$SWA" ]]; then ev bevnet-swa "$SWA"; fi

log "5/5 metric versus training time ($CURVE_POINTS snapshots) and report"
for ck in $(python benchmarks/acceptance.py curve-points "$OUT" "$CURVE_POINTS"); do
  ev "curve-$(basename "$ck" .pt)" "$ck"
done
python benchmarks/acceptance.py report "$OUT" --label "$LABEL" ${README:+--readme "$README"} \
  --command-line "$0 $CONFIG $OUT (TRAIN_MINUTES=$TRAIN_MINUTES THREADS=$THREADS SMOKE=$SMOKE)"
log "done: $OUT/acceptance.md"
