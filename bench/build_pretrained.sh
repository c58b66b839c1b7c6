#!/usr/bin/env bash
# Rebuild the shipped pretrained model (pipeline/pretrained/) from nothing but SUMO:
#   bench/build_pretrained.sh WORKDIR [FROM_STAGE]
# 5 h of simulated highway (seeds 0..19, 15 min each, 10 Hz, parameters drawn per seed and recorded in
# NN_simulation.json), the default chain, and x-track-ctx trained for 10 epochs (its recipe otherwise) on the
# balanced corpus. On 2 cores: simulate ~20 min, ingest..window ~10 min, train ~11 min (one thread).
# FROM_STAGE (simulate | ingest | derive | balance | window | train) resumes the chain at that stage.
# The result is WORKDIR/run (best.pt, train_config.json); copy best.pt and train_config.json into
# pipeline/pretrained/ to ship it (SHIP=1 does that: the weights-only checkpoint, see checkpoint.export_weights).
set -euo pipefail
W=${1:?usage: bench/build_pretrained.sh WORKDIR [FROM_STAGE]}
FROM=${2:-simulate}
export OMP_NUM_THREADS=1
stages=(simulate ingest derive balance window train)
on=0
for s in "${stages[@]}"; do
  [ "$s" = "$FROM" ] && on=1
  [ $on = 1 ] || continue
  case $s in
    simulate) xtrack simulate --hours 5 --workers 2 --seed 0 --frame-rate 10 --out "$W/corpus" ;;
    ingest) xtrack ingest "$W/corpus" --format highd --out "$W/tracks.parquet" ;;
    derive) xtrack derive "$W/tracks.parquet" --out "$W/derived.parquet" ;;
    balance) xtrack balance "$W/derived.parquet" --stride-s 1.0 --out "$W/scenarios.parquet" ;;
    window) xtrack window "$W/derived.parquet" "$W/scenarios.parquet" --out "$W/windows.parquet" ;;
    train) xtrack train "$W/windows.parquet" --model x-track-ctx --init none --epochs 10 --seed 0 --out "$W/run" ;;
  esac
done
# ship: the weights-only checkpoint (no optimiser state) and the run's train config
if [ "${SHIP:-0}" = 1 ]; then
  dest="$(dirname "$0")/../pipeline/pretrained"
  python -c "import sys; from xtrack.pipeline.checkpoint import export_weights; export_weights(sys.argv[1], sys.argv[2])" \
    "$W/run" "$dest/best.pt"
  cp "$W/run/train_config.json" "$dest/train_config.json"
fi
