"""Seven perturbation axes after LIBERO-plus (docs/design.md §5; paper §4.2 "Robustness benchmark", Table 2).

The paper evaluates robustness on LIBERO-plus's seven axes. Its task files run offline for
five axes only, so the kit applies all seven itself, to a live `LiberoEnv`, with graded
levels 1..5 and a seed:

| axis       | what changes                                                         | level 1 -> 5              |
|------------|----------------------------------------------------------------------|---------------------------|
| camera     | agentview rotated about a pivot on the table (model cam_pos/cam_quat) | azimuth 15->75 deg, elevation 3->15 deg, distance x1.2->x2, roll 1->5 deg |
| robot      | initial arm joints + a random unit direction (after every reset)      | norm 0.1 -> 0.5 rad       |
| layout     | distractor objects from LIBERO's assets added (BDDL, env rebuilt), object regions shifted | 1 -> 5 distractors, shift 1 -> 5 cm |
| light      | diffuse/ambient/specular colour and direction of every light          | +-15% -> +-75%, 10 -> 50 deg |
| background | floor, wall and table materials tinted; textures swapped from level 3  | tint 0.2 -> 1.0           |
| language   | the instruction paraphrased (synonyms -> reordering -> added context)  | 5 templates of rising distance |
| noise      | third-person view only: motion, Gaussian, zoom blur, fog, glass blur   | severity 1 -> 5           |

How evaluation calls them (see also `apply`):
    env = LiberoEnv(suite, task, cfg)
    perturb.apply(env, axis, level, seed)     # once, BEFORE reset; layout first if combined
    obs = env.reset(init_state=i)             # every obs is perturbed from here on
Image and language axes act through `env.obs_transforms` (`transform_obs` on every obs);
the robot axis through a post-reset hook, so it also moves LIBERO's fixed init states;
model-parameter axes persist across resets (`hard_reset=False`). None is used in training.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Callable

import numpy as np

AXES = ("camera", "robot", "layout", "light", "background", "language", "noise")
LEVELS: dict[str, tuple[int, ...]] = {a: (1, 2, 3, 4, 5) for a in AXES}
IMAGE_AXES = ("noise",)
TEXT_AXES = ("language",)
MODEL_AXES = ("camera", "light", "background")

# Graspable LIBERO objects used as distractors (each checked to build from the PyPI assets; "mayo" does not).
DISTRACTORS = ("alphabet_soup", "cream_cheese", "tomato_sauce", "ketchup", "orange_juice", "milk", "butter",
               "bbq_sauce", "chocolate_pudding", "salad_dressing", "popcorn", "macaroni_and_cheese",
               "cookies", "red_coffee_mug", "porcelain_mug")


def check(axis: str, level: int) -> None:
    """Raise ValueError naming the valid axes / levels."""
    if axis not in AXES:
        raise ValueError(f"unknown perturbation axis '{axis}'. Valid: {list(AXES)}")
    if level not in LEVELS[axis]:
        raise ValueError(f"level {level!r} out of range for axis '{axis}'. Valid levels: {list(LEVELS[axis])}")


def _rng(axis: str, level: int, seed: int) -> np.random.Generator:
    return np.random.default_rng([AXES.index(axis), int(level), int(seed)])


# ---------------------------------------------------------------------------------- rotations
def _quat_wxyz_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _mat_to_quat_wxyz(r: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, dtype=np.float64).reshape(9))
    return q


def _axis_rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


# ---------------------------------------------------------------------------------- model axes
def _camera(env, level: int, rng) -> dict:
    m = env.sim.model._model
    cid = m.cam("agentview").id
    p0, r0 = m.cam_pos[cid].copy(), _quat_wxyz_to_mat(m.cam_quat[cid].copy())
    look = -r0[:, 2]  # MuJoCo cameras look along their -z axis
    z_table = float(np.median([p[2] for p in env.object_poses().values()])) if env.object_names else 0.0
    t = (z_table - p0[2]) / look[2] if abs(look[2]) > 1e-6 else 1.0
    pivot = p0 + max(t, 0.1) * look
    az = np.deg2rad(15 * level) * rng.choice([-1, 1])
    el = np.deg2rad(3 * level)
    dist = 1 + 0.2 * level
    roll = np.deg2rad(level) * rng.choice([-1, 1])
    horiz = np.cross(look, [0, 0, 1.0])
    rot = _axis_rot(np.array([0, 0, 1.0]), az) @ (_axis_rot(horiz, el) if np.linalg.norm(horiz) > 1e-6 else np.eye(3))
    p1 = pivot + rot @ (p0 - pivot) * dist
    r1 = rot @ r0 @ _axis_rot(np.array([0, 0, 1.0]), roll)
    m.cam_pos[cid], m.cam_quat[cid] = p1, _mat_to_quat_wxyz(r1)
    return dict(azimuth_deg=float(np.rad2deg(az)), elevation_deg=float(np.rad2deg(el)), distance=dist,
                roll_deg=float(np.rad2deg(roll)), pivot=pivot.tolist())


def _light(env, level: int, rng) -> dict:
    m = env.sim.model._model
    s = 0.15 * level
    scale = 1 + s * rng.choice([-1, 1])
    tint = 1 + s * rng.uniform(-1, 1, 3)
    for i in range(m.nlight):
        m.light_diffuse[i] = np.clip(m.light_diffuse[i] * scale * tint, 0, 1)
        m.light_specular[i] = np.clip(m.light_specular[i] * scale, 0, 1)
        m.light_ambient[i] = np.clip(m.light_ambient[i] + 0.08 * level * rng.uniform(0, 1), 0, 1)
        axis = rng.normal(size=3)
        d = _axis_rot(axis, np.deg2rad(10 * level)) @ m.light_dir[i]
        d[2] = -abs(d[2])  # keep lights shining downwards
        m.light_dir[i] = d / np.linalg.norm(d)
    return dict(scale=float(scale), tint=tint.tolist())


def _background(env, level: int, rng) -> dict:
    import mujoco

    m = env.sim.model._model
    groups = {"floor": [], "wall": [], "table": []}
    for g in range(m.ngeom):
        name = m.geom(g).name
        if m.geom_matid[g] < 0:
            continue
        for k in groups:
            if name == k or name.startswith(f"{k}_") or (k == "table" and name.endswith("table_visual")):
                groups[k].append(int(m.geom_matid[g]))
    mats = {k: sorted(set(v)) for k, v in groups.items()}
    w = 0.2 * level
    changed = {}
    for k, ids in mats.items():
        colour = rng.uniform(0.1, 1.0, 3)
        for mid in ids:
            base = m.mat_rgba[mid, :3].copy()
            m.mat_rgba[mid, :3] = (1 - w) * base + w * colour
        changed[k] = colour.tolist()
    if level >= 3 and mats["floor"] and mats["wall"]:  # swap floor and wall textures (both 2D, already uploaded)
        role = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)
        f, wl = mats["floor"][0], mats["wall"][0]
        m.mat_texid[f, role], m.mat_texid[wl, role] = int(m.mat_texid[wl, role]), int(m.mat_texid[f, role])
        changed["swapped"] = ["floor", "wall"]
    if level == 5 and mats["table"]:  # a plain table top
        for mid in mats["table"]:
            m.mat_texid[mid, :] = -1
    return changed


# ---------------------------------------------------------------------------------- robot axis
def _robot(env, level: int, rng) -> dict:
    u = rng.normal(size=7)
    offset = u / np.linalg.norm(u) * 0.1 * level

    def hook(e):
        robot = e.raw.robots[0]
        idx = robot._ref_joint_pos_indexes
        lo, hi = e.sim.model.jnt_range[robot.joint_indexes].T
        q = np.clip(e.sim.data.qpos[idx] + offset, lo + 1e-3, hi - 1e-3)
        e.sim.data.qpos[idx] = q
        e.sim.data.qvel[robot._ref_joint_vel_indexes] = 0
        e.sim.forward()
        robot.controller.update(force=True)
        robot.controller.reset_goal()

    env.post_reset_hooks.append(hook)
    return dict(offset=offset.tolist(), norm=0.1 * level)


# ---------------------------------------------------------------------------------- layout axis
def _bddl_block(text: str, key: str) -> tuple[int, int]:
    """(start, end) of the balanced `(:key ...)` block in a BDDL text."""
    i = text.lower().index(f"(:{key}")
    depth = 0
    for j in range(i, len(text)):
        depth += text[j] == "("
        depth -= text[j] == ")"
        if depth == 0:
            return i, j
    raise ValueError(f"unbalanced (:{key} block in BDDL")


def _children(regions: str) -> list[tuple[int, int, str]]:
    """(start, end, target) of each region block inside a `(:regions ...)` text."""
    out, depth, start = [], 0, None
    for j, ch in enumerate(regions):
        if ch == "(":
            depth += 1
            if depth == 2:
                start = j
        elif ch == ")":
            if depth == 2 and start is not None:
                m = re.search(r"\(:target\s+(\w+)\)", regions[start:j + 1])
                out.append((start, j + 1, m.group(1) if m else ""))
            depth -= 1
    return out


def layout_bddl(text: str, level: int, rng, scene_objects: list[str]) -> tuple[str, list[str], list]:
    """A BDDL with `level` distractors added and every object region shifted by `level` cm."""
    s, e = _bddl_block(text, "regions")
    regions = text[s:e]
    targets = re.findall(r"\(:target\s+(\w+)\)", regions)
    fixture = max(set(targets), key=targets.count) if targets else "floor"
    # shift every (:ranges ...) of regions on the main fixture by one random offset
    off = rng.normal(size=2)
    off = off / np.linalg.norm(off) * 0.01 * level
    boxes = []

    def shift(mt):
        nums = [float(x) for x in mt.group(1).split()]
        if len(nums) != 4:
            return mt.group(0)
        x0, y0, x1, y1 = nums
        boxes.append((x0, y0, x1, y1))
        return "(" + " ".join(f"{v:.4f}" for v in (x0 + off[0], y0 + off[1], x1 + off[0], y1 + off[1])) + ")"

    new_regions, pos = "", 0
    for rs, re_, target in _children(regions):
        block = regions[rs:re_]
        if target == fixture:
            block = re.sub(r"\(\s*(-?[\d.e-]+\s+-?[\d.e-]+\s+-?[\d.e-]+\s+-?[\d.e-]+)\s*\)", shift, block)
        new_regions += regions[pos:rs] + block
        pos = re_
    new_regions += regions[pos:]
    lo = np.min([b[:2] for b in boxes], 0) - 0.05 if boxes else np.array([-0.25, -0.25])
    hi = np.max([b[2:] for b in boxes], 0) + 0.05 if boxes else np.array([0.25, 0.25])
    present = {re.sub(r"_\d+$", "", o) for o in scene_objects}
    pool = [c for c in DISTRACTORS if c not in present]
    cats = list(rng.choice(pool, size=min(level, len(pool)), replace=False))
    names, add_regions, add_init = [], [], []
    for k, c in enumerate(cats):
        name = f"{c}_1"
        cx, cy = rng.uniform(lo, hi)
        add_regions.append(f"      (distractor_region_{k}\n          (:target {fixture})\n          (:ranges (\n"
                           f"              ({cx - 0.05:.4f} {cy - 0.05:.4f} {cx + 0.05:.4f} {cy + 0.05:.4f})\n"
                           "            )\n          )\n      )\n")
        add_init.append(f"    (On {name} {fixture}_distractor_region_{k})\n")
        names.append((name, c))
    new_regions = new_regions + "\n" + "".join(add_regions)
    text = text[:s] + new_regions + text[e:]
    s, e = _bddl_block(text, "objects")
    text = text[:e] + "".join(f"    {n} - {c}\n" for n, c in names) + "  " + text[e:]
    s, e = _bddl_block(text, "init")
    text = text[:e] + "".join(add_init) + "  " + text[e:]
    return text, [n for n, _ in names], off.tolist()


def _joint_table(sim) -> dict:
    import mujoco

    m = sim.model._model
    out = {}
    for j in range(m.njnt):
        n = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
        nq = {0: 7, 1: 4, 2: 1, 3: 1}[int(m.jnt_type[j])]
        nv = {0: 6, 1: 3, 2: 1, 3: 1}[int(m.jnt_type[j])]
        out[n] = (int(m.jnt_qposadr[j]), nq, int(m.jnt_dofadr[j]), nv)
    return out, m.nq, m.nv


def _layout(env, level: int, rng, seed: int) -> dict:
    import tempfile
    from pathlib import Path

    from robosuite.utils.errors import RandomizationError

    old_joints, old_nq, old_nv = _joint_table(env.sim)
    source, names = Path(env.bddl_file).read_text(), list(env.object_names)
    tmp = Path(tempfile.mkdtemp(prefix="oawam_layout_")) / Path(env.bddl_file).name
    for attempt in range(6):  # the sampler may fail to fit every distractor: draw new regions
        text, added, off = layout_bddl(source, level, rng, names)
        tmp.write_text(text)
        try:
            env.rebuild(tmp)
            break
        except RandomizationError:
            env._env = None
            if attempt == 5:
                raise RuntimeError(f"layout level {level}: could not place {level} distractors in {env!r}") from None
    new_joints, _, _ = _joint_table(env.sim)

    def adapt(flat: np.ndarray) -> np.ndarray:
        """LIBERO's fixed init state of the original model -> the rebuilt model's state."""
        if flat.shape[0] != 1 + old_nq + old_nv:
            return flat
        new = env.get_flat_state().copy()  # distractors where the sampler put them
        # the relocation draws are a function of (run seed, this init state) alone: one generator shared by every
        # reset made an episode depend on the episodes run before it in the same env (found by the reproduction
        # check: task 7, layout 3, episode 1 took 174 steps after episode 0 and 172 in a fresh env)
        keep_rng = np.random.default_rng([int(seed) % 2**32, zlib.crc32(np.ascontiguousarray(flat).tobytes())])
        nq_new = env.sim.model._model.nq
        new[0] = flat[0]
        for n, (qa, nq, da, nv) in old_joints.items():
            if n in new_joints:
                qb, _, db, _ = new_joints[n]
                new[1 + qb:1 + qb + nq] = flat[1 + qa:1 + qa + nq]
                new[1 + nq_new + db:1 + nq_new + db + nv] = flat[1 + old_nq + da:1 + old_nq + da + nv]
        # move distractors that now overlap an original object to a free spot nearby
        fixed = [new[1 + new_joints[n][0]:1 + new_joints[n][0] + 2] for n in old_joints
                 if n in new_joints and old_joints[n][1] == 7]
        for dn in added:
            jn = next((j for j in new_joints if j.startswith(dn)), None)
            if jn is None:
                continue
            qa = 1 + new_joints[jn][0]
            for _ in range(50):
                if all(np.linalg.norm(new[qa:qa + 2] - f) > 0.09 for f in fixed):
                    break
                new[qa:qa + 2] = new[qa:qa + 2] + keep_rng.normal(scale=0.06, size=2)
            fixed.append(new[qa:qa + 2].copy())
        return new

    env.state_adapter = adapt
    return dict(distractors=added, shift=off, bddl=str(tmp))


# ---------------------------------------------------------------------------------- image / text axes
PARAPHRASES = {
    1: [("pick up", "grab"), ("pick", "grab"), ("place", "put"), ("put", "place"), ("open", "pull open"),
        ("turn on", "switch on"), ("push", "slide")],
    2: [("pick up", "take"), ("pick", "take"), ("place it", "set it down"), ("put", "move"), ("open", "slide open"),
        ("turn on", "power on"), ("push", "shove")],
}
PREFIX = {3: ["please ", "now, ", "robot, "], 4: ["could you ", "i need you to ", "go ahead and "],
          5: ["the scene is a bit cluttered today, but ", "after checking the table, ", "without hurrying, "]}
SUFFIX = {3: ["", " please"], 4: [" for me", ", thank you"], 5: [" and then stop", ", and keep everything else where it is"]}


def paraphrase(instruction: str, level: int, seed: int) -> str:
    """A seeded paraphrase at rising distance: 1 verb synonyms, 2 stronger synonyms,
    3 + a polite prefix, 4 + a request frame, 5 + irrelevant context."""
    check("language", level)
    rng = _rng("language", level, seed)
    text = instruction.strip().lower()
    table = PARAPHRASES[1 if level in (1, 3) else 2]
    for a, b in table:
        pat = r"\b" + re.escape(a) + r"\b"
        if re.search(pat, text):
            text = re.sub(pat, b, text, count=1)
            break
    if level >= 3:
        text = str(rng.choice(PREFIX[level])) + text + str(rng.choice(SUFFIX[level]))
    if text == instruction.strip().lower():  # nothing matched: still change the wording
        text = "please " + text
    return text


def _blur_kernel_motion(k: int, angle: float) -> np.ndarray:
    ker = np.zeros((k, k), np.float32)
    ker[k // 2, :] = 1
    import cv2

    rot = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), np.rad2deg(angle), 1.0)
    ker = cv2.warpAffine(ker, rot, (k, k))
    return ker / max(ker.sum(), 1e-6)


NOISE_KINDS = ("motion_blur", "gaussian_blur", "zoom_blur", "fog", "glass_blur")


def noise_image(img: np.ndarray, level: int, seed: int, kind: str | None = None) -> np.ndarray:
    """Sensor noise of `kind` (default: chosen by seed) at severity `level` on one (C, C, 3) uint8 frame."""
    import cv2

    check("noise", level)
    rng = _rng("noise", level, seed)
    kind = kind or NOISE_KINDS[int(seed) % len(NOISE_KINDS)]
    x = img.astype(np.float32)
    c = img.shape[0]
    if kind == "motion_blur":
        k = 2 * max(1, round(level * c / 128 * 1.5)) + 1
        x = cv2.filter2D(x, -1, _blur_kernel_motion(k, rng.uniform(0, np.pi)))
    elif kind == "gaussian_blur":
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=0.4 * level * c / 64)
    elif kind == "zoom_blur":
        acc = x.copy()
        zs = np.arange(1.0, 1.0 + 0.03 * level, 0.01)[1:]
        for z in zs:
            zc = int(round(c * z))
            big = cv2.resize(x, (zc, zc))
            o = (zc - c) // 2
            acc += big[o:o + c, o:o + c]
        x = acc / (len(zs) + 1)
    elif kind == "fog":
        yy = np.linspace(1.0, 0.3, c, dtype=np.float32)[:, None, None]  # far (top) rows foggier
        haze = cv2.GaussianBlur(rng.uniform(0, 1, (c, c)).astype(np.float32), (0, 0), c / 8)[..., None]
        a = np.clip(0.12 * level * (0.6 * yy + 0.8 * haze), 0, 0.85)
        x = (1 - a) * x + a * 220.0
    elif kind == "glass_blur":
        x = cv2.GaussianBlur(x, (0, 0), 0.3 * level)
        d = level
        idx = np.indices((c, c)).transpose(1, 2, 0)
        jit = rng.integers(-d, d + 1, size=(c, c, 2))
        src = np.clip(idx + jit, 0, c - 1)
        x = x[src[..., 0], src[..., 1]]
    else:
        raise ValueError(f"unknown noise kind '{kind}'. Valid: {list(NOISE_KINDS)}")
    x = x + rng.normal(0, 2.0 * level, x.shape)  # sensor read noise on top
    return np.clip(x, 0, 255).astype(np.uint8)


def transform_obs(obs: dict, axis: str, level: int, seed: int) -> dict:
    """Image-space / language perturbation of one obs dict (a new dict; others pass through).

    noise: `agentview_rgb` only (the wrist view and the masks are untouched);
    language: `instruction` paraphrased. Other axes return the obs unchanged.
    """
    check(axis, level)
    out = dict(obs)
    if axis == "noise" and "agentview_rgb" in obs:
        out["agentview_rgb"] = noise_image(obs["agentview_rgb"], level, seed)
    elif axis == "language":
        out["instruction"] = paraphrase(obs["instruction"], level, seed)
    return out


# ---------------------------------------------------------------------------------- public
APPLY: dict[str, Callable] = {"camera": _camera, "light": _light, "background": _background, "robot": _robot}


def apply(env, axis: str, level: int, seed: int = 0) -> dict:
    """Perturb the live `env` along `axis` at `level` (seeded); returns what changed.

    Call once, before `env.reset(...)`. Model-parameter axes (camera, light, background)
    persist across resets; `robot` re-applies after every reset (also to fixed init
    states); `layout` rebuilds the env from a modified BDDL (call it first when combining
    axes; fixed init states are mapped onto the new model by joint name); `noise` and
    `language` transform every later observation.
    """
    check(axis, level)
    if axis in env.perturbations:
        raise ValueError(f"axis '{axis}' is already applied to {env!r}; call perturb.clear(env) first")
    rng = _rng(axis, level, seed)
    if not env.perturbations:
        env._perturb_base = _snapshot(env)
    if axis == "layout":
        info = _layout(env, level, rng, seed)
        env._perturb_base = _snapshot(env)
        for a, (lv, sd) in list(env.perturbations.items()):  # a rebuild drops model-parameter changes
            if a in MODEL_AXES:
                APPLY[a](env, lv, _rng(a, lv, sd))
    elif axis in APPLY:
        info = APPLY[axis](env, level, rng)
    else:
        env.obs_transforms.append(lambda o, a=axis, lv=level, sd=seed: transform_obs(o, a, lv, sd))
        if axis == "language":
            info = dict(instruction=paraphrase(env.instruction, level, seed))
        else:
            info = dict(kind=NOISE_KINDS[int(seed) % len(NOISE_KINDS)])
    env.perturbations[axis] = (level, seed)
    return info


_SNAP = ("cam_pos", "cam_quat", "light_diffuse", "light_ambient", "light_specular", "light_dir", "mat_rgba", "mat_texid")


def _snapshot(env) -> dict:
    m = env.sim.model._model
    return {k: getattr(m, k).copy() for k in _SNAP}


def clear(env) -> None:
    """Undo every perturbation on `env` (model parameters restored, hooks and transforms removed;
    a layout perturbation rebuilds the task's own BDDL). The next `reset` is unperturbed."""
    from .env import bddl_path

    if "layout" in env.perturbations:
        env.rebuild(bddl_path(env.suite, env.task_id))
        env.state_adapter = None
    elif getattr(env, "_perturb_base", None) is not None:
        m = env.sim.model._model
        for k, v in env._perturb_base.items():
            getattr(m, k)[...] = v
    env.post_reset_hooks.clear()
    env.obs_transforms.clear()
    env.perturbations.clear()
    env._perturb_base = None
