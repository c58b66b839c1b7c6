#!/usr/bin/env bash
# Rebuild the shipped pretrained model (pipeline/pretrained/) from nothing but SUMO:
#   bench/build_pretrained.sh WORKDIR [FROM_STAGE]
# The corpus: HOURS (5) of simulated highway, recordings of MINUTES (15) at 10 Hz, seeds SEED.. (0..19),
# drawn from the corpus spec CORPUS (v1, the shipped model's corpus; v2: the candidate calibrated on the
# shared US-101 scenes, which did not beat v1 on them, docs/results.md), the default chain with anchors every second, and
# x-track-ctx trained on it from a random start for EPOCHS (10) epochs, its recipe otherwise (TRAIN_ARGS:
# further `xtrack train` options, e.g. for a short test run).
# FROM_STAGE (simulate | ingest | derive | balance | window | train) resumes the chain at that stage; the
# train stage continues a run that an earlier session left (WORKDIR/run/last.pt: `xtrack train --resume`,
# which ends with the weights of an uninterrupted run), so the script can be rerun until it is done.
# WORKERS (2) processes simulate, ingest and derive. The result is WORKDIR/run (best.pt, train_config.json);
# SHIP=1 copies it into pipeline/pretrained/ (the weights-only checkpoint, checkpoint.export_weights).
set -euo pipefail
W=${1:?usage: bench/build_pretrained.sh WORKDIR [FROM_STAGE]}
FROM=${2:-simulate}
HOURS=${HOURS:-5}
MINUTES=${MINUTES:-15}
CORPUS=${CORPUS:-v1}
SEED=${SEED:-0}
EPOCHS=${EPOCHS:-10}
WORKERS=${WORKERS:-2}
TRAIN_ARGS=${TRAIN_ARGS:-}
export OMP_NUM_THREADS=1
stages=(simulate ingest derive balance window train)
case " ${stages[*]} " in *" $FROM "*) ;; *) echo "error: FROM_STAGE: unknown stage '$FROM'" >&2; exit 2 ;; esac
on=0
for s in "${stages[@]}"; do
  [ "$s" = "$FROM" ] && on=1
  [ $on = 1 ] || continue
  case $s in
    simulate) xtrack simulate --hours "$HOURS" --minutes "$MINUTES" --corpus "$CORPUS" --workers "$WORKERS" \
                --seed "$SEED" --frame-rate 10 --out "$W/corpus" ;;
    ingest) xtrack ingest "$W/corpus" --format highd --workers "$WORKERS" --out "$W/tracks.parquet" ;;
    derive) xtrack derive "$W/tracks.parquet" --workers "$WORKERS" --out "$W/derived.parquet" ;;
    balance) xtrack balance "$W/derived.parquet" --stride-s 1.0 --out "$W/scenarios.parquet" ;;
    window) xtrack window "$W/derived.parquet" "$W/scenarios.parquet" --out "$W/windows.parquet" ;;
    train)
      resume=()
      [ -f "$W/run/last.pt" ] && resume=(--resume)
      # shellcheck disable=SC2086  # TRAIN_ARGS is a list of options
      xtrack train "$W/windows.parquet" --model x-track-ctx --init none --epochs "$EPOCHS" --seed 0 \
        ${TRAIN_ARGS} "${resume[@]}" --out "$W/run" ;;
  esac
done
# ship: the weights-only checkpoint (no optimiser state) and the run's train config
if [ "${SHIP:-0}" = 1 ]; then
  dest="$(dirname "$0")/../pipeline/pretrained"
  python -c "import sys; from xtrack.pipeline.checkpoint import export_weights; export_weights(sys.argv[1], sys.argv[2])" \
    "$W/run" "$dest/best.pt"
  cp "$W/run/train_config.json" "$dest/train_config.json"
fi
