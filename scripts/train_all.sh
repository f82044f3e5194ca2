#!/usr/bin/env bash
# Train every shipped variant of one preset (default lite) from its demos + perception cache.
# Stage chains (the paper: stage 0 -> I -> II):
#   V0, V1, V2, V3 : their own stage 0 (the OA switches shape pretraining), stage I, stage II
#   holistic       : stage 0 (no slots: VQ loss only), then stage II (no slot stream, so no stage I)
#   no-world (A3), no-compose (A4), mean-pool (A2 head): stage II from V0's stage I (they differ only in
#                    stage II's loss or head)
# Checkpoints land in data/checkpoints/<preset>_<variant>_stage<k>/ (model.safetensors fp16, meta.json,
# train_log.csv). JOBS=2 runs two chains at once.
set -euo pipefail
cd "$(dirname "$0")/.."
P=${1:-lite}
OAWAM=".venv/bin/oawam"
CK=${OAWAM_DATA:-data}/checkpoints
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}

chain() {  # variant, stages...
  local v=$1; shift
  local prev=""
  for s in "$@"; do
    local init=()
    [[ -n $prev ]] && init=(--init "$prev")
    [[ $v == no-world || $v == no-compose || $v == mean-pool ]] && [[ $s == 2 ]] && init=(--init "$CK/${P}_V0_stage1")
    if [[ -f $CK/${P}_${v}_stage$s/meta.json ]] && grep -q '"complete": true' "$CK/${P}_${v}_stage$s/meta.json"; then
      echo "[train_all] $v stage $s: done already"
    else
      echo "[train_all] $v stage $s ${init[*]}"
      $OAWAM train --preset "$P" --stage "$s" --variant "$v" "${init[@]}" || return 1
    fi
    prev=$CK/${P}_${v}_stage$s
  done
}

chain V0 0 1 2 &
chain V1 0 1 2 &
wait
chain V2 0 1 2 &
chain V3 0 1 2 &
wait
chain holistic 0 2 &
chain no-world 2 &
wait
chain no-compose 2 &
chain mean-pool 2 &
wait
echo "[train_all] all variants trained into $CK"
