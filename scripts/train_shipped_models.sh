#!/usr/bin/env bash
# Trains the small checkpoints shipped in services/models/shipped/ with slr's own commands,
# so `make up` drives at once. Each checkpoint records this command, the data seed and the code
# version; with ROUNDS > 0, control's also every DAgger round (data, frames, validation MSE, drive).
# They train as the default preset's pipelines do (the CoRL2017 benchmark measures those).
set -euo pipefail
cd "$(dirname "$0")/.."
SLR=${SLR:-.venv/bin/slr}
OUT=services/models/shipped
DATA=${DATA:-data/shipped_corl2017.h5}
ROUNDS=${ROUNDS:-0}
mkdir -p "$OUT" "$(dirname "$DATA")"
if [ ! -f "$DATA" ]; then
  "$SLR" simulate --split corl2017 --frames 3000 --episode-frames 150 \
    --noise 0.3 --seed 1 --out "$DATA"
fi
# Fig. 2's semantic CNN on true maps, with the command: the benchmark's perfect-perception driver
"$SLR" train steering-semantic --commands --data "$DATA" --remapping identity --epochs 10 \
  --patience 3 --seed 1 --out "$OUT/steering-semantic--identity.safetensors"
for table in paper identity; do
  "$SLR" train perception --data "$DATA" --remapping "$table" --epochs 8 \
    --seed 1 --out "$OUT/perception--$table.safetensors"
  dagger=()
  if [ "$ROUNDS" -gt 0 ]; then dagger=(--dagger "$ROUNDS"); fi
  "$SLR" train control --commands --data "$DATA" --remapping "$table" --epochs 30 --patience 5 \
    --seed 1 "${dagger[@]}" --perception "$OUT/perception--$table.safetensors" \
    --out "$OUT/control--$table.safetensors"
done
rm -rf "$OUT"/*.dagger  # each round's drives and checkpoints (the provenance keeps the record)
ls -la "$OUT"
