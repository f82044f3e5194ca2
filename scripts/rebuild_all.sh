#!/usr/bin/env bash
# Rebuild everything of one preset from scratch: demos -> image tokenizer -> perception cache ->
# every training stage of every variant -> evaluation runs. Then `oawam report` renders the tables.
set -euo pipefail
cd "$(dirname "$0")/.."
P=${1:-lite}
OAWAM=".venv/bin/oawam"
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl} LP_NUM_THREADS=${LP_NUM_THREADS:-0} OMP_NUM_THREADS=1
suites=$(.venv/bin/python -c "from oawam_lite.config import get_config; print(' '.join(get_config('$P').suites))")
ntasks=$(.venv/bin/python -c "from oawam_lite.config import get_config; print(get_config('$P').tasks_per_suite)")
for s in $suites; do  # two processes, half of the tasks each (rendering is CPU-bound)
  half=$(( (ntasks + 1) / 2 ))
  a=$(seq -s, 0 $((half - 1))); b=$(seq -s, $half $((ntasks - 1)))
  $OAWAM demos --preset "$P" --suite "$s" --tasks "$a" &
  [[ -n $b ]] && $OAWAM demos --preset "$P" --suite "$s" --tasks "$b" &
  wait
done
$OAWAM vq --preset "$P"
$OAWAM cache --preset "$P"
$OAWAM train-all --preset "$P"
bash scripts/eval_lite.sh
