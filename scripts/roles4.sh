#!/usr/bin/env bash
# Issue 13's roles_from switch on the four suites: lite4 V0 trained and evaluated with target / reference roles from
# the instruction parse alone (roles_from=instruction), beside lite4 V0 with the BDDL's roles (scripts/four_suites.sh).
#
#   bash scripts/roles4.sh            (WORKERS=2 evaluation processes by default)
#
# On libero_object every instruction's parse agrees with the BDDL, so the switch changes nothing there; on the four
# suites it changes 78 of the 800 training demos (data/results/four_suites/inputs.csv, `oawam same-inputs --preset
# lite4 --set roles_from=instruction --demos-only`): libero_spatial 2, libero_goal 3, libero_10 2 and 8. The chain
# is therefore trained again (the same recipe as lite4 V0), and evaluated first on those four tasks (50 init states
# each, paired with lite4 V0's rows on the same episodes), then on init states 0-9 of every task of the four suites.
# Every step is resumable and skips what is done: the setting's perception cache (data/cache/lite4__roles_from-
# instruction), the chain under torchrun on both cores (data/checkpoints/lite4_roles_from-instruction), the
# episodes a rows file already holds for the same weights.
# Cost on this 2-core host: the cache as lite4's (~20 min), the chain as lite4 V0's (~23 min per 2,000-update cycle,
# docs/training.md "Four suites").
set -euo pipefail
cd "$(dirname "$0")/.."
P=lite4
SET=roles_from=instruction
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl} OAWAM_NO_TQDM=${OAWAM_NO_TQDM:-1}
OAWAM=.venv/bin/oawam
DATA=${OAWAM_DATA:-data}
ROOT=$DATA/checkpoints/${P}_${SET/=/-}
OUT=$DATA/results/four_suites/nonpriv
mkdir -p "$OUT"
[[ -f $DATA/cache/${P}__${SET/=/-}/index.json ]] || OMP_NUM_THREADS=2 $OAWAM cache --preset $P --set $SET
OMP_NUM_THREADS=1 .venv/bin/torchrun --nproc_per_node 2 -m oawam_lite.cli train-all --preset $P --variants V0 \
  --set $SET --root "$ROOT"
CK=$ROOT/${P}_V0_stage2_x5
export OMP_NUM_THREADS=1
ev() {  # suite, tasks, episodes per task
  $OAWAM eval --checkpoint "$CK" --suite "$1" --tasks "$2" --episodes "$3" --workers "${WORKERS:-2}" \
    --out "$OUT/eval_V0_${SET/=/-}_$1.csv"
}
# the four tasks whose inputs the switch changes, LIBERO's 50 init states each
ev libero_spatial 2 50
ev libero_goal 3 50
ev libero_10 2,8 50
# the rest, init states 0-9 (the four tasks above are skipped: their first 10 are in the files)
for S in libero_spatial libero_object libero_goal libero_10; do
  ev $S 0,1,2,3,4,5,6,7,8,9 10
done
echo "[roles4] done: $OUT"
