"""Closed-loop evaluation (paper §4 "Setup", App. H "Evaluation protocol", App. I "Diagnostic metrics").

Three kinds of runs, each writing one row per episode to a CSV under `data/results/`:

- :func:`evaluate`: rollouts of a checkpoint's policy on a LIBERO suite from LIBERO's fixed init states
  (episode e starts from init state e mod 50), with the suite's standard step limit
  (`config.SUITE_MAX_STEPS`), unperturbed (`axis='none'`) or on one of the seven perturbation axes at graded
  levels (`sim.perturb`). Success is the environment's own BDDL check. Columns: `results.ROLLOUT_COLUMNS`.
- :func:`swap_binding` (A2, Tab. "causal slot intervention"): each episode is rolled out twice from the
  same init state with the same seed, once as is and once with the target slot's address swapped with
  another in-scene slot's (`slot_addr` in the batch, docs/interfaces.md); everything else is fixed. The
  metric is the cosine between the end-effector residual trajectory (swapped minus unswapped) and the
  displacement from the target towards the swapped object (`metrics.swap_cosine`).
- :func:`diagnostics` (App. I table): target attention mass (role query r_1's alpha on the target slot),
  permutation KL and action L2 under a distractor permutation, insertion drift under a distractor insertion
  (App. F's two L_compose augmentations, applied at test time), and alpha's mass over slot types.

Every rollout row also says whether the target's mask was empty in some frame (`target_lost`): a failed
episode with a lost target is charged to perception, the others to the policy (the perception / policy
failure split of the diagnostics table).

Determinism: each episode seeds numpy, torch and the policy's noise generator from (seed, task, axis,
level, episode) alone (:func:`episode_seed`), so the same checkpoint and seed give the same rows whichever
worker runs the episode. Episodes are spread over worker processes, one render env per process (robosuite
cannot switch GL contexts, docs/design.md §4); only the parent writes the CSV.

This module runs the episodes (:func:`run_episode`, seeding, the env and policy of each worker, the job pool)
and holds the three entry points. The row schemas, the CSV writer and the resume helpers live in
`oawam_lite.results`, the swap-binding and diagnostics maths in `oawam_lite.metrics`, the settle no-ops in
`oawam_lite.sim.settle`; their names stay importable from here. Heavy imports (torch, the simulator, the model)
are inside functions.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

# OSC_POS_SCALE and alpha_kl are not used here: importable from here as before the split (home: metrics.py)
from .metrics import OSC_POS_SCALE, alpha_kl, probe_batch, slot_type_mass, swap_cosine  # noqa: F401
from .results import (
    DIAG_COLUMNS,
    SLOT_TYPES,
    SWAP_COLUMNS,
    TRAJ_COLUMNS,
    _done_episodes,
    _done_keys,
    _key,
    append_rows,
    attn_columns,
    rollout_columns,
)
from .sim.settle import EVAL_SETTLE_STEPS, NOOP
from .util import host_id


# ---- seeds ---------------------------------------------------------------------------------------------------
def episode_seed(seed: int, suite: str, task: int, axis: str, level: int, episode: int, salt: str = "") -> int:
    """A 31-bit seed from the episode's identity alone (independent of worker and order)."""
    key = f"{seed}|{suite}|{task}|{axis}|{level}|{episode}|{salt}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:4], "little") & 0x7FFFFFFF


def _sig(x: float, digits: int = 6) -> float:
    """x rounded to `digits` significant digits (CSV-friendly, keeps tiny residuals non-zero)."""
    return float(f"{x:.{digits}g}")


def seed_everything(s: int) -> None:
    import random

    import torch

    random.seed(s)
    np.random.seed(s)
    torch.manual_seed(s)


# ---- one episode -----------------------------------------------------------------------------------------------
SETTLE_STEPS = EVAL_SETTLE_STEPS  # LIBERO's protocol: 10 no-ops before the policy's first frame (sim/settle.py)


def _camera_observables(env) -> list:
    raw = env.raw
    return [ob for name, ob in raw._observables.items()
            if name.endswith(("_image", "_segmentation_instance", "_depth"))]


def _render_off(env) -> None:
    """Stop rendering on env steps (the kit's obs then has no image keys); physics and success are unchanged."""
    for ob in _camera_observables(env):
        ob.set_enabled(False)
    env.cameras = False


def _render_now(env, masks: bool = True) -> dict:
    """Render the current state once and return the full observation (cameras stay off for later steps).
    `masks=False` leaves the segmentation out (the observation then has no 'seg'): for a policy that reads no
    masks after its first frame (`OAWAMPolicy.reads_masks`), the images and depth are the same."""
    for ob in _camera_observables(env):
        ob.set_enabled(masks or not ob.name.endswith("_segmentation_instance"))
    env.cameras = True
    obs = env.observe()  # refresh: one forced update of every observable, one render per camera
    _render_off(env)
    return obs


def run_episode(env, policy, suite: str, task: int, init_state: int, seed: int, max_steps: int,
                intervene=None, record: bool = False, track_ee: bool = False, stop_on_success: bool = True,
                lazy_render: bool = True) -> dict:
    """Roll the policy out once from fixed init state `init_state` until success or `max_steps` steps.

    Returns {success, steps, target_lost, target_attn, frames (if record), ee (T, 3) (if track_ee), info}
    where info is the policy's per-episode record (`policy.episode_info()`).
    `intervene(policy, obs)` runs right after the policy's reset (A2's address swap) and its return value is
    kept as out['intervention']. `stop_on_success=False` runs all `max_steps` steps (equal-length trajectories
    for the swap comparison). `lazy_render`: render the cameras only on the steps whose frames the policy will
    read (`policy.needs_frame`: the T frames before each query), which cuts the simulator's cost ~4x at T=4,
    chunk 16; the physics and the success check are the same as with rendering on. A lazy frame is rendered at the
    end of its step, where robosuite's own camera observable (the demonstrations' frames) samples the scene 2 of
    the step's 25 substeps earlier (4 ms; docs/evaluation.md, "When a frame is taken"). A policy
    that reads no masks after its first frame (the holistic baseline: `policy.reads_masks` False) gets the first
    frame with its segmentation (perception's reset reads the scene from it) and the later ones without.
    """
    lazy = lazy_render and not record and env.cameras
    masks = bool(getattr(policy, "reads_masks", True))
    seed_everything(seed)
    try:  # (a reset that raises, e.g. an init state out of range, leaves the cameras as they were: `finally`)
        if lazy:  # the reset's own observation is not read (the settle steps follow): it renders nothing
            _render_off(env)
        obs = env.reset(init_state=init_state)
        # MuJoCo warm-starts its solver from the previous step's accelerations, which survive a reset inside the
        # same model: clear them so an episode does not depend on the one run before it in this env
        env.sim.data.qacc_warmstart[:] = 0
        # robosuite's gripper model keeps its last command (`current_action`) across resets, so an episode would
        # start from the previous episode's final gripper command: put it back to its state at construction
        for robot in env.raw.robots:
            if hasattr(robot.gripper, "current_action"):
                robot.gripper.current_action = np.zeros_like(robot.gripper.current_action)
        for _ in range(SETTLE_STEPS):
            obs, _, _, _ = env.step(NOOP)
        if lazy:
            obs = _render_now(env)
        obs0 = obs
        policy.reset(obs, suite, task, seed=seed)
        intervention = intervene(policy, obs) if intervene is not None else None
        frames = [obs["agentview_rgb"]] if record and "agentview_rgb" in obs else []
        ee = [np.asarray(obs["state"][:3], dtype=np.float64)]
        success, steps = bool(obs["success"]), 0
        while steps < max_steps and not (success and stop_on_success):
            obs, _, done, _ = env.step(policy.select_action(obs))
            steps += 1
            if lazy and policy.needs_frame(steps):
                obs = _render_now(env, masks=masks)
            success = success or bool(done)
            if record and "agentview_rgb" in obs:
                frames.append(obs["agentview_rgb"])
            ee.append(np.asarray(obs["state"][:3], dtype=np.float64))
    finally:
        if lazy:
            for ob in _camera_observables(env):
                ob.set_enabled(True)
            env.cameras = True
    info = policy.episode_info()
    out = dict(success=success, steps=steps, target_lost=bool(info.get("target_lost", False)),
               target_attn=float(info.get("target_attn", float("nan"))), info=info, intervention=intervention,
               obs0=obs0)
    if record:
        out["frames"] = frames
    if track_ee:
        out["ee"] = np.stack(ee)
    return out


def save_video(frames: Sequence[np.ndarray], path: Path | str, fps: int = 20) -> Path:
    """Write agentview frames as .gif or .mp4 (imageio; mp4 needs imageio-ffmpeg, else a .gif is written)."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"video path '{path}' must end in .gif or .mp4")
    if path.suffix.lower() == ".mp4":
        try:
            imageio.mimsave(path, list(frames), fps=fps)
            return path
        except Exception:  # no ffmpeg plugin: fall back to a gif beside it
            path = path.with_suffix(".gif")
    imageio.mimsave(path, list(frames), duration=1.0 / fps, loop=0)
    return path


# ---- the worker side -------------------------------------------------------------------------------------------
_WORKER: dict = {}


def _policy_for(checkpoint: str, replan: int | None = None, euler_steps: int | None = None,
                noise_pct: int | None = None):
    """The worker's policy for `checkpoint` (loaded once per process); `replan` sets its query interval
    (default: the checkpoint's chunk, the paper's "every 16 steps"), `euler_steps` its action head's Euler
    steps (default: the checkpoint's) and `noise_pct` the scale of its initial noise (default: the checkpoint's
    `flow_noise`, 1 = N(0, I) before the field existed),
    so every job sets all three and none inherits the previous job's."""
    if _WORKER.get("checkpoint") != checkpoint:
        import torch

        from .policy import load_policy

        torch.set_num_threads(1)
        _WORKER["policy"] = load_policy(checkpoint)
        _WORKER["checkpoint"] = checkpoint
    policy = _WORKER["policy"]
    k = int(replan or policy.cfg.chunk)
    if not 1 <= k <= policy.cfg.chunk:
        raise ValueError(f"replan must be in 1..{policy.cfg.chunk} (the chunk length), got {replan}")
    policy.replan = k
    policy.euler_steps = int(euler_steps or policy.cfg.euler_steps)
    policy.noise_scale = float(policy.cfg.flow_noise) if noise_pct is None else int(noise_pct) / 100.0
    return policy


def _make_env(suite: str, task: int, cfg, axis: str, level: int, seed: int, mesh_grid_mm: int | None = None):
    from .sim.env import LiberoEnv

    # the policy reads agentview RGB + masks, not the wrist view; mesh_grid_mm: a render-cost study (None: the cfg's)
    env = LiberoEnv(suite, task, cfg, wrist=False, mesh_grid_mm=mesh_grid_mm)
    if axis != "none":
        from .sim import perturb

        perturb.apply(env, axis, level, seed)
    return env


def _run_job(job: dict) -> Iterator[dict]:
    """One (checkpoint, suite, task, axis, level, seed) cell: build its env once (perturbed with the run seed,
    sim.perturb.apply before any reset), run its episodes, yield each one's row as soon as it ends."""
    import torch

    torch.set_num_threads(1)
    policy = _policy_for(job["checkpoint"], job.get("replan"), job.get("euler_steps"), job.get("noise_pct"))
    if job.get("liberoplus"):  # one of LIBERO-plus's own task files (evaluate_liberoplus.py): its env and init state
        from .sim import liberoplus

        env, _ = liberoplus.episode_env(job["liberoplus"], job["suite"], job["episodes"][0][1], policy.cfg,
                                        seed=job["seed"], wrist=False, mesh_grid_mm=job.get("mesh_grid_mm"))
    else:
        env = _make_env(job["suite"], job["task"], policy.cfg, job["axis"], job["level"], job["seed"],
                        job.get("mesh_grid_mm"))
    starts = job.get("starts")  # the training demos' initial states (init_from="demos"), else None
    try:
        for i, (seed, ep) in enumerate(job["episodes"]):
            s = episode_seed(seed, job["suite"], job["task"], job["axis"], job["level"], ep)
            t0 = time.time()
            init = starts[ep % job["n_init"]] if starts is not None else ep % job["n_init"]
            r = run_episode(env, policy, job["suite"], job["task"], init, s, job["max_steps"],
                            record=bool(job.get("video")) and i == 0)
            if r.get("frames"):
                save_video(r["frames"], job["video"])
            yield dict(checkpoint=job["checkpoint_name"], variant=policy.variant, suite=job["suite"],
                       task=job["task"], axis=job.get("row_axis", job["axis"]), level=job["level"],
                       seed=seed, episode=ep,
                       success=r["success"], steps=r["steps"], preset=policy.cfg.name,
                       init_state=ep % job["n_init"], target_lost=r["target_lost"],
                       target_attn=_sig(r["target_attn"], 4), wall_s=round(time.time() - t0, 2),
                       weights_sha256=job.get("weights_sha256", ""), host=host_id(),
                       **job.get("row_extra", {}))
    finally:
        env.close()


def demo_init_states(preset: str, suite: str, task: int) -> list:
    """The recorded initial MuJoCo states (flat arrays) of the preset's demonstrations of `task`, in demo
    order: the states a policy trained on those demos has seen (the overfit check). A preset that reads another's
    demos (`demo_preset`, lite4) gives that preset's."""
    from .config import demo_source, get_config
    from .data import _demo_keys, _open
    from .paths import demos_dir
    from .sim.env import resolve_task

    preset = demo_source(get_config(preset))
    _, name = resolve_task(suite, task)
    path = demos_dir(preset, suite) / f"{name}_demo.hdf5"
    if not path.exists():
        raise FileNotFoundError(f"init_from='demos': no demonstrations of task {task} at '{path}' "
                                f"(oawam demos --preset {preset} --suite {suite})")
    with _open(path) as f:  # the demo reader's open and demo order (demo_0, demo_1, ..., demo_10)
        return [np.asarray(f["data"][k].attrs["init_state"], dtype=np.float64) for k in _demo_keys(f, path)]


def _spawn_pool(workers: int, queue=None):
    import multiprocessing as mp

    return mp.get_context("spawn").Pool(workers, initializer=_worker_queue, initargs=(queue,))


_QUEUE: list = [None]  # in a pool worker: the parent's queue that takes each episode's rows as it ends


def _worker_queue(queue) -> None:
    _QUEUE[0] = queue


def _call_job(job: dict) -> int:
    """Run a job in a pool worker: send each episode's rows to the parent the moment they exist (so an
    interrupted evaluation keeps every finished episode) and return how many rows were sent."""
    n = 0
    for row in job["fn"](job):
        _QUEUE[0].put([row])
        n += 1
    return n


def _run_jobs(jobs: list[dict], workers: int, n_episodes: int, desc: str, on_rows) -> None:
    """Run jobs in-process (workers=1) or over a spawn pool, calling on_rows(rows) with each episode's rows as
    that episode ends (a job function yields one row per episode). A job that raises stops the run after the
    rows that arrived before it were handed over, then the error propagates."""
    import multiprocessing as mp
    import queue as queue_mod

    from tqdm.auto import tqdm

    bar = tqdm(total=n_episodes, desc=desc, unit="ep", leave=True, disable=os.environ.get("OAWAM_NO_TQDM") == "1")

    def got(rows):
        on_rows(rows)
        bar.update(len(rows))
        bar.set_postfix(success=f"{_BAR['k']}/{_BAR['n']}")

    try:
        if workers <= 1 or len(jobs) <= 1:
            for j in jobs:
                for row in j["fn"](j):
                    got([row])
            return
        q = mp.get_context("spawn").Queue()
        with _spawn_pool(min(workers, len(jobs)), q) as pool:
            results = pool.imap_unordered(_call_job, jobs)
            sent = received = finished = 0
            try:
                while finished < len(jobs):
                    try:
                        rows = q.get(timeout=0.2)
                    except queue_mod.Empty:
                        try:
                            sent += results.next(timeout=0.05)
                            finished += 1
                        except mp.TimeoutError:
                            pass
                        continue
                    got(rows)
                    received += len(rows)
            except BaseException:
                while True:  # keep what the other workers already sent, then stop
                    try:
                        got(q.get(timeout=0.5))
                    except queue_mod.Empty:
                        break
                raise
            while received < sent:  # every job ended: the last rows may still be in the queue's pipe
                try:
                    rows = q.get(timeout=60)
                except queue_mod.Empty:
                    raise RuntimeError(f"{desc}: the workers sent {sent} rows, {received} arrived") from None
                got(rows)
                received += len(rows)
    finally:
        bar.close()


_BAR = {"k": 0, "n": 0}


def _split(items: list, parts: int) -> list[list]:
    parts = max(1, min(parts, len(items)))
    return [items[i::parts] for i in range(parts)]


def _checkpoint_name(checkpoint: Path | str) -> str:
    """The checkpoint as written in the CSV: relative to the repo when inside it."""
    from .paths import REPO

    p = Path(checkpoint).resolve()
    try:
        return str(p.relative_to(REPO))
    except ValueError:
        return str(p)


def _check_axis(axis: str, levels: list[int] | None) -> list[int]:
    if axis == "none":
        if levels not in (None, [], [0]):
            raise ValueError(f"--levels {levels} given with axis 'none': unperturbed rollouts have only level 0")
        return [0]
    from .sim import perturb

    if axis not in perturb.AXES:
        from .util import did_you_mean

        raise ValueError(f"unknown axis '{axis}'.{did_you_mean(axis, perturb.AXES)} "
                         f"Valid: ['none'] + {list(perturb.AXES)}")
    valid = list(perturb.LEVELS[axis])
    if levels is None:
        return valid
    bad = [lv for lv in levels if lv not in valid]
    if bad:
        raise ValueError(f"levels {bad} not defined for axis '{axis}': valid levels {valid}")
    return list(levels)


# ---- the public entry points -------------------------------------------------------------------------------------
def _check_run(meta: dict, suite: str, episodes: int, tasks) -> list[int]:
    """Validate a run's suite and episode count; its task ids (default: the first k tasks the checkpoint was
    trained on, k = its recorded tasks_per_suite)."""
    from .checkpoint import config_from_meta
    from .config import SUITES
    from .sim.env import task_names

    if suite not in SUITES:
        raise ValueError(f"unknown suite '{suite}'; valid: {list(SUITES)}")
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    cfg = config_from_meta(meta, warn=False)  # the policy's load warns about drift
    n_tasks = len(task_names(suite))
    tasks = list(range(min(cfg.tasks_per_suite, n_tasks))) if tasks is None else list(tasks)
    bad = [t for t in tasks if not 0 <= t < n_tasks]
    if bad:
        raise ValueError(f"tasks {bad} out of range for {suite}: valid 0..{n_tasks - 1}")
    return tasks


def _study_tag(name: str, tag: str, value: int | None, default: int, upper: int | None, valid: str, axis: str,
               init_from: str, lower: int = 1) -> str:
    """'<tag><value>' (the row axis of an inference-setting study) where `value` differs from the checkpoint's
    `default`, else ''. Refuses a value outside `lower`..`upper` (None: no bound) and a study on a perturbed axis
    or from the demos' init states."""
    if value is None or int(value) == default:
        return ""
    if not (int(value) >= lower and (upper is None or int(value) <= upper)):
        raise ValueError(f"{name} must be {valid}, got {value}")
    if axis != "none" or init_from != "fixed":
        raise ValueError(f"{name} other than the checkpoint's runs unperturbed episodes from LIBERO's fixed "
                         f"init states only (axis 'none', init_from 'fixed')")
    return f"{tag}{int(value)}"


def evaluate(checkpoint: Path | str, suite: str, axis: str = "none", levels: list[int] | None = None,
             episodes: int = 10, seeds: Sequence[int] = (0,), tasks: Sequence[int] | None = None, workers: int = 1,
             out_csv: Path | str = Path("data/results/eval.csv"), video: Path | str | None = None,
             max_steps: int | None = None, init_from: str = "fixed", replan: int | None = None,
             euler_steps: int | None = None, mesh_grid_mm: int | None = None, noise_pct: int | None = None):
    """Closed-loop rollouts of `checkpoint` on `suite`; appends one row per episode to `out_csv`.

    For each task (default: the first `cfg.tasks_per_suite` tasks of the suite, those the preset trains on),
    each level of `axis` (default: all of `sim.perturb.LEVELS[axis]`; axis 'none' = unperturbed) and each seed,
    episodes 0..episodes-1 start from LIBERO's fixed init states 0..episodes-1 (mod 50) and run until the
    env's success check or the suite's step limit (`config.SUITE_MAX_STEPS`, or `max_steps`).
    Returns the new rows as a DataFrame (also appended to `out_csv`, written as each cell finishes).
    `init_from="demos"` (the overfit check of docs/training.md) starts episode e instead from the recorded
    initial MuJoCo state of training demonstration e of the task (the preset's demo file); its rows carry
    axis `demo_init` so that no table mixes them with the LIBERO protocol's rows. `replan` queries the model
    every `replan` steps instead of every `cfg.chunk` (an inference-setting study, unperturbed episodes only);
    rows with a `replan` other than the chunk carry axis `replan<k>`, again kept out of every table; likewise
    `euler_steps` (the action head's Euler steps, default `cfg.euler_steps` = 4): axis `euler<k>`; and
    `mesh_grid_mm` (render the visual meshes on a grid of k mm, `sim.env.simplify_visual_meshes`, default the
    checkpoint's `mesh_grid_mm`, 0 = LIBERO's meshes): axis `mesh<k>`; and `noise_pct` (the action head's
    initial noise A^0 ~ N(0, (k/100)^2 I); default the checkpoint's `flow_noise`: 1, the paper's N(0, I), in every
    preset and for the checkpoints trained before the field existed; 0: the Euler integration starts from A^0 = 0
    and the policy is deterministic): axis `noise<k>`.
    """
    if init_from not in ("fixed", "demos"):
        raise ValueError(f"init_from must be 'fixed' (LIBERO's init states) or 'demos', got '{init_from}'")
    if init_from == "demos" and axis != "none":
        raise ValueError("init_from='demos' runs unperturbed episodes only (axis 'none')")
    import pandas as pd

    from .checkpoint import read_meta, resolve
    from .config import BEFORE_FIELD_EXISTED, SUITE_MAX_STEPS, get_config

    folder = resolve(checkpoint)
    meta = read_meta(folder)
    seeds = list(seeds) or [0]
    levels = _check_axis(axis, list(levels) if levels is not None else None)
    from .sim.env import fixed_init_states

    tasks = _check_run(meta, suite, episodes, tasks)
    limit = int(max_steps or SUITE_MAX_STEPS[suite])
    name = _checkpoint_name(folder)
    sha = meta.get("weights_sha256", "")
    row_axis = "demo_init" if init_from == "demos" else axis
    recorded, preset_cfg = meta.get("config") or {}, get_config(meta["preset"])
    chunk = int(recorded.get("chunk", preset_cfg.chunk))
    n_euler = int(recorded.get("euler_steps", preset_cfg.euler_steps))
    tags = [t for t in (
        _study_tag("replan", "replan", replan, chunk, chunk, f"in 1..{chunk} (the checkpoint's chunk length)",
                   axis, init_from),
        _study_tag("euler_steps", "euler", euler_steps, n_euler, None, "a positive int", axis, init_from),
        _study_tag("mesh_grid_mm", "mesh", mesh_grid_mm, int(recorded.get("mesh_grid_mm", 0)), None,
                   "a positive int (mm)", axis, init_from),
        _study_tag("noise_pct", "noise", noise_pct,
                   round(100 * float(recorded.get("flow_noise", BEFORE_FIELD_EXISTED["flow_noise"]))), 100,
                   "in 0..100 (percent of the paper's N(0, I) scale)", axis, init_from, lower=0)) if t]
    if tags:
        row_axis = "_".join(tags)
    done = _done_episodes(out_csv, sha)
    jobs, n_todo = [], 0
    for t in tasks:
        starts = demo_init_states(meta["preset"], suite, t) if init_from == "demos" else None
        n_init = len(starts) if starts is not None else len(fixed_init_states(suite, t))
        for lv in levels:
            for s in seeds:  # a perturbed env is built per (level, seed): apply() happens once, before reset
                eps = [(s, e) for e in range(episodes) if (suite, t, row_axis, lv, s, e) not in done]
                if not eps:
                    continue
                n_todo += len(eps)
                n_parts = max(1, workers // max(1, len(tasks) * len(levels) * len(seeds)))
                for part in _split(eps, n_parts):
                    jobs.append(dict(fn=_run_job, checkpoint=str(folder), checkpoint_name=name, suite=suite,
                                     task=t, axis=axis, level=lv, seed=s, episodes=part, n_init=n_init,
                                     max_steps=limit, video=None, weights_sha256=sha, starts=starts,
                                     row_axis=row_axis, replan=replan, euler_steps=euler_steps, noise_pct=noise_pct,
                                     mesh_grid_mm=mesh_grid_mm))
    n_all = len(tasks) * len(levels) * len(seeds) * episodes
    if n_todo < n_all:
        print(f"[eval] {n_all - n_todo} of {n_all} episodes of these weights are already in {out_csv}: "
              f"running the other {n_todo}")
    if video and jobs:
        jobs[0]["video"] = str(video)
    out_rows: list[dict] = []
    _BAR.update(k=0, n=0)

    columns = rollout_columns(out_csv)  # with the host, unless out_csv was written before rows recorded it

    def on_rows(rows):
        append_rows(out_csv, rows, columns)
        out_rows.extend(rows)
        _BAR["k"] += sum(bool(r["success"]) for r in rows)
        _BAR["n"] += len(rows)

    _run_jobs(jobs, workers, n_todo, f"eval {meta['variant']} {suite} {axis}", on_rows)
    df = pd.DataFrame(out_rows, columns=list(rollout_columns(None)))
    return df.sort_values(["task", "level", "seed", "episode"]).reset_index(drop=True)


# ---- A2: swap binding ---------------------------------------------------------------------------------------
def _swap_job(job: dict) -> Iterator[dict]:
    """One (task) cell of swap binding: per episode an unswapped and a swapped rollout of `horizon` steps; yields
    each episode's row (its end-effector paths under `_traj` when traj_csv is set) as soon as it ends."""
    import torch

    torch.set_num_threads(1)
    policy = _policy_for(job["checkpoint"])
    env = _make_env(job["suite"], job["task"], policy.cfg, "none", 0, 0)
    try:
        for seed, ep in job["episodes"]:
            s = episode_seed(seed, job["suite"], job["task"], "swap", 0, ep)
            init = ep % job["n_init"]
            base = run_episode(env, policy, job["suite"], job["task"], init, s, job["horizon"], track_ee=True,
                               stop_on_success=False)
            names = list(policy.perception.slot_names)
            i = int(policy.perception.role_target[0])
            j = policy.swap_partner(s)
            if j < 1:
                continue  # a scene with a single object has nothing to swap with
            sw = run_episode(env, policy, job["suite"], job["task"], init, s, job["horizon"], track_ee=True,
                             stop_on_success=False, intervene=lambda pol, _obs, j=j: pol.swap_target(j))
            poses = base["obs0"]["object_poses"]
            cos, rn, dn = swap_cosine(base["ee"], sw["ee"], poses[names[i]][:3], poses[names[j]][:3])
            ident = dict(checkpoint=job["checkpoint_name"], variant=policy.variant, suite=job["suite"],
                         task=job["task"], seed=seed, episode=ep)
            row = dict(ident, preset=policy.cfg.name, init_state=init, target_slot=i, swap_slot=j,
                       target_name=names[i], swap_name=names[j], intervention=sw["intervention"],
                       horizon=job["horizon"], cosine=_sig(cos), residual_norm=_sig(rn),
                       disp_norm=_sig(dn), weights_sha256=job["weights_sha256"], host=host_id())
            traj = []
            if job.get("traj_csv"):
                for cond, ee in (("orig", base["ee"]), ("swap", sw["ee"])):
                    traj += [dict(ident, condition=cond, t=t, x=x, y=y, z=z) for t, (x, y, z) in enumerate(ee)]
                for cond, name in (("target", names[i]), ("swap_object", names[j])):
                    x, y, z = poses[name][:3]
                    traj.append(dict(ident, condition=cond, t=-1, x=x, y=y, z=z))
            yield dict(row, _traj=traj)
    finally:
        env.close()


def swap_binding(checkpoint: Path | str, suite: str = "libero_object", episodes: int = 4, seeds: Sequence[int] = (0,),
                 tasks: Sequence[int] | None = None, horizon: int = 64, workers: int = 1,
                 out_csv: Path | str = Path("data/results/swap_binding.csv"),
                 traj_csv: Path | str | None = Path("data/results/swap_trajectories.csv")):
    """A2 swap binding of `checkpoint`: one row per episode (columns `results.SWAP_COLUMNS`) appended to
    `out_csv`, and the end-effector paths of both rollouts to `traj_csv` (for the top-down plot).

    Each episode: fixed init state e, seed s; rollout 1 as is, rollout 2 with the target slot's address
    swapped with a distractor's (drawn with s; the reference if there is none) right after reset; both run
    `horizon` steps (no early stop, so the trajectories align step by step)."""
    return _cells(checkpoint, suite, episodes, seeds, tasks, workers, _swap_job, dict(horizon=int(horizon),
                  traj_csv=str(traj_csv) if traj_csv else None), out_csv, SWAP_COLUMNS, "swap binding",
                  extra_out=(traj_csv, TRAJ_COLUMNS))


# ---- App. I diagnostics -------------------------------------------------------------------------------------
def _diag_job(job: dict) -> Iterator[dict]:
    """One (task, level) cell of the App. I diagnostics; yields each episode's row as soon as it ends."""
    import torch

    torch.set_num_threads(1)
    policy = _policy_for(job["checkpoint"])
    cfg = policy.cfg
    donor = None
    env = _make_env(job["suite"], job["task"], cfg, job["axis"], job["level"], job["seed"])
    try:
        for seed, ep in job["episodes"]:
            s = episode_seed(seed, job["suite"], job["task"], job["axis"], job["level"], ep, salt="diag")
            run_episode(env, policy, job["suite"], job["task"], ep % job["n_init"], s, job["horizon"])
            recs = [r for r in policy.records if "alpha" in r]
            probes = [probe_batch(policy.model, r["batch"], donor, policy.unnormalize, s + q)
                      for q, r in enumerate(policy.records)]
            mass = [slot_type_mass(r["alpha"], r["batch"]["slot_valid"][0].numpy(), r["role_target"][0],
                                   r["role_target"][1]) for r in recs]
            row = dict(checkpoint=job["checkpoint_name"], variant=policy.variant, preset=cfg.name, suite=job["suite"],
                       task=job["task"], axis=job["axis"], level=job["level"], seed=seed, episode=ep,
                       queries=len(policy.records), weights_sha256=job["weights_sha256"], host=host_id(),
                       target_attn=round(policy.episode_info()["target_attn"], 5),
                       **{k: round(float(np.nanmean([p[k] for p in probes])), 6)
                          if any(p[k] == p[k] for p in probes) else float("nan")
                          for k in ("perm_kl", "action_l2", "insertion_drift")})
            m = np.mean(mass, 0) if mass else np.full((cfg.n_roles, len(SLOT_TYPES)), np.nan)
            for r in range(cfg.n_roles):
                for k, st in enumerate(SLOT_TYPES):
                    row[f"attn_r{r}_{st}"] = round(float(m[r, k]), 5) if r < m.shape[0] else float("nan")
            if policy.records:
                donor = policy.records[0]["batch"]  # the next episode inserts a distractor of this one
            yield row
    finally:
        env.close()


def diagnostics(checkpoint: Path | str, suite: str = "libero_object", axis: str = "none",
                levels: Sequence[int] | None = None, episodes: int = 4, seeds: Sequence[int] = (0,),
                tasks: Sequence[int] | None = None, horizon: int = 64, workers: int = 1,
                out_csv: Path | str = Path("data/results/diagnostics.csv")):
    """App. I diagnostics of `checkpoint`: closed-loop episodes of `horizon` steps; at every model query the
    batch is probed (`metrics.probe_batch`); one row per episode (means over its queries) appended to `out_csv`."""
    from .checkpoint import config_from_meta, read_meta, resolve

    meta = read_meta(resolve(checkpoint))
    n_roles = config_from_meta(meta, warn=False).n_roles
    levels = _check_axis(axis, list(levels) if levels is not None else None)
    return _cells(checkpoint, suite, episodes, seeds, tasks, workers, _diag_job, dict(horizon=int(horizon), axis=axis),
                  out_csv, DIAG_COLUMNS + attn_columns(n_roles), "diagnostics", levels=levels)


def _cells(checkpoint, suite, episodes, seeds, tasks, workers, fn, extra: dict, out_csv, columns, desc: str,
           levels: Sequence[int] = (0,), extra_out: tuple | None = None):
    """Shared driver of swap_binding / diagnostics: one job per (task, level), rows appended as episodes end."""
    import pandas as pd

    from .checkpoint import read_meta, resolve
    from .sim.env import fixed_init_states

    folder = resolve(checkpoint)
    meta = read_meta(folder)
    tasks = _check_run(meta, suite, episodes, tasks)
    sha = meta.get("weights_sha256", "")
    key = ("suite", "task", "axis", "level", "seed", "episode") if "axis" in columns else ("suite", "task", "seed", "episode")
    columns = rollout_columns(out_csv, columns)  # with the host, unless out_csv was written before rows recorded it
    done = _done_keys(out_csv, sha, columns, key)  # an interrupted run resumes: episodes of these weights are skipped
    axis = extra.get("axis", "none")
    jobs = []
    for t in tasks:
        for lv in levels:
            for s in list(seeds) or [0]:
                ident = dict(suite=suite, task=t, axis=axis, level=lv, seed=s)
                eps = [(s, e) for e in range(episodes) if _key(ident, e, key) not in done]
                if eps:
                    jobs.append(dict(extra, fn=fn, checkpoint=str(folder), checkpoint_name=_checkpoint_name(folder),
                                     suite=suite, task=t, level=lv, axis=axis, n_init=len(fixed_init_states(suite, t)),
                                     seed=s, episodes=eps, weights_sha256=sha))
    n_all = len(tasks) * len(levels) * len(list(seeds) or [0]) * episodes
    n_todo = sum(len(j["episodes"]) for j in jobs)
    if n_todo < n_all:
        print(f"[{desc}] {n_all - n_todo} of {n_all} episodes of these weights are already in {out_csv}: "
              f"running the other {n_todo}")
    got: list[dict] = []

    def on_rows(rows):
        traj = [x for r in rows for x in r.pop("_traj", [])]
        if traj and extra_out and extra_out[0]:
            append_rows(extra_out[0], traj, extra_out[1])
        if rows:
            append_rows(out_csv, rows, columns)
        got.extend(rows)
        _BAR["n"] += len(rows)

    _BAR.update(k=0, n=0)
    _run_jobs(jobs, workers, n_todo, f"{desc} {meta['variant']}", on_rows)
    return pd.DataFrame(got, columns=list(columns))
