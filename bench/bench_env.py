"""ms per LIBERO env step with two 128x128 cameras + agentview segmentation: default vs fast rendering.

One run, printed as a ratio (docs/design.md §4: reflection, shadows and anti-aliasing off).
Run: `oawam bench env` or `.venv/bin/python bench/bench_env.py [--steps 30] [--size 128]`.
The same env, task and actions are used for both settings; one render env per process,
so the first is closed before the second is built.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from oawam_lite.config import get_config
from oawam_lite.sim.env import LiberoEnv


def ms_per_step(fast: bool, steps: int, size: int, suite: str, task: int) -> float:
    """ms per env step (physics + 3 renders) for one render setting."""
    env = LiberoEnv(suite, task, get_config("lite"), fast_render=fast, camera_size=size)
    try:
        env.reset(seed=0)
        rng = np.random.default_rng(0)
        actions = rng.uniform(-0.3, 0.3, (steps + 3, 7))
        for a in actions[:3]:  # warm up the GL context
            env.step(a)
        t = time.perf_counter()
        for a in actions[3:]:
            env.step(a)
        total = (time.perf_counter() - t) / steps * 1e3
    finally:
        env.close()
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--task", type=int, default=0)
    a, _ = ap.parse_known_args()  # `oawam bench env` passes its own argv through
    default = ms_per_step(False, a.steps, a.size, a.suite, a.task)
    fast = ms_per_step(True, a.steps, a.size, a.suite, a.task)
    print(f"{a.suite} task {a.task}, {a.steps} steps, 2 cameras {a.size}x{a.size} + agentview instance segmentation")
    print(f"default rendering: {default:7.1f} ms/step")
    print(f"fast rendering:    {fast:7.1f} ms/step  (reflection, shadows, anti-aliasing off)")
    print(f"ratio default/fast: {default / fast:.2f}x")


if __name__ == "__main__":
    main()
