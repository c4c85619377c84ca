#!/usr/bin/env bash
# Reproduce the demo's initial detector d0 (static/d0.pt) from synthetic singles, and evaluate it.
#   bench/train_d0.sh   [OUT=runs/d0 EPOCHS=36 D0=static/d0.pt]   (~30-40 min training on 2 cores)
# Deterministic: fixed renderer seeds, fixed training seed, one torch thread (thread count changes float sums).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/d0}
EPOCHS=${EPOCHS:-36}
D0=${D0:-static/d0.pt}
mkdir -p "$OUT"
[ -f "$OUT/train/labels.json" ] || .venv/bin/mvboot synth singles --count 3000 --seed 100 --out "$OUT/train"
[ -f "$OUT/test/labels.json" ] || .venv/bin/mvboot synth singles --count 800 --seed 200 --out "$OUT/test"
.venv/bin/mvboot train --data "$OUT/train" --arch cpu --epochs "$EPOCHS" --seed 0 --threads 1 \
  --out "$OUT/d0_full.pt" --export "$D0" --force
.venv/bin/mvboot eval --model "$D0" --data "$OUT/test" --threads 1 --json "$OUT/eval.json" --plot "$OUT/pck.png"
ls -l "$D0"
