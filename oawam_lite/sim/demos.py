"""Demonstrations from the scripted expert, in LIBERO's hdf5 layout (docs/design.md §4; paper App. B).

`generate_suite(cfg, suite, per_task)` writes one `<task_name>_demo.hdf5` per task, each
demo sampled from the task's initial-state distribution with a seeded numpy RNG (never
LIBERO's fixed evaluation init states). A failed expert episode is retried with the next
seed; the count of failures is stored in the file's attributes (`expert_failures`).

Resuming: each finished demo is first written atomically to
`<out_dir>/.parts/<task_name>/demo_###.hdf5`; the task file is assembled from the parts
(again atomically) when all `per_task` exist, then the parts are removed. An interrupted
run therefore loses at most the episode it was recording; rerunning skips finished task
files and reuses finished parts. Asking for more demos than a finished task file holds extends it: the
file's demos are kept first, the new ones continue its seeds, and the longer file replaces it only when
whole.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from ..config import SUITE_MAX_STEPS, Config, demo_source
from ..data import DatasetError, merge_demo_files, num_demos, read_demo, write_demo_file
from .env import LiberoEnv, resolve_task, task_names
from .expert import ExpertParams, run_episode


def episode_seed(seed: int, task_id: int, k: int) -> int:
    """The k-th candidate seed of a task; disjoint from `success_table`'s 10_000+ range for k < 1000."""
    return 100_000 * (seed + 1) + 1_000 * task_id + k


class Recorder:
    """Collects one episode's frames in LIBERO's layout (plus masks and object poses)."""

    def __init__(self, env: LiberoEnv) -> None:
        self.env = env
        self.names = list(env.object_names)
        self.rows: dict[str, list] = {k: [] for k in (
            "actions", "states", "robot_states", "agentview_rgb", "eye_in_hand_rgb", "ee_states",
            "gripper_states", "joint_states", "agentview_seg", "object_poses")}

    def __call__(self, obs: dict, action: np.ndarray) -> None:
        rs = obs["robot"]
        r = self.rows
        r["actions"].append(np.asarray(action, np.float64))
        r["states"].append(self.env.get_flat_state())
        r["robot_states"].append(np.concatenate([rs["gripper"], rs["ee_pos"], rs["ee_quat_xyzw"]]))
        r["agentview_rgb"].append(obs["agentview_rgb"])
        r["eye_in_hand_rgb"].append(obs["eye_in_hand_rgb"])
        r["ee_states"].append(np.concatenate([rs["ee_pos"], rs["ee_ori"]]))
        r["gripper_states"].append(rs["gripper"])
        r["joint_states"].append(rs["joints"])
        r["agentview_seg"].append(obs["seg"])
        r["object_poses"].append(np.stack([obs["object_poses"][n] for n in self.names]))

    def episode(self, attrs: dict) -> dict:
        r = {k: np.stack(v) for k, v in self.rows.items()}
        n = len(r["actions"])
        rewards = np.zeros(n, np.uint8)
        rewards[-1] = 1
        obs_keys = ("agentview_rgb", "eye_in_hand_rgb", "ee_states", "gripper_states", "joint_states",
                    "agentview_seg", "object_poses")
        return dict(actions=r["actions"], states=r["states"], robot_states=r["robot_states"], rewards=rewards,
                    dones=rewards.copy(), obs={k: r[k] for k in obs_keys},
                    attrs=dict(attrs, object_names=self.names, seg_names=list(self.env.seg_names)))


def demo_step_cap(cfg: Config, suite: str) -> int:
    """Steps a demonstration may take before the expert's episode counts as failed: the preset's `demo_max_steps`,
    raised to the suite's evaluation limit where that is longer (libero_10: 520, where the expert's successful
    episodes reach 400 and more: task 9 up to 408 steps with the preset's DART noise, refused at 400;
    libero_object, libero_goal and libero_spatial keep 400, so their demo sets do not change)."""
    return max(cfg.demo_max_steps, SUITE_MAX_STEPS.get(suite, 0))


def file_attributes(env: LiberoEnv, cfg: Config) -> dict:
    """`data` attributes as LIBERO writes them (env_args, problem_info, bddl...) plus the kit's own."""
    raw = env._env
    kwargs = {k: v for k, v in env.env_kwargs().items() if k != "bddl_file_name"}
    return dict(
        env_name=type(raw.env).__name__,
        env_args=dict(type=1, env_name=type(raw.env).__name__, problem_name=raw.problem_name,
                      bddl_file=str(env.bddl_file), env_kwargs=kwargs),
        problem_info=dict(problem_name=raw.problem_name, domain_name=raw.domain_name,
                          language_instruction=env.instruction),
        bddl_file_name=str(env.bddl_file), bddl_file_content=Path(env.bddl_file).read_text(),
        macros_image_convention="upright",  # the kit stores frames upright; LIBERO's own files say "opengl"
        suite=env.suite, task_name=env.task_name, task_id=env.task_id, instruction=env.instruction,
        preset=demo_source(cfg), camera_size=env.camera_size, fast_render=env.fast_render,
        expert_site_sizes=ExpertParams().site_sizes,  # how the expert read region extents (expert.ExpertParams)
        demo_step_cap=demo_step_cap(cfg, env.suite),  # an expert episode longer than this was not kept
    )


def _check_site_sizes(path: Path) -> None:
    """Refuse a task file whose demos the expert made with another `site_sizes` than today's (a file without the
    attribute was written before it existed, with "model": robosuite's shrunk sites under the cameras)."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            made = f["data"].attrs.get("expert_site_sizes", "model")
    except (OSError, KeyError):
        return  # not readable: the checks below say so
    made = made.decode() if isinstance(made, bytes) else str(made)
    want = ExpertParams().site_sizes
    if made != want:
        raise DatasetError(path, "data.attrs['expert_site_sizes']",
                           f"is {made!r}, but today's expert reads region sizes as {want!r} (sim/expert.py "
                           "ExpertParams.site_sizes): these demos are another data set; delete the file to regenerate")


def _valid_file(path: Path, per_task: int) -> bool:
    try:
        n = num_demos(path)
        return n >= per_task and all(read_demo(path, i) is not None for i in (0, n - 1))
    except DatasetError:
        return False


def _file_contents(path: Path) -> tuple[dict, list[tuple[tuple[Path, int], dict]]]:
    """A task file's `data` attributes and ((file, i), demo attributes) of each of its demos, in order."""
    import h5py

    n = num_demos(path)
    with h5py.File(path, "r") as f:
        return dict(f["data"].attrs), [((path, i), dict(f[f"data/demo_{i}"].attrs)) for i in range(n)]


def _part_seeds(parts_dir: Path) -> list[tuple[Path, dict]]:
    """Finished parts (readable) with their attributes; unreadable leftovers are removed."""
    import h5py

    out = []
    for p in sorted(parts_dir.glob("demo_*.hdf5")):
        try:
            read_demo(p, 0)
            with h5py.File(p, "r") as f:
                out.append((p, dict(f["data/demo_0"].attrs)))
        except (DatasetError, OSError, KeyError):
            p.unlink(missing_ok=True)
    return out


def _already_there(progress, n: int) -> None:
    """Take demos that exist already out of the bar's total, so that its rate and time left are those of the
    demos still to make (counted as done, they arrived in no time and made the estimate far too short)."""
    if progress is not None and n:
        progress.total -= n
        progress.refresh()


def generate_task(cfg: Config, suite: str, task: int, per_task: int, out_dir: Path, seed: int = 0,
                  env: LiberoEnv | None = None, progress=None) -> Path:
    """Write `<task_name>_demo.hdf5` with `per_task` successful expert demos (resumable).

    A file that exists with fewer demos (same preset and seed) is extended: its demos stay first, unchanged,
    and the new ones continue its seed sequence, so the first k demos of a task are the same whatever
    `per_task` was asked for (what `train_demos` relies on)."""
    tid, name = resolve_task(suite, task)
    final = out_dir / f"{name}_demo.hdf5"
    kept: list[tuple[tuple[Path, int], dict]] = []  # demos of an existing, smaller task file: kept first, as they are
    kept_failures = 0
    if final.exists():
        _check_site_sizes(final)
        if _valid_file(final, per_task):
            _already_there(progress, per_task)
            return final
        if not _valid_file(final, 1):
            raise DatasetError(final, "<file>", "exists but is not a readable demo file; delete it to regenerate")
        file_attrs, kept = _file_contents(final)
        base = file_attrs.get("seed_base")
        if base is None or int(base) != seed:
            raise DatasetError(final, "data.attrs['seed_base']", f"is {base}, not this run's seed {seed}: extending "
                                                                 "the file would mix two seed ranges")
        made_for = file_attrs.get("preset")
        if made_for != demo_source(cfg):
            raise DatasetError(final, "data.attrs['preset']", f"is {made_for!r}, not {demo_source(cfg)!r}: a task file is "
                                                              "extended only with demos of its own preset")
        kept_failures = int(file_attrs.get("expert_failures", 0))
    parts_dir = out_dir / ".parts" / name
    parts_dir.mkdir(parents=True, exist_ok=True)
    done = kept + _part_seeds(parts_dir)
    _already_there(progress, min(len(done), per_task))
    k = 1 + max([int(a["seed"]) - episode_seed(seed, tid, 0) for _, a in done], default=-1)
    failures = kept_failures + sum(int(a.get("failures_before", 0)) for _, a in done[len(kept):])
    own_env = env is None
    # demonstrations are the data: always LIBERO's meshes (mesh_grid_mm is a cost setting of closed-loop rollouts)
    env = env or LiberoEnv(suite, tid, cfg, cameras=True, mesh_grid_mm=0.0)
    try:
        attrs = file_attributes(env, cfg)
        fails_here = 0
        while len(done) < per_task:
            if k >= 1000:
                raise RuntimeError(f"{name}: the expert failed {failures} times before {per_task} successes")
            s = episode_seed(seed, tid, k)
            k += 1
            rec = Recorder(env)
            r = run_episode(env, seed=s, max_steps=demo_step_cap(cfg, suite), record=rec, noise=cfg.demo_noise)
            if not r["success"] or not rec.rows["actions"]:
                failures += 1
                fails_here += 1
                continue
            ep = rec.episode(dict(seed=s, failures_before=fails_here, init_state=rec.rows["states"][0],
                                  demo_noise=cfg.demo_noise))
            part = write_demo_file(parts_dir / f"demo_{len(done):03d}.hdf5", [ep], attrs)
            done.append((part, ep["attrs"]))
            fails_here = 0
            if progress is not None:
                progress.update(1)
        attrs = dict(attrs, expert_failures=failures, seeds=[int(a["seed"]) for _, a in done[:per_task]],
                     seed_base=seed)
        merge_demo_files([p for p, _ in done[:per_task]], final, attrs)
        shutil.rmtree(parts_dir, ignore_errors=True)
        try:
            (out_dir / ".parts").rmdir()
        except OSError:
            pass
    finally:
        if own_env:
            env.close()
    return final


def generate_suite(cfg: Config, suite: str, per_task: int, tasks=None, out_dir: Path | None = None,
                   seed: int = 0) -> list[Path]:
    """Scripted-expert demos of `suite` (tasks default: the preset's first `tasks_per_suite`).

    Returns the task files. Prints the time and size of what was written.
    """
    from tqdm.auto import tqdm

    from ..paths import demos_dir

    names = task_names(suite)
    if per_task <= 0:
        raise ValueError(f"per_task must be a positive int, got {per_task}")
    ids = list(range(min(cfg.tasks_per_suite, len(names)))) if tasks is None else [resolve_task(suite, t)[0]
                                                                                  for t in tasks]
    out_dir = Path(out_dir) if out_dir is not None else demos_dir(demo_source(cfg), suite)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    paths = []
    with tqdm(total=per_task * len(ids), desc=f"demos {suite} (to make)", unit="demo") as bar:
        for tid in ids:
            paths.append(generate_task(cfg, suite, tid, per_task, out_dir, seed=seed, progress=bar))
    size = sum(p.stat().st_size for p in paths)
    summary = dict(suite=suite, preset=demo_source(cfg), tasks=ids, per_task=per_task, files=len(paths),
                   seconds=round(time.time() - t0, 1), megabytes=round(size / 2**20, 2))
    print("demos:", json.dumps(summary))
    return paths
