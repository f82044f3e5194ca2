#!/usr/bin/env bash
# Issue 13's measurement: V0 and V2 trained and evaluated without a privileged perception input, beside the same
# variants with the privileged defaults, on the regen family's demos, for the attribution table
# (`tables.table_attribution`: V0 - V2 at fixed inputs, privileged - non-privileged at a fixed variant).
#
#   bash scripts/nonpriv.sh [pose_source=camera]      (any one config field of config.PRIVILEGED_INPUTS)
#
# A switch that acts only at reset (slot_source, roles_from) is first checked on every training demo and every
# episode below (`oawam same-inputs`, ~5 min on one core): where no training demo reads other inputs, V0 and V2
# are the privileged chain's weights relabeled (`same_inputs.relabel`) and only the evaluation runs with the switch.
# Every step is resumable and skips what is done: the setting's own perception cache (data/cache/lite__<field>-
# <value>), the chains under torchrun on both cores (data/checkpoints/nonpriv_<field>-<value>, V0's Stage 0
# shared with V2 as in the shipped plan), then the cells: in distribution (10 tasks x init 0-9) and the camera
# axis at levels 1, 3, 5 (10 tasks x init 0-4, 50 per level), from the preset's sampler (A^0 = 0). Non-privileged
# rows go to data/results/regen/nonpriv/, the privileged family's camera cells (regen V0, V2, holistic) to its
# own files in data/results/regen/ (their in-distribution cells as well); `oawam eval` skips the episodes a file
# already holds.
# Cost on this 2-core host (measured 2026-12-21 to 12-23): the depth replay of the cache ~27 min on one core;
# Stage 0 + Stage I + 5 x 2000 Stage-II updates ~90-125 min per variant under torchrun (0.51-0.75 s/update,
# host-dependent); ~8 min per 100 successful in-distribution episodes with two workers, ~14 s of wall per
# failing camera episode.
set -euo pipefail
cd "$(dirname "$0")/.."
SET=${1:-pose_source=camera}
TAG=${SET/=/-}
P=lite
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl} OAWAM_NO_TQDM=${OAWAM_NO_TQDM:-1}
OAWAM=.venv/bin/oawam
DATA=${OAWAM_DATA:-data}
ROOT=$DATA/checkpoints/nonpriv_$TAG
RES=$DATA/results/regen
TASKS=0,1,2,3,4,5,6,7,8,9
WORKERS=${WORKERS:-2}  # evaluation processes (one per core)
last() { ls -d "$1"/lite_"$2"_stage2_x5 2>/dev/null || true; }  # the fifth Stage-II cycle of variant $2 under $1

INPUTS=$RES/nonpriv/inputs.csv  # which demos and episodes a switch acting at reset changes (oawam_lite.same_inputs)
SAME=0
if [[ $SET != pose_source=* ]]; then
  have() { .venv/bin/python -c "import sys, pandas as pd; d = pd.read_csv('$INPUTS', keep_default_na=False)
sys.exit(0 if ((d['setting'] == '$SET') & (d['where'] == 'eval')).any() else 1)" 2>/dev/null; }
  have || OMP_NUM_THREADS=1 $OAWAM same-inputs --preset $P --set "$SET" --out "$INPUTS"
  SAME=$(.venv/bin/python -c "import pandas as pd; d = pd.read_csv('$INPUTS', keep_default_na=False)
d = d[(d['setting'] == '$SET') & (d['where'] == 'demo')]; print(int(len(d) > 0 and (d['differs'] == '').all()))")
fi
if [[ $SAME == 1 ]]; then  # every training demo reads the privileged inputs: the privileged chain is this training
  for v in V0 V2; do
    [[ -d $ROOT/lite_${v}_stage2_x5 ]] || .venv/bin/python -c "from oawam_lite.same_inputs import relabel
relabel('$DATA/checkpoints/regen/lite_${v}_stage2_x5', '$ROOT/lite_${v}_stage2_x5', {'${SET%%=*}': '${SET#*=}'}, '$INPUTS')"
  done
  echo "[nonpriv] $SET changes no training demo ($INPUTS): V0 and V2 keep the privileged weights, relabeled"
else
  [[ -f $DATA/cache/${P}__$TAG/index.json ]] || OMP_NUM_THREADS=2 $OAWAM cache --preset $P --set "$SET"
  OMP_NUM_THREADS=1 .venv/bin/torchrun --nproc_per_node 2 -m oawam_lite.cli train-all --preset $P --variants V0,V2 \
    --set "$SET" --root "$ROOT"
fi
export OMP_NUM_THREADS=1
for v in V0 V2; do
  ck=$(last "$ROOT" $v)
  $OAWAM eval --checkpoint "$ck" --episodes 10 --tasks $TASKS --workers $WORKERS --out "$RES/nonpriv/eval_${v}_${TAG}_libero_object.csv"
  $OAWAM eval --checkpoint "$ck" --axis camera --levels 1,3,5 --episodes 5 --tasks $TASKS --workers $WORKERS \
    --out "$RES/nonpriv/eval_${v}_${TAG}_libero_object.csv"
done
for v in V0 V2 holistic; do  # the privileged cells of the same table, from the same sampler as the chains above
  ck=$(last "$DATA/checkpoints/regen" $v)
  own=$(.venv/bin/python -c "import json; print(json.load(open('$ck/meta.json'))['config'].get('flow_noise', 1.0))")
  if [[ $own != 0.0 ]]; then  # regen V0 and holistic were trained before the preset took A^0 = 0
    echo "[nonpriv] $ck integrates from N(0, ${own}^2 I), the chains above from A^0 = 0: switch it first with" \
         "'oawam set-inference --noise-pct 0' and move its rows as docs/training.md says (\"The lite preset takes" \
         "A^0 = 0\"), then rerun this script (it skips what is done)" >&2
    exit 2
  fi
  # in distribution too: regen V0's and holistic's rows from A^0 = 0 start empty after the switch of 2026-12-23
  $OAWAM eval --checkpoint "$ck" --episodes 10 --tasks $TASKS --workers $WORKERS --out "$RES/eval_${v}_libero_object.csv"
  $OAWAM eval --checkpoint "$ck" --axis camera --levels 1,3,5 --episodes 5 --tasks $TASKS --workers $WORKERS \
    --out "$RES/eval_${v}_libero_object.csv"
done
.venv/bin/python -c "from pathlib import Path; from oawam_lite.tables import write_tables; write_tables(Path('$RES'), Path('reports/regen'))"
echo "[nonpriv] done: reports/regen/tables/attribution.md"
