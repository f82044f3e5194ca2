#!/usr/bin/env bash
# Issue 14's Table 1: one lite policy trained on all four LIBERO suites (preset lite4, the paper's protocol) and the
# holistic baseline, each evaluated on LIBERO's protocol: 10 tasks x 50 fixed init states per suite, 2,000 episodes
# per variant.
#
#   bash scripts/four_suites.sh [V0,holistic]        (WORKERS=2 evaluation processes by default)
#
# Every step is resumable and skips what is done: the demonstrations (lite's folders; `oawam demos --preset lite4`
# writes there too), lite4's own VQ stand-in (trained on frames of the four suites) and perception cache, each
# variant's chain (`oawam train-all --preset lite4`, under torchrun on both cores), then the evaluation of its final
# checkpoint, suite by suite, into data/results/four_suites/eval_<variant>_<suite>.csv (read by Table 1 only;
# `oawam eval` skips the episodes a file already holds for the same weights).
# Cost on this 2-core host (2026-12-24/25): the 600 demos of libero_spatial, libero_goal and libero_10 ~2 h with two
# processes (13-30 s per demo each); the VQ ~6 min, the cache of 800 demos and the chains: docs/training.md
# ("Four suites").
set -euo pipefail
cd "$(dirname "$0")/.."
VARIANTS=${1:-V0,holistic}
P=lite4
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl} OAWAM_NO_TQDM=${OAWAM_NO_TQDM:-1}
PY=.venv/bin/python
DATA=${OAWAM_DATA:-data}
OUT=$DATA/results/four_suites
mkdir -p "$OUT"
IFS=, read -r -a VS <<< "$VARIANTS"
for V in "${VS[@]}"; do
  NPROC=2 VARIANTS=$V bash scripts/train.sh $P   # demos (skipped when there), VQ, cache, the variant's chain
  CK=$($PY -c "from oawam_lite.plan import final; print(final('$P', '$V'))")
  # Two passes: init states 0-4 of every suite first (200 episodes, a first Table 1 row with n = 50 per suite, ~25 min),
  # then init states 5-49 (`--episodes 50` skips the 0-4 already in the file).
  for N in 5 50; do
    for S in libero_spatial libero_object libero_goal libero_10; do
      OMP_NUM_THREADS=1 .venv/bin/oawam eval --checkpoint "$CK" --suite $S --episodes $N --tasks 0,1,2,3,4,5,6,7,8,9 \
        --workers "${WORKERS:-2}" --out "$OUT/eval_${V}_${S}.csv"
    done
  done
done
