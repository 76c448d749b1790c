#!/usr/bin/env bash
# The CNN's GPU figures and GPU training on the lent machine (from the repo root, with .whl carried;
# .whl needs the tqdm wheel, see tools/device_sweep_resume.sh):
#   bash tools/device_cnn.sh [TRAIN_BUDGET_S=200] [BENCH_FRAMES=512]
# 1. `uavjax bench --stages vision` through tools/device_sweeps.sh: rendered frames/s and classified
#    tiles/s (JSON lines to $OUT/bench.jsonl);
# 2. two trainings side by side on the one GPU, every batch rendered afresh with motion blur (the
#    GPU mode of `cnn train`, no --data-tiles), 40% brick worlds: $OUT/ft.npz fine-tunes the shipped
#    weights, $OUT/big.npz the shipped weights widened to twice the channels (~4x the FLOPs; the same
#    function at the start, cnn.widen_model) and trained on; JSON in $OUT/*.json.
# Score the weights here on the fixed sets (models/MODEL_CARD.md) before shipping either.
set -uo pipefail
budget=${1:-200} frames=${2:-512}
# device_sweeps.sh installs the wheels into /tmp/site and appends the bench's JSON lines to $OUT/bench.jsonl
timeout 180 bash "$(dirname "$0")/device_sweeps.sh" "--stages vision --worlds $frames"
PYTHONPATH=/tmp/site python3 -c "import mujoco" || exit 1  # the install inside it worked
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=/tmp/jc
export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45  # two processes share the GPU
common=(--steps 400000 --batch 256 --chunk 200 --time-budget-s "$budget" --brick-frac 0.4 --test-tiles 8192 --json)
cap=$((budget + 120))
timeout "$cap" python3 -m uavjax.cli.main cnn train --init uavjax/perception/cnn/crack_cnn.npz --lr 5e-4 --seed 21 \
  --out "$OUT/ft.npz" "${common[@]}" >"$OUT/ft.json" 2>"$OUT/ft.err" &
timeout "$cap" python3 -m uavjax.cli.main cnn train --init uavjax/perception/cnn/crack_cnn.npz --widths 32,64,128,192 --hidden 128 \
  --lr 1e-3 --seed 22 \
  --out "$OUT/big.npz" "${common[@]}" >"$OUT/big.json" 2>"$OUT/big.err" &
wait
for r in ft big; do
  echo "# $r"; tail -c 400 "$OUT/$r.err"; echo; head -c 1200 "$OUT/$r.json"; echo
done
