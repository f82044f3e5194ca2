"""Does a checkout's scripted expert make the demonstrations the shipped lite chains were trained on?

The shipped lite checkpoints were trained on 20 libero_object demos per task whose files are not in git. Today's
expert makes other ones (the same seeds move differently since commit 394fd67), so their cache's statistics differ
from the shipped Stage 0's and `oawam train-all` refuses to chain a new variant onto it. This script replays the
demo seeds (seed 0's sequence, failed seeds retried as `oawam demos` does) with the expert of the checkout on
PYTHONPATH, without cameras (2-7 s of CPU per episode instead of ~27 s with rendering), and compares the frames with
those of the shipped data: the training split of `lite_V0_stage0` (its meta.json names the episodes and their
frame count) and, for all 200 demos, the 31,724 frames of the shipped cache (README, "perception cache"). A cache
frame is a recorded step minus the expert's 15 final settle steps. Equal counts are necessary, not sufficient.

Usage, to test an older commit (a bisection step):
    git worktree add --detach build/expert-<rev> <rev>
    cd build/expert-<rev> && PYTHONPATH=$PWD MUJOCO_GL=egl ../../.venv/bin/python ../../scripts/demo_frames.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

SHIPPED_META = Path(__file__).resolve().parent.parent / "data" / "checkpoints" / "lite_V0_stage0" / "meta.json"
SHIPPED_FRAMES = 31_724  # all 200 demos, the shipped cache (README's perception-cache row)
SETTLE = 15  # recorded steps per demo that the cache does not keep (measured on today's demos and cache: 200/200)


def main() -> int:
    import oawam_lite
    from oawam_lite.config import get_config
    from oawam_lite.sim.demos import episode_seed
    from oawam_lite.sim.env import LiberoEnv
    from oawam_lite.sim.expert import run_episode

    print(f"expert of {Path(oawam_lite.__file__).parent}")
    cfg = get_config("lite")
    meta = json.loads(SHIPPED_META.read_text())
    train = set(meta["data_stats"]["episodes"])
    total = in_train = 0
    for tid in range(10):
        env = LiberoEnv("libero_object", tid, cfg, cameras=False)
        frames, k, fails = [], 0, 0
        while len(frames) < cfg.demos_per_task:
            steps = []
            r = run_episode(env, seed=episode_seed(0, tid, k), max_steps=cfg.demo_max_steps, noise=cfg.demo_noise,
                            record=lambda obs, a, s=steps: s.append(1))
            k += 1
            if r["success"] and steps:
                frames.append(len(steps) - SETTLE)
            else:
                fails += 1
        env.close()
        mine = [int(e.rsplit("__d", 1)[1]) for e in train if e.startswith(f"libero_object__t{tid}__")]
        t_train = sum(frames[i] for i in mine)
        total += sum(frames)
        in_train += t_train
        print(f"task {tid}: {fails} expert failures, {sum(frames)} frames ({t_train} in the training split)", flush=True)
    want_train = meta["data_stats"]["n_frames"]
    same = total == SHIPPED_FRAMES and in_train == want_train
    print(f"frames: {total} (shipped {SHIPPED_FRAMES}); training split: {in_train} (shipped {want_train}) -> "
          f"{'the same counts' if same else 'OTHER demonstrations'}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
