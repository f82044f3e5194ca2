"""Demonstrations on disk: LIBERO's hdf5 layout, written atomically, read with validation.

The paper trains on LIBERO demonstrations (§4, App. B); the kit writes its own with the
scripted expert (docs/design.md §4) in LIBERO's layout, so LIBERO's human demos load through
the same reader. One file per task, `<task_name>_demo.hdf5`:

    data/                       attrs: env_name, env_args (JSON), problem_info (JSON), bddl_file_name,
                                       bddl_file_content, macros_image_convention, num_demos, total,
                                       + kit attrs: suite, task_name, task_id, instruction, preset
      demo_i/                   attrs: num_samples, seed, init_state, object_names (JSON), seg_names (JSON)
        actions        (N, 7)        float64  OSC_POSE delta actions
        states         (N, D)        float64  flattened MuJoCo state [time, qpos, qvel]
        robot_states   (N, 9)        float64  gripper qpos (2) + ee pos (3) + ee quat xyzw (4)
        rewards        (N,)          uint8
        dones          (N,)          uint8    1 at the last step
        obs/
          agentview_rgb    (N, C, C, 3) uint8   (upright here; LIBERO's own files are "opengl":
          eye_in_hand_rgb  (N, C, C, 3) uint8    flipped, and the reader flips them back)
          ee_states        (N, 6)       ee pos + axis-angle
          gripper_states   (N, 2)       finger qpos
          joint_states     (N, 7)       arm qpos
          agentview_seg    (N, C, C)    int32 instance ids  -- kit extra
          object_poses     (N, M, 7)    xyz + quat wxyz of object_names -- kit extra

Writes go to `<name>.partial` and are renamed when complete (`os.replace` is atomic on one
filesystem), so a reader never sees a half-written file and an interrupted run loses at
most the file it was writing. `read_demo` validates every key and shape and raises
`DatasetError` naming the file and the key.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

LIBERO_KEYS = ("actions", "states", "robot_states", "rewards", "dones")
LIBERO_OBS_KEYS = ("agentview_rgb", "eye_in_hand_rgb", "ee_states", "gripper_states", "joint_states")
KIT_OBS_KEYS = ("agentview_seg", "object_poses")
IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb", "agentview_seg")
PARTIAL_SUFFIX = ".partial"


class DatasetError(ValueError):
    """A demonstration file is missing, truncated or malformed; names the file and the key."""

    def __init__(self, path: str | Path, key: str, problem: str) -> None:
        self.path, self.key = Path(path), key
        super().__init__(f"{path}: key '{key}': {problem}")


# ---------------------------------------------------------------------------------- writing
def atomic_write_hdf5(path: str | Path, fill: Callable, overwrite: bool = True) -> Path:
    """Create `path` by calling `fill(h5py.File)` on `path.partial`, then renaming it.

    On any error (including a full disk) the partial file is removed, the error is
    re-raised as OSError naming `path`, and files written before stay intact.
    """
    import h5py

    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + PARTIAL_SUFFIX)
    try:
        with h5py.File(tmp, "w") as f:
            fill(f)
        os.replace(tmp, path)
    except BaseException as e:
        tmp.unlink(missing_ok=True)
        if isinstance(e, OSError):
            raise OSError(f"writing {path} failed ({e}); the partial file was removed, earlier files are intact") from e
        raise
    return path


def _write_episode(g, ep: dict, compress: bool = True) -> None:
    """One `demo_i` group from an episode dict (keys of LIBERO_KEYS, `obs`, `attrs`)."""
    n = len(ep["actions"])
    for k in LIBERO_KEYS:
        g.create_dataset(k, data=np.asarray(ep[k]))
    og = g.create_group("obs")
    for k, v in ep["obs"].items():
        v = np.asarray(v)
        if compress and k in IMAGE_KEYS:
            og.create_dataset(k, data=v, compression="gzip", compression_opts=1, chunks=(1,) + v.shape[1:])
        else:
            og.create_dataset(k, data=v)
    g.attrs["num_samples"] = n
    for k, v in ep.get("attrs", {}).items():
        g.attrs[k] = json.dumps(v) if isinstance(v, (list, dict)) else v


def write_demo_file(path: str | Path, episodes: list[dict], attrs: dict) -> Path:
    """Write a LIBERO-layout file holding `episodes` (as `data/demo_0..`) atomically."""

    def fill(f):
        data = f.create_group("data")
        total = 0
        for i, ep in enumerate(episodes):
            _write_episode(data.create_group(f"demo_{i}"), ep)
            total += len(ep["actions"])
        for k, v in attrs.items():
            data.attrs[k] = json.dumps(v) if isinstance(v, (list, dict)) else v
        data.attrs["num_demos"] = len(episodes)
        data.attrs["total"] = total

    return atomic_write_hdf5(path, fill)


def merge_demo_files(parts: list, out: str | Path, attrs: dict) -> Path:
    """Copy `data/demo_0` of each part file into `out` as demo_0..k-1 (atomic).

    A part may also be `(file, i)`: demo i of a file with several (to extend a task file, its demos first).
    `out` may be one of the parts: the new file is written beside it and renamed over it only when whole.
    """
    import h5py

    def fill(f):
        data = f.create_group("data")
        total = 0
        for i, p in enumerate(parts):
            p, j = (p, 0) if isinstance(p, (str, Path)) else p
            with h5py.File(p, "r") as src:
                src.copy(src[f"data/demo_{j}"], data, name=f"demo_{i}")
                total += int(src[f"data/demo_{j}"].attrs["num_samples"])
        for k, v in attrs.items():
            data.attrs[k] = json.dumps(v) if isinstance(v, (list, dict)) else v
        data.attrs["num_demos"] = len(parts)
        data.attrs["total"] = total

    return atomic_write_hdf5(out, fill)


# ---------------------------------------------------------------------------------- reading
def _open(path: Path):
    import h5py

    if not path.exists():
        raise DatasetError(path, "<file>", "does not exist")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(path, "<file>", f"not a readable hdf5 file (truncated or corrupt?): {e}") from e


def _demo_keys(f, path: Path) -> list[str]:
    if "data" not in f:
        raise DatasetError(path, "data", "missing group (not LIBERO's layout)")
    keys = [k for k in f["data"].keys() if k.startswith("demo_")]
    return sorted(keys, key=lambda k: int(k.split("_")[1]))


def num_demos(path: str | Path) -> int:
    path = Path(path)
    with _open(path) as f:
        return len(_demo_keys(f, path))


def demo_files(root: str | Path) -> list[Path]:
    """The `*_demo.hdf5` files under `root` (a suite folder or a parent of suite folders), sorted.

    A leftover `.partial` file (an interrupted write) is never listed.
    """
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"demos folder {root} does not exist (write it with `oawam demos`)")
    return sorted(p for p in root.rglob("*_demo.hdf5") if p.is_file())


def list_demos(root: str | Path) -> list[tuple[Path, int]]:
    """Every (file, demo index) under `root`, checking each file opens and has LIBERO's layout."""
    out = []
    for p in demo_files(root):
        out += [(p, i) for i in range(num_demos(p))]
    return out


def file_attrs(path: str | Path) -> dict:
    """The `data` group's attributes, JSON strings decoded."""
    path = Path(path)
    with _open(path) as f:
        if "data" not in f:
            raise DatasetError(path, "data", "missing group (not LIBERO's layout)")
        return {k: _decode(v) for k, v in f["data"].attrs.items()}


def _decode(v):
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, str) and v[:1] in "[{":
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v
    if isinstance(v, np.generic):
        return v.item()
    return v


def _read(g, key: str, path: Path, prefix: str) -> np.ndarray:
    if key not in g:
        raise DatasetError(path, f"{prefix}/{key}", "missing")
    try:
        return np.asarray(g[key][()])
    except (OSError, KeyError, RuntimeError) as e:
        raise DatasetError(path, f"{prefix}/{key}", f"unreadable (truncated or corrupt?): {e}") from e


def read_demo(path: str | Path, i: int, require_extras: bool = True) -> dict:
    """Demo `i` of `path` as a flat dict of numpy arrays, validated.

    Keys: the LIBERO keys (actions, states, robot_states, rewards, dones), the obs keys
    (agentview_rgb, eye_in_hand_rgb, ee_states, gripper_states, joint_states and, when
    present, agentview_seg, object_poses), plus `object_names`, `seg_names` (lists),
    `instruction`, `suite`, `task_name` (str; '' if absent). Images are returned upright
    whatever the file's `macros_image_convention`. `require_extras=False` accepts LIBERO's
    own files, which have no masks or poses.
    """
    path = Path(path)
    with _open(path) as f:
        keys = _demo_keys(f, path)
        name = f"demo_{i}"
        if name not in keys:
            raise DatasetError(path, f"data/{name}", f"missing; the file has {len(keys)} demos ({keys[:3]}...)")
        g = f[f"data/{name}"]
        pre = f"data/{name}"
        out = {k: _read(g, k, path, pre) for k in LIBERO_KEYS}
        if "obs" not in g:
            raise DatasetError(path, f"{pre}/obs", "missing")
        obs_keys = LIBERO_OBS_KEYS + (KIT_OBS_KEYS if require_extras else ())
        for k in obs_keys:
            out[k] = _read(g["obs"], k, path, f"{pre}/obs")
        for k in KIT_OBS_KEYS:
            if k not in out and k in g["obs"]:
                out[k] = _read(g["obs"], k, path, f"{pre}/obs")
        dattrs = {k: _decode(v) for k, v in f["data"].attrs.items()}
        gattrs = {k: _decode(v) for k, v in g.attrs.items()}
    if str(dattrs.get("macros_image_convention", "opengl")) == "opengl":
        for k in IMAGE_KEYS:
            if k in out:
                out[k] = np.ascontiguousarray(out[k][:, ::-1])
    out["object_names"] = list(gattrs.get("object_names", dattrs.get("object_names", [])))
    out["seg_names"] = list(gattrs.get("seg_names", dattrs.get("seg_names", [])))
    info = dattrs.get("problem_info", {})
    lang = info.get("language_instruction", "") if isinstance(info, dict) else ""
    out["instruction"] = str(dattrs.get("instruction", lang))
    out["suite"] = str(dattrs.get("suite", ""))
    out["task_name"] = str(dattrs.get("task_name", ""))
    validate_demo(out, path, pre, require_extras)
    return out


def validate_demo(d: dict, path: Path | str, pre: str = "data/demo", require_extras: bool = True) -> None:
    """Check shapes and dtypes of one demo dict; DatasetError names the first bad key."""
    n = len(d["actions"])
    if n == 0:
        raise DatasetError(path, f"{pre}/actions", "empty episode")

    def want(key, cond, msg):
        if not cond:
            raise DatasetError(path, key, msg)

    a = d["actions"]
    want(f"{pre}/actions", a.ndim == 2 and a.shape[1] == 7, f"expected (N, 7), got {a.shape}")
    want(f"{pre}/actions", bool(np.isfinite(a).all()), "has NaN or inf")
    for k in ("states", "robot_states", "rewards", "dones"):
        want(f"{pre}/{k}", d[k].shape[0] == n, f"has {d[k].shape[0]} rows but actions has {n}")
    want(f"{pre}/states", d["states"].ndim == 2, f"expected (N, D), got {d['states'].shape}")
    shapes = {"ee_states": (6,), "gripper_states": (2,), "joint_states": (7,)}
    for k, tail in shapes.items():
        v = d[k]
        want(f"{pre}/obs/{k}", v.shape == (n,) + tail, f"expected {(n,) + tail}, got {v.shape}")
    for k in ("agentview_rgb", "eye_in_hand_rgb"):
        v = d[k]
        want(f"{pre}/obs/{k}", v.ndim == 4 and v.shape[0] == n and v.shape[3] == 3 and v.shape[1] == v.shape[2],
             f"expected (N={n}, C, C, 3), got {v.shape}")
        want(f"{pre}/obs/{k}", v.dtype == np.uint8, f"expected uint8, got {v.dtype}")
    if "agentview_seg" in d:
        c = d["agentview_rgb"].shape[1:3]
        want(f"{pre}/obs/agentview_seg", d["agentview_seg"].shape == (n,) + c,
             f"expected {(n,) + c} (aligned with agentview_rgb), got {d['agentview_seg'].shape}")
        if d["seg_names"]:
            hi = int(d["agentview_seg"].max())
            want(f"{pre}/obs/agentview_seg", hi < len(d["seg_names"]),
                 f"instance id {hi} has no name (seg_names has {len(d['seg_names'])})")
    if "object_poses" in d:
        m = len(d["object_names"])
        want(f"{pre}/obs/object_poses", d["object_poses"].shape == (n, m, 7),
             f"expected (N={n}, M={m}, 7) for object_names, got {d['object_poses'].shape}")
    if require_extras:
        want(f"{pre}.attrs/object_names", len(d["object_names"]) > 0, "missing or empty")
        want(f"{pre}.attrs/seg_names", len(d["seg_names"]) > 0, "missing or empty")
