#!/usr/bin/env bash
# Issue 13's measurement: V0 and V2 trained and evaluated without a privileged perception input, beside the same
# variants with the privileged defaults, on the regen family's demos, for the attribution table
# (`tables.table_attribution`: V0 - V2 at fixed inputs, privileged - non-privileged at a fixed variant).
#
#   bash scripts/nonpriv.sh [pose_source=camera]      (any field of config.PRIVILEGED_INPUTS, or several joined by
#                                                      commas: pose_source=camera,slot_source=visible,roles_from=instruction)
#
# A switch that acts only at reset (slot_source, roles_from) is first checked on every training demo and every
# episode below (`oawam same-inputs`, ~5 min on one core; against the camera-frame pose where pose_source=camera
# is one of the fields): where no training demo reads other inputs, V0 and V2 are the weights of the chain without
# those fields, relabeled (`same_inputs.relabel`), and only the evaluation runs with them.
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
SET=${1:-pose_source=camera}  # one field, or several joined by commas (pose_source=camera,slot_source=visible)
P=lite
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl} OAWAM_NO_TQDM=${OAWAM_NO_TQDM:-1}
OAWAM=.venv/bin/oawam
PY=.venv/bin/python
DATA=${OAWAM_DATA:-data}
IFS=, read -r -a PARTS <<< "$SET"
SETS=() BASES=() SWITCH=() SWITCH_SETS=() BASE_TAG=""  # every field; the trained base (pose_source); the rest
for p in "${PARTS[@]}"; do
  SETS+=(--set "$p")
  if [[ $p == pose_source=* ]]; then BASES+=(--base "$p"); BASE_TAG=$p; else SWITCH+=("$p"); SWITCH_SETS+=(--set "$p"); fi
done
# the tag of the cache and checkpoint folders: the setting's part of its cache folder's name (dataset.default_cache)
TAG=$($PY -c "import sys; from oawam_lite.config import get_config; from oawam_lite.dataset import default_cache
print(default_cache(get_config('$P', **dict(a.split('=', 1) for a in sys.argv[1:]))).name.split('__', 1)[1])" \
  "${PARTS[@]}")
ROOT=$DATA/checkpoints/nonpriv_$TAG
RES=$DATA/results/regen
TASKS=0,1,2,3,4,5,6,7,8,9
WORKERS=${WORKERS:-2}  # evaluation processes (one per core)
last() { ls -d "$1"/lite_"$2"_stage2_x5 2>/dev/null || true; }  # the fifth Stage-II cycle of variant $2 under $1

INPUTS=$RES/nonpriv/inputs.csv  # which demos and episodes a switch acting at reset changes (oawam_lite.same_inputs)
SAME=0
if (( ${#SWITCH[@]} )); then
  LABELS=$($PY -c "import sys; from oawam_lite.same_inputs import setting
b = dict(a.split('=', 1) for a in sys.argv[1].split(',') if a); s = dict(a.split('=', 1) for a in sys.argv[2:])
print(setting({**b, **s})); print(setting(b))" "$BASE_TAG" "${SWITCH[@]}")
  LABEL=$(sed -n 1p <<< "$LABELS") AGAINST=$(sed -n 2p <<< "$LABELS")
  rows() { $PY -c "import sys, pandas as pd; d = pd.read_csv('$INPUTS', keep_default_na=False)
d = d[(d['setting'] == '$LABEL') & (d['against'] == '$AGAINST')]; print(len(d[d['where'] == sys.argv[1]]),
int((d.loc[d['where'] == 'demo', 'differs'] != '').sum()))" "$1" 2>/dev/null || echo "0 0"; }
  read -r n_eval _ <<< "$(rows eval)"
  (( n_eval > 0 )) || OMP_NUM_THREADS=1 $OAWAM same-inputs --preset $P "${BASES[@]}" "${SWITCH_SETS[@]}" \
    --out "$INPUTS"
  read -r n_demo n_diff <<< "$(rows demo)"
  (( n_demo > 0 && n_diff == 0 )) && SAME=1
fi
if [[ $SAME == 1 ]]; then  # every training demo reads the base's inputs: the base's chain is this training
  FROM=$DATA/checkpoints/regen
  [[ -n $BASE_TAG ]] && FROM=$DATA/checkpoints/nonpriv_${BASE_TAG/=/-}
  for v in V0 V2; do
    [[ -d $ROOT/lite_${v}_stage2_x5 ]] || $PY -c "import sys; from oawam_lite.same_inputs import relabel
relabel(sys.argv[1], sys.argv[2], dict(a.split('=', 1) for a in sys.argv[4:]), sys.argv[3])" \
      "$FROM/lite_${v}_stage2_x5" "$ROOT/lite_${v}_stage2_x5" "$INPUTS" "${SWITCH[@]}"
  done
  echo "[nonpriv] $LABEL changes no training demo against $AGAINST ($INPUTS): V0 and V2 keep the weights of $FROM, relabeled"
else
  [[ -f $DATA/cache/${P}__$TAG/index.json ]] || OMP_NUM_THREADS=2 $OAWAM cache --preset $P "${SETS[@]}"
  OMP_NUM_THREADS=1 .venv/bin/torchrun --nproc_per_node 2 -m oawam_lite.cli train-all --preset $P --variants V0,V2 \
    "${SETS[@]}" --root "$ROOT"
fi
export OMP_NUM_THREADS=1
for v in V0 V2; do  # the camera axis first: where a switch acting at reset changes episodes at all (inputs.csv)
  ck=$(last "$ROOT" $v)
  $OAWAM eval --checkpoint "$ck" --axis camera --levels 1,3,5 --episodes 5 --tasks $TASKS --workers $WORKERS \
    --out "$RES/nonpriv/eval_${v}_${TAG}_libero_object.csv"
done
for v in V0 V2; do
  $OAWAM eval --checkpoint "$(last "$ROOT" $v)" --episodes 10 --tasks $TASKS --workers $WORKERS \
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
