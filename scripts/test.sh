#!/usr/bin/env bash
# The test command: pytest over tests/ and nbval over every notebook, in reduced mode (debug preset).
# pytest's exit 5 ("no tests collected") is a failure here, not a success.
set -uo pipefail
cd "$(dirname "$0")/.."
export OAWAM_PRESET=debug MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2} TOKENIZERS_PARALLELISM=false HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
# Tests and notebooks write generated data under a throw-away root, never over the user's data/.
export OAWAM_DATA=${OAWAM_DATA:-$(mktemp -d /tmp/oawam-test-XXXX)}
mkdir -p "$OAWAM_DATA"
.venv/bin/python -m pytest tests notebooks/*.ipynb --nbval-lax -p no:cacheprovider -q -rs --durations=15 "$@"
rc=$?
if [[ $rc -eq 5 ]]; then echo "test.sh: pytest collected no tests: failing" >&2; exit 1; fi
exit $rc
