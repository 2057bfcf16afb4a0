#!/usr/bin/env bash
# Trains the small checkpoints shipped in services/models/shipped/ with slr's own commands,
# so `make up` drives at once. Each checkpoint records this command, the data seed and the code
# version.
set -euo pipefail
cd "$(dirname "$0")/.."
SLR=${SLR:-.venv/bin/slr}
OUT=services/models/shipped
DATA=${DATA:-data/shipped_corl2017.h5}
mkdir -p "$OUT" "$(dirname "$DATA")"
if [ ! -f "$DATA" ]; then
  "$SLR" simulate --split corl2017 --frames 3000 --test-frames 600 --episode-frames 150 \
    --noise 0.3 --seed 1 --out "$DATA"
fi
for table in paper identity; do
  "$SLR" train perception --data "$DATA" --remapping "$table" --epochs 8 --patience 2 \
    --seed 1 --out "$OUT/perception--$table.safetensors"
  "$SLR" train control --data "$DATA" --remapping "$table" --epochs 30 --patience 5 --seed 1 \
    --perception "$OUT/perception--$table.safetensors" --out "$OUT/control--$table.safetensors"
done
ls -la "$OUT"
