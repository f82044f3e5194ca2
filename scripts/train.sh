#!/usr/bin/env bash
# `make train`: demos -> VQ tokenizer -> perception cache -> every shipped variant, each step resumable.
set -euo pipefail
cd "$(dirname "$0")/.."
P=${1:-lite}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
OAWAM=.venv/bin/oawam
DATA=${OAWAM_DATA:-data}
for suite in $(.venv/bin/python -c "from oawam_lite.config import get_config; print(' '.join(get_config('$P').suites))"); do
  $OAWAM demos --preset "$P" --suite "$suite"            # skips finished task files, resumes parts
done
[[ -f $DATA/checkpoints/vq_$P.safetensors ]] || $OAWAM vq --preset "$P"
[[ -f $DATA/cache/$P/index.json ]] || $OAWAM cache --preset "$P"
# lite: the family retrained on the demonstrations today's expert makes lives in checkpoints/regen/ (the chains at
# the top of checkpoints/ were trained on an earlier expert's demos, which today's code cannot remake; see
# docs/training.md, "Rebuilding the shipped lite checkpoints"); TRAIN_ROOT overrides it
ROOT=${TRAIN_ROOT:-}
[[ -z $ROOT && $P == lite ]] && ROOT=$DATA/checkpoints/regen
# NPROC=2: the training under torchrun, one rank per core (DDP on gloo; ~1.9x the updates/s of one process here,
# docs/training.md), each rank at OMP_NUM_THREADS=1
if [[ ${NPROC:-1} -gt 1 ]]; then
  OMP_NUM_THREADS=1 .venv/bin/torchrun --nproc_per_node "$NPROC" -m oawam_lite.cli train-all --preset "$P" \
    ${VARIANTS:+--variants "$VARIANTS"} ${ROOT:+--root "$ROOT"}
else
  $OAWAM train-all --preset "$P" ${VARIANTS:+--variants "$VARIANTS"} ${ROOT:+--root "$ROOT"}
fi
