"""ms per LIBERO env step with two 128x128 cameras + agentview segmentation: default vs fast rendering;
and (`--episode`) one closed-loop episode of a shipped policy against the same episode's physics alone.

One run, printed as a ratio (docs/design.md §4: reflection, shadows and anti-aliasing off).
Run: `oawam bench env` or `.venv/bin/python bench/bench_env.py [--steps 30] [--size 128]`.
`--episode [--checkpoint data/checkpoints/lite_V0_stage2]`: the episode as `oawam eval` runs it (lazy
rendering), profiled into physics (env steps), renders, perception and the model, then the same actions
replayed in a fresh env with every camera off (physics only); prints episode / physics-only.
`--episode --tasks 0,1,...,9`: that episode on each of these tasks in one run, then each ratio and their median
and largest (one episode is one sample of a noisy host; a failing 280-step episode is the costliest kind).
The env leaves out of each render the geoms outside the camera's view (`LiberoEnv.view_culling`, the same
pixels); `--no-view-culling` adds the same episode with every geom drawn. Each render draws only the geoms
that moved over a cached layer of the still ones (`LiberoEnv.still_layers`, the same pixels);
`--no-still-layers` adds the same episode with every frame drawn whole.
`--mesh-grid K` adds the same measurements with the visual meshes on a K mm grid
(`sim.env.simplify_visual_meshes`): a third row of ms/step, and a second profiled episode (the policy may act
differently on the changed pixels, so each episode's physics is replayed from its own actions).
The same env, task and actions are used for both settings; one render env per process,
so the first is closed before the second is built.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from oawam_lite.config import get_config
from oawam_lite.sim.env import LiberoEnv


def ms_per_step(fast: bool, steps: int, size: int, suite: str, task: int, mesh_grid_mm: float = 0.0) -> float:
    """ms per env step (physics + 3 renders) for one render setting."""
    env = LiberoEnv(suite, task, get_config("lite"), fast_render=fast, camera_size=size, mesh_grid_mm=mesh_grid_mm)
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


def _timed(obj, name: str, acc: dict, key: str, record: list | None = None):
    """Wrap obj.name so that its wall time adds to acc[key] (and its return values go to `record`)."""
    fn = getattr(obj, name)

    def wrapper(*args, **kw):
        t = time.perf_counter()
        out = fn(*args, **kw)
        acc[key] = acc.get(key, 0.0) + time.perf_counter() - t
        if record is not None:
            record.append(np.array(out, copy=True))
        return out

    setattr(obj, name, wrapper)
    return fn


def _physics_alone(cfg, suite: str, task: int, init_state: int, actions: list[np.ndarray]) -> float:
    """Seconds of the same episode's physics alone: a fresh env, cameras off, the same settle steps and actions."""
    from oawam_lite import evaluate as ev

    env = ev._make_env(suite, task, cfg, "none", 0, 0)
    try:
        env.reset(init_state=init_state)
        env.sim.data.qacc_warmstart[:] = 0
        ev._render_off(env)
        t0 = time.perf_counter()
        for _ in range(ev.SETTLE_STEPS):
            env.step(ev.NOOP)
        for a in actions:
            env.step(a)
        return time.perf_counter() - t0
    finally:
        env.close()


def episode_profile(checkpoint: str, suite: str, task: int, init_state: int, mesh_grid_mm: int | None = None,
                    view_culling: bool = True, repeat: int = 1,
                    still_layers: bool = True, all_masks: bool = False,
                    seg_from_rgb: bool = True, paired: list | None = None) -> tuple[float, float, np.ndarray]:
    """Profile one episode (printed); returns (episode wall, the same actions' physics alone) in seconds and
    the episode's actions.
    `view_culling=False` draws every geom in every render (`LiberoEnv.view_culling`; the same pixels);
    `still_layers=False` draws every frame whole (`LiberoEnv.still_layers`; the same pixels).
    `all_masks=True` renders the segmentation on every frame a query reads, also for a policy that reads no
    masks after its first frame (`OAWAMPolicy.reads_masks` False: the holistic baseline; the same actions).
    `seg_from_rgb=False` draws the moving arm again for the masks instead of reading it from the same frame's RGB
    depth (`sim.env.SPLIT_TRIANGLES`; the same masks).
    `repeat`: the episode and its physics replay each run that many times, each in a fresh env, and the fastest
    of each counts (this host is shared: the minimum is the least disturbed run); the profile is the fastest run's.
    Each repetition's physics replay runs right after its episode; `paired` (a list) gets each repetition's
    episode / its own replay, the ratio least moved by a drift of the host's speed between repetitions."""
    import torch

    from oawam_lite import evaluate as ev
    from oawam_lite.config import SUITE_MAX_STEPS
    from oawam_lite.policy import load_policy
    from oawam_lite.sim import env as sim_env

    torch.set_num_threads(1)
    policy = load_policy(checkpoint)
    reads_masks = policy.reads_masks
    if all_masks:
        policy.reads_masks = True
    seed = ev.episode_seed(0, suite, task, "none", 0, init_state)
    acc: dict[str, float] = {}
    actions: list[np.ndarray] = []
    runs = []  # (wall, profile, result, cull counts, actions, layer counts) per repetition
    physics_runs: list[float] = []  # the physics alone of each repetition's actions, run right after it
    split = sim_env.SPLIT_TRIANGLES
    if not seg_from_rgb:
        sim_env.SPLIT_TRIANGLES = 1 << 62  # no instance is worth splitting off: the arm is drawn for the masks too
    render = _timed(ev, "_render_now", acc, "render (agentview RGB, + segmentation for a slot model, on the T frames a query reads)")
    try:
        _timed(policy.perception, "frames", acc, "perception (VQ tokens, masks, slot features)")
        _timed(policy.perception, "reset", acc, "perception reset (labels, roles, addresses at t=0)")
        _timed(policy, "query", acc, "query")
        _timed(policy, "select_action", acc, "select", record=actions)
        for _ in range(max(1, repeat)):
            acc.clear()
            actions.clear()
            env = ev._make_env(suite, task, policy.cfg, "none", 0, 0, mesh_grid_mm)
            try:
                env.view_culling = view_culling
                env.still_layers = still_layers
                _timed(env, "step", acc, "physics (env.step, cameras off)")
                t0 = time.perf_counter()
                r = ev.run_episode(env, policy, suite, task, init_state, seed, SUITE_MAX_STEPS[suite])
                wall = time.perf_counter() - t0
                layers = {k: v for k, v in env.layer_stats.items() if isinstance(v, (int, float, bool))}
                runs.append((wall, dict(acc), r, dict(env.cull_stats), list(actions), layers))
            finally:
                env.close()
            # right after it, its physics alone: a drift of the host's speed then touches both alike
            physics_runs.append(_physics_alone(policy.cfg, suite, task, init_state, actions))
    finally:
        ev._render_now = render
        policy.reads_masks = reads_masks
        sim_env.SPLIT_TRIANGLES = split
    wall, acc, r, cull, actions, layers = min(runs, key=lambda x: x[0])
    if len({x[2]["steps"] for x in runs}) > 1:
        print(f"  note: the repetitions ran {[x[2]['steps'] for x in runs]} steps (each in a fresh env)")
    physics = min(physics_runs)
    pairs = [x[0] / p for x, p in zip(runs, physics_runs, strict=True)]
    if paired is not None:
        paired.extend(pairs)
    model = acc.pop("query") - acc.get("perception (VQ tokens, masks, slot features)", 0.0)
    acc["model (sequence build, trunk, Euler head)"] = model
    acc.pop("select")
    grid = f"visual meshes on a {mesh_grid_mm} mm grid" if mesh_grid_mm else "LIBERO's meshes"
    culled = (f"view culling on: {cull['culled']:,} of {cull['triangles']:,} mesh triangles left out "
              f"({100 * cull['culled'] / max(cull['triangles'], 1):.1f}%) over {cull['renders']} renders"
              if view_culling else "view culling off: every geom drawn")
    culled += (f"; still layers on: {layers['layered']} of {layers['reads']} renders drew only the moving geoms, "
               f"parts of the still layer drawn {layers['still_draws']} times ({layers['redraw_moved']} as a geom of "
               f"one moved, {layers['redraw_absorb']} to take geoms at rest back, the others first draws), "
               f"{layers['whole']} drawn whole; of the renders' "
               f"time {layers['still_s']:.2f} s drew still layers, {layers['moving_s']:.2f} s the moving geoms; "
               f"{layers['seg_from_rgb']} masks read the moving arm from the RGB frame's depth"
               if still_layers else "; still layers off: every frame drawn whole")
    culled += ("" if reads_masks else "; segmentation " + ("on every frame read (--all-masks)" if all_masks else
                                                             "on the first frame only (the policy reads no masks)"))
    print(f"{suite} task {task} init state {init_state}: {r['steps']} steps, success {r['success']}, "
          f"checkpoint {checkpoint}, {grid}; {culled}")
    for k, v in acc.items():
        print(f"  {k:<66} {v:7.2f} s  {100 * v / wall:5.1f}%")
    print(f"  {'other (queue, bookkeeping)':<66} {wall - sum(acc.values()):7.2f} s")
    each = "" if len(runs) == 1 else (f" (fastest of {len(runs)}: episodes {', '.join(f'{x[0]:.2f}' for x in runs)}; "
                                      f"physics {', '.join(f'{x:.2f}' for x in physics_runs)})")
    print(f"episode wall {wall:.2f} s; the same episode's physics alone {physics:.2f} s; "
          f"ratio episode / physics-only: {wall / physics:.2f}x{each}"
          + (f"; each episode over its own replay: {', '.join(f'{x:.2f}x' for x in pairs)}" if len(pairs) > 1 else ""))
    return wall, physics, np.stack(actions)


def _across_tasks(checkpoint: str, suite: str, tasks: list[int], init_state: int, repeat: int) -> None:
    """The episode of `init_state` on each task, one after the other in this process (the same host load for all),
    each profiled as `episode_profile` does; then one line per episode and the median and largest ratio."""
    rows = []
    for task in tasks:
        paired: list[float] = []
        wall, physics, acts = episode_profile(checkpoint, suite, task, init_state, repeat=repeat, paired=paired)
        rows.append((task, len(acts), wall, physics, float(np.median(paired))))
    print(f"\n{checkpoint}, {suite}, init state {init_state}, the fastest of {max(1, repeat)} each "
          f"(and the median of each repetition over its own replay, run right after it):")
    print("  task  steps  episode s  physics s  ratio  paired")
    for task, steps, wall, physics, pair in rows:
        print(f"  {task:4d}  {steps:5d}  {wall:9.2f}  {physics:9.2f}  {wall / physics:4.2f}x  {pair:5.2f}x")
    ratios = np.array([w / p for _, _, w, p, _ in rows])
    pairs = np.array([x[4] for x in rows])
    total = sum(x[2] for x in rows) / sum(x[3] for x in rows)
    print(f"ratio episode / physics-only: median {np.median(ratios):.2f}x, largest {ratios.max():.2f}x "
          f"(task {rows[int(ratios.argmax())][0]}), all {len(rows)} episodes' walls over their physics {total:.2f}x; "
          f"paired: median {np.median(pairs):.2f}x, largest {pairs.max():.2f}x (task {rows[int(pairs.argmax())][0]})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--task", type=int, default=0)
    ap.add_argument("--tasks", default=None,
                    help="--episode: profile init state --init-state of each of these tasks (comma list) in one run "
                         "and print the ratio of each beside their median and largest")
    ap.add_argument("--episode", action="store_true", help="profile one closed-loop episode against its physics")
    ap.add_argument("--checkpoint", default="data/checkpoints/lite_V0_stage2")
    ap.add_argument("--init-state", type=int, default=0)
    ap.add_argument("--mesh-grid", type=int, default=None, help="also measure the visual meshes on a K mm grid")
    ap.add_argument("--repeat", type=int, default=1,
                    help="--episode: run the episode and its physics replay K times each and keep the fastest")
    ap.add_argument("--no-still-layers", action="store_true",
                    help="also profile the same episode with every frame drawn whole (LiberoEnv.still_layers off)")
    ap.add_argument("--all-masks", action="store_true",
                    help="also profile the same episode with the segmentation rendered on every frame a query reads "
                         "(for a policy that reads no masks after its first frame: the holistic baseline)")
    ap.add_argument("--arm-twice", action="store_true",
                    help="also profile the same episode with the moving arm drawn again for the masks (not read from "
                         "the RGB frame's depth)")
    ap.add_argument("--no-view-culling", action="store_true",
                    help="also profile the same episode with every geom drawn (LiberoEnv.view_culling off)")
    a, _ = ap.parse_known_args()  # `oawam bench env` passes its own argv through
    if a.episode and a.tasks:
        _across_tasks(a.checkpoint, a.suite, [int(t) for t in a.tasks.split(",")], a.init_state, a.repeat)
        return
    if a.episode:
        prof = dict(checkpoint=a.checkpoint, suite=a.suite, task=a.task, init_state=a.init_state, repeat=a.repeat)
        rows = [("LIBERO's meshes", *episode_profile(**prof))]
        if a.no_still_layers:  # the same pixels, so the same actions: the cost of drawing the still geoms each frame
            rows.append(("LIBERO's meshes, whole frames", *episode_profile(**prof, still_layers=False)))
        if a.all_masks:  # the same images, so the same actions: the cost of masks the policy does not read
            rows.append(("LIBERO's meshes, all masks", *episode_profile(**prof, all_masks=True)))
        if a.arm_twice:  # the same masks, so the same actions: the cost of drawing the arm for the masks too
            rows.append(("LIBERO's meshes, arm twice", *episode_profile(**prof, seg_from_rgb=False)))
        if a.no_view_culling:  # the same pixels, so the same actions: the cost of drawing what is out of view
            rows.append(("LIBERO's meshes, no culling", *episode_profile(**prof, view_culling=False)))
        if a.mesh_grid:
            rows.append((f"meshes on a {a.mesh_grid} mm grid", *episode_profile(**prof, mesh_grid_mm=a.mesh_grid)))
        if len(rows) > 1:
            # settings whose episodes took the same actions share one physics-alone time: the fastest replay of all
            for name, wall, _, acts in rows:
                same = [p for _, _, p, b in rows if b.shape == acts.shape and np.array_equal(b, acts)]
                shared = min(same)
                print(f"{name:<28} episode {wall:6.2f} s, physics alone {shared:6.2f} s: {wall / shared:.2f}x"
                      + (f" (the fastest physics replay of the {len(same)} settings with the same actions)"
                         if len(same) > 1 else ""))
        return
    default = ms_per_step(False, a.steps, a.size, a.suite, a.task)
    fast = ms_per_step(True, a.steps, a.size, a.suite, a.task)
    print(f"{a.suite} task {a.task}, {a.steps} steps, 2 cameras {a.size}x{a.size} + agentview instance segmentation")
    print(f"default rendering: {default:7.1f} ms/step")
    print(f"fast rendering:    {fast:7.1f} ms/step  (reflection, shadows, anti-aliasing off)")
    print(f"ratio default/fast: {default / fast:.2f}x")
    if a.mesh_grid:
        grid = ms_per_step(True, a.steps, a.size, a.suite, a.task, a.mesh_grid)
        print(f"fast + {a.mesh_grid} mm mesh grid: {grid:7.1f} ms/step; ratio fast/grid: {fast / grid:.2f}x")


if __name__ == "__main__":
    main()
