"""Perception to raw slots (path I-B, §3.2 Eq. 2 inputs, App. B "Path I-B").

For each slot k of frame t the paper forms

    raw_k^t = [ f_k^t (256) | p_k^t (9) | l_k (256) | shape_k (15) ]           (+ the kit's 4 flags = 540)

from SAM 3 masks, mask-pooled DINOv3 features, the simulator pose and the T5 label of the noun phrase;
`addr_in_k = [l_k | f_k^(0)]` feeds f_addr once at t=0. The lite kit (docs/design.md §3):

- masks: the simulator's instance segmentation (`obs['seg']`, `obs['seg_names']`) instead of SAM 3;
  instance ids persist across frames, which stands in for SAM 3's concept tracking;
- f_k^t: the frozen lite VQ-VAE encoder's feature map, mask-pooled, then its fixed linear map (vq.py);
- p_k^t (9): position normalized to the workspace box in [-1, 1]^3 + the 6-d rotation of Zhou et al.
  (first two columns of the rotation matrix) from the simulator's wxyz quaternion; the robot slot's pose
  is the end-effector's, from `obs['state']`. The workspace box is the kit's choice: x, y in [-0.5, 0.5] m
  around the world origin, z in [-0.1, 0.5] m around the supporting surface (the lowest object at t=0),
  so table scenes (z ~ 0.9 m) and floor scenes (z ~ 0 m) share one range;
- shape_k (15): normalized centroid (2), bounding box x0 y0 x1 y1 (4), second-order moments (7:
  central moments mu20 mu02 mu11, orientation cos 2θ and sin 2θ, major and minor axis length), area (1),
  convexity (1: area over convex-hull area), all from the mask at camera resolution;
- l_k: label embedding of the noun phrase naming the object (language.py); "robot" for slot 0;
  the "unknown" label for objects no phrase names (distractors);
- flags (4): valid, visible (mask not empty), is robot, named by the instruction.

Slot order is fixed per episode at t=0: robot in slot 0, then the target, the reference, then every other
object sorted by name; padding slots after them are flagged (valid False, role 2, zeros).

Privileged perception switches (config fields; docs/design.md "Privileged perception switches"). The defaults
give the simulator's facts, exactly as above; each has a setting closer to what the paper's perception finds:

- `cfg.pose_source`: "sim" = the simulator's world-frame poses (above). "camera" = each object's position is
  the mean of its mask's pixels back-projected with the rendered agentview depth (`obs['agentview_depth']`,
  metric) and the camera intrinsics (`obs['agentview_intrinsics']`), in the camera's frame (x right, y down,
  z forward), normalized to the camera box `CAMERA_BOX` in [-1, 1]^3 (clipped); a moved camera moves it as it
  would move a real estimate. There is no orientation estimate: the 6-d rotation is zeros, and an object
  whose mask is empty in a frame gets the zero pose (no estimate, as its zero feature and shape; the
  visible flag says so). The robot slot keeps its proprioceptive pose (world frame, a robot knows it); the
  workspace box of that pose is still placed on the simulator's supporting surface (a calibration constant
  of the setup). The t=0 decisions that read positions (relation grounding, dropping far distractors) use
  the camera estimates too, objects unseen at t=0 counting as far away;
- `cfg.slot_source`: "sim" = one slot per simulator object, visible or not. "visible" = only objects whose
  mask is non-empty in the first frame get a slot (what a segmenter finds); a phrase naming an unseen object
  gets the unknown label as a phrase naming no scene object does;
- `cfg.roles_from`: "bddl" = the parser is helped by the task's BDDL goal and objects of interest (the
  target and reference, and the instances they pin). "instruction" = the instruction parse alone
  (`language.instruction_roles`): only the BDDL's object vocabulary (instance -> category, what the scene
  contains) is used; multi-instance phrases are resolved by the instruction's relations at t=0, else by the
  first candidate with a warning.

Bad input (each tested): more objects than N_max -> the target, reference and other named objects are
kept and the distractors farthest from the target (at t=0) are dropped with a warning; a ValueError if
named objects alone exceed N_max. A named object with an empty mask -> kept valid with visible=0, a zero
feature and a zero shape. A phrase naming no object in the scene gets the unknown label with a warning; an instruction
in which no phrase grounds -> LanguageError. NaN in a pose
or the state -> ValueError naming the object. Images or masks of the wrong size -> ValueError naming the key.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
import torch.nn.functional as F

from .config import Config, nonprivileged, perception_inputs
from .language import (
    ROBOT_PHRASE,
    UNKNOWN,
    LabelEncoder,
    LanguageError,
    disambiguate,
    instruction_roles,
    parse_instruction,
    task_info,
    without_goal,
)
from .vq import preprocess

ROLE_ROBOT, ROLE_OBJECT, ROLE_PAD = 0, 1, 2
ROBOT_INSTANCES = ("Panda0", "OnTheGroundPanda0", "MountedPanda0", "RethinkMount0", "NullMount0", "PandaGripper0")
WORKSPACE_XY = 0.5  # half extent of the workspace box in x and y (m)
WORKSPACE_Z = (-0.1, 0.5)  # z range of the box relative to the supporting surface (m)
MASK_BACKEND = "simulator instance segmentation (kit stand-in for SAM 3 masks and tracking)"
# pose_source="camera": camera-frame box (m), x right, y down, z forward. In distribution LIBERO's agentview
# sees the objects at x, y within +-0.35 m and depths 0.8-1.3 m; the camera axis moves the camera up to x2 away.
CAMERA_BOX = ((-0.5, 0.5), (-0.5, 0.5), (0.4, 2.0))
FAR = 1e3  # camera-frame position given, for the t=0 decisions only, to an object unseen at t=0 (m)


def is_robot(name: str) -> bool:
    return name in ROBOT_INSTANCES or any(k in name.lower() for k in ("panda", "gripper", "robot", "mount"))


# ---- pose (9-d) ---------------------------------------------------------------------------------
def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternion wxyz -> (..., 3, 3) rotation matrix."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True).clip(1e-12)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def axisangle_to_matrix(v: np.ndarray) -> np.ndarray:
    """(3,) axis-angle -> (3, 3) (Rodrigues)."""
    v = np.asarray(v, dtype=np.float64)
    th = np.linalg.norm(v)
    if th < 1e-12:
        return np.eye(3)
    k = v / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def rot6d(R: np.ndarray) -> np.ndarray:
    """Zhou et al. 6-d rotation: the first two columns of R, (..., 3, 3) -> (..., 6)."""
    return np.concatenate([R[..., :, 0], R[..., :, 1]], -1)


def rot6d_to_matrix(d6: np.ndarray) -> np.ndarray:
    """Inverse of `rot6d` by Gram-Schmidt (Zhou et al.), (..., 6) -> (..., 3, 3)."""
    a, b = d6[..., :3], d6[..., 3:]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - (x * b).sum(-1, keepdims=True) * x
    y = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.stack([x, y, np.cross(x, y)], -1)


def normalize_position(xyz: np.ndarray, surface_z: float) -> np.ndarray:
    """World xyz (m) -> the workspace box in [-1, 1]^3 (clipped); see the module docstring."""
    xyz = np.asarray(xyz, dtype=np.float64)
    lo = np.array([-WORKSPACE_XY, -WORKSPACE_XY, surface_z + WORKSPACE_Z[0]])
    hi = np.array([WORKSPACE_XY, WORKSPACE_XY, surface_z + WORKSPACE_Z[1]])
    return np.clip(2 * (xyz - lo) / (hi - lo) - 1, -1, 1)


def pose9(xyz: np.ndarray, R: np.ndarray, surface_z: float) -> np.ndarray:
    """[normalized position (3) | rot6d (6)]."""
    return np.concatenate([normalize_position(xyz, surface_z), rot6d(R)])


def normalize_camera_position(xyz: np.ndarray) -> np.ndarray:
    """Camera-frame xyz (m) -> `CAMERA_BOX` in [-1, 1]^3 (clipped); pose_source="camera"."""
    lo, hi = np.array(CAMERA_BOX, dtype=np.float64).T
    return np.clip(2 * (np.asarray(xyz, dtype=np.float64) - lo) / (hi - lo) - 1, -1, 1)


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Metric depth (C, C) of an upright image + pinhole K (3, 3) -> camera-frame points (C, C, 3) (m):
    pixel (row v, column u) sees ((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, 1) * depth."""
    d = np.asarray(depth, dtype=np.float64)
    v, u = np.mgrid[0:d.shape[0], 0:d.shape[1]]
    return np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * d, (v + 0.5 - K[1, 2]) / K[1, 1] * d, d], -1)


def camera_position(points: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
    """Camera-frame position of an object: the mean of its mask's back-projected points; None if the mask is empty."""
    m = np.asarray(mask, dtype=bool)
    return points[m].mean(0) if m.any() else None


# ---- mask-shape descriptor (15-d) ---------------------------------------------------------------
def _hull_area(points: np.ndarray) -> float:
    """Area of the convex hull of (n, 2) integer points (Andrew's monotone chain + shoelace), exact: the chain
    runs on Python ints (a mask's hull is built for every slot of every frame, so numpy scalars would cost)."""
    pts = sorted({(int(x), int(y)) for x, y in np.asarray(points).tolist()})  # by x, then y
    if len(pts) < 3:
        return 0.0

    def half(seq):
        h: list = []
        for p in seq:
            while len(h) >= 2 and ((h[-1][0] - h[-2][0]) * (p[1] - h[-2][1])
                                   - (h[-1][1] - h[-2][1]) * (p[0] - h[-2][0])) <= 0:
                h.pop()
            h.append(p)
        return h

    hull = half(pts)[:-1] + half(pts[::-1])[:-1]
    twice = sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(hull, hull[1:] + hull[:1], strict=True))
    return 0.5 * abs(twice)


def shape_descriptor(mask: np.ndarray) -> np.ndarray:
    """(C, C) bool mask -> (15,) descriptor (module docstring); zeros for an empty mask.

    Coordinates are normalized to [-1, 1] (x right, y down); moments and axis lengths are in those units.
    """
    mask = np.asarray(mask, dtype=bool)
    C = mask.shape[0]
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return np.zeros(15, dtype=np.float32)
    u = (xs + 0.5) / C * 2 - 1  # pixel centres in [-1, 1]
    v = (ys + 0.5) / C * 2 - 1
    cx, cy = u.mean(), v.mean()
    bbox = [xs.min() / C * 2 - 1, ys.min() / C * 2 - 1, (xs.max() + 1) / C * 2 - 1, (ys.max() + 1) / C * 2 - 1]
    mu20, mu02, mu11 = ((u - cx) ** 2).mean(), ((v - cy) ** 2).mean(), ((u - cx) * (v - cy)).mean()
    theta2 = np.arctan2(2 * mu11, mu20 - mu02)
    tr, det = mu20 + mu02, mu20 * mu02 - mu11**2
    disc = np.sqrt(max(tr * tr / 4 - det, 0.0))
    major, minor = 2 * np.sqrt(max(tr / 2 + disc, 0.0)), 2 * np.sqrt(max(tr / 2 - disc, 0.0))
    area = len(xs) / (C * C)
    # convexity: pixel area over the convex-hull area of the pixels' corners (1 for a rectangle)
    # the hull only needs each row's leftmost and rightmost pixel corners (np.nonzero runs row by row, columns rising)
    rows, first = np.unique(ys, return_index=True)
    left = xs[first]
    right = xs[np.r_[first[1:], len(xs)] - 1] + 1
    corners = np.concatenate([np.stack([left, rows], 1), np.stack([left, rows + 1], 1),
                              np.stack([right, rows], 1), np.stack([right, rows + 1], 1)])
    convexity = len(xs) / max(_hull_area(corners), 1.0)
    out = [cx, cy, *bbox, mu20, mu02, mu11, np.cos(theta2), np.sin(theta2), major, minor, area, convexity]
    return np.asarray(out, dtype=np.float32)


# ---- raw slot layout ----------------------------------------------------------------------------
def raw_slot_layout(cfg: Config) -> dict[str, slice]:
    """Where each piece sits in raw_k^t: feature | pose | label | shape | flags (paper 256+9+256+15+4 = 540)."""
    widths = [("feature", cfg.feat_proj_dim), ("pose", cfg.pose_dim), ("label", cfg.label_dim),
              ("shape", cfg.shape_dim), ("flags", cfg.raw_extra_dim)]
    out, i = {}, 0
    for name, w in widths:
        out[name] = slice(i, i + w)
        i += w
    assert i == cfg.raw_dim, (i, cfg.raw_dim)
    return out


FLAGS = ("valid", "visible", "robot", "named")


# ---- the episode-level object -------------------------------------------------------------------
def _check_obs(cfg: Config, obs: dict, need_seg: bool = True) -> None:
    C = cfg.camera_size
    for key in ("agentview_rgb", "seg", "seg_names", "object_poses", "state"):
        if key not in obs and (need_seg or key != "seg"):
            raise ValueError(f"perception: observation lacks key '{key}'")
    rgb, seg = np.asarray(obs["agentview_rgb"]), np.asarray(obs.get("seg", np.zeros((C, C), np.int32)))
    if rgb.shape != (C, C, 3):
        raise ValueError(f"perception: 'agentview_rgb' has shape {rgb.shape}, expected ({C}, {C}, 3) "
                         f"(cfg.camera_size={C})")
    if seg.shape != (C, C):
        raise ValueError(f"perception: 'seg' has shape {seg.shape}, expected ({C}, {C})")
    state = np.asarray(obs["state"], dtype=np.float64)
    if state.shape != (7,) or not np.isfinite(state).all():
        raise ValueError(f"perception: 'state' must be 7 finite numbers, got {state}")
    if cfg.pose_source == "camera":
        for key in ("agentview_depth", "agentview_intrinsics"):
            if key not in obs:
                raise ValueError(f"perception: pose_source='camera' needs '{key}' in the observation (LiberoEnv "
                                 f"renders it when cfg.pose_source == 'camera', or with depth=True; an env with "
                                 f"cameras=False has none; a demo file has none: build_cache renders it)")
        depth, K = np.asarray(obs["agentview_depth"]), np.asarray(obs["agentview_intrinsics"])
        if depth.shape != (C, C) or not np.isfinite(depth).all():
            raise ValueError(f"perception: 'agentview_depth' must be ({C}, {C}) finite metric depths, got shape "
                             f"{depth.shape}")
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"perception: 'agentview_intrinsics' must be a 3x3 pinhole matrix, got {K}")


class EpisodePerception:
    """Frozen perception of one episode: `reset(obs, suite, task_id)` at t=0, then `frame(obs)` per step.

    reset parses the instruction (path T1), grounds its phrases in the scene at t=0, fixes the slot order
    and caches addr_in = [label | f^(0)]. frame(obs) returns the frame's slots (see `frame`).
    `backend` names the stand-ins that produced the slots, and the privileged-perception switches
    (cfg.pose_source, slot_source, roles_from; module docstring).
    """

    def __init__(self, cfg: Config, vq, labels: LabelEncoder | None = None):
        if cfg.mask_backend != "sim":
            raise ValueError(f"config field 'mask_backend': {cfg.mask_backend!r} (SAM 3) has no offline weights; "
                             "use mask_backend='sim'")
        self.cfg, self.vq = cfg, vq
        self.labels = labels if labels is not None else LabelEncoder(cfg)
        self.layout = raw_slot_layout(cfg)
        self.backend = {"masks": MASK_BACKEND, "features": getattr(vq, "backend", type(vq).__name__),
                        "labels": self.labels.backend}
        if nonprivileged(perception_inputs(cfg)):
            self.backend["privileged"] = perception_inputs(cfg)
        self.slot_names: list[str] = []

    # ---- t = 0 ----------------------------------------------------------------------------------
    def reset(self, obs: dict, suite: str | None = None, task_id: int | None = None,
              instruction: str | None = None, bddl: dict | None = None) -> dict:
        """Start an episode from its first observation. Give (suite, task_id) or a parsed `bddl` dict.

        Returns the t=0 frame dict (as `frame`).
        """
        cfg = self.cfg
        _check_obs(cfg, obs)
        if bddl is None:
            if suite is None or task_id is None:
                raise ValueError("EpisodePerception.reset: give (suite, task_id) or bddl")
            bddl = task_info(suite, int(task_id))
        text = instruction or obs.get("instruction") or (bddl.language if hasattr(bddl, "language") else "")
        if cfg.roles_from == "instruction":  # the instruction alone: the BDDL only says what the scene holds
            self.parse = parse_instruction(text, without_goal(bddl))
            self.parse["target"], self.parse["reference"] = instruction_roles(self.parse)
        else:
            self.parse = parse_instruction(text, bddl)
        seg_names = list(obs["seg_names"])
        poses = {k: np.asarray(v, dtype=np.float64) for k, v in obs["object_poses"].items()}
        scene = [n for n in seg_names[1:] if not is_robot(n) and n in poses]
        for n in scene:
            if not np.isfinite(poses[n]).all():
                raise ValueError(f"perception: NaN/inf in the pose of '{n}' at t=0")
        seg0 = np.asarray(obs["seg"])
        mask0 = {n: seg0 == seg_names.index(n) for n in scene}  # each object's t=0 mask, read three ways below
        seen = {n for n in scene if mask0[n].any()}
        if cfg.slot_source == "visible":  # what a segmenter finds in the first frame
            scene = [n for n in scene if n in seen]
        if cfg.pose_source == "camera":  # the t=0 decisions read the camera estimates too
            pts = backproject(obs["agentview_depth"], np.asarray(obs["agentview_intrinsics"], dtype=np.float64))
            est = {n: camera_position(pts, mask0[n]) for n in scene}
            where = {n: (e if e is not None else np.full(3, FAR)) for n, e in est.items()}
        else:
            where = {n: poses[n][:3] for n in scene}
        cols = {n: float(np.nonzero(mask0[n])[1].mean()) for n in scene if n in seen}
        ground = disambiguate(self.parse, where, image_x=cols)  # raises if a phrase is absent
        for ph, g in ground.items():
            pinned = self.parse["instances"].get(ph)
            if pinned is not None and pinned != g["instance"]:
                warnings.warn(f"phrase {ph!r}: the t=0 relation picks {g['instance']}, the BDDL names {pinned}",
                              stacklevel=2)
        self.grounding = ground
        inst_phrase: dict[str, str] = {}
        for ph in self.parse["noun_phrases"]:
            inst_phrase.setdefault(ground[ph]["instance"], ph)
        target = ground[self.parse["target"]]["instance"]
        reference = ground[self.parse["reference"]]["instance"] if self.parse["reference"] else None
        order = [target] + ([reference] if reference and reference != target else [])
        order += sorted(n for n in scene if n not in order)
        named = set(inst_phrase)
        if len(order) > cfg.n_max:
            n_named = len([n for n in order if n in named])
            if n_named > cfg.n_max:
                raise ValueError(f"perception: the instruction names {n_named} objects but N_max={cfg.n_max}")
            distract = [n for n in order if n not in named]
            far = sorted(distract, key=lambda n: -np.linalg.norm(where[n][:2] - where[target][:2]))
            drop = set(far[: len(order) - cfg.n_max])
            warnings.warn(f"perception: {len(order)} objects > N_max={cfg.n_max}; dropping the distractors farthest "
                          f"from the target: {sorted(drop)}", stacklevel=2)
            order = [n for n in order if n not in drop]
        self.slot_names = ["robot"] + order + [""] * (cfg.n_max - len(order))  # (S,)
        self.named = [False] + [n in named for n in order] + [False] * (cfg.n_max - len(order))
        self.slot_phrases = [ROBOT_PHRASE] + [inst_phrase.get(n, UNKNOWN) for n in order] + [""] * (cfg.n_max - len(order))
        self.surface_z = float(min(poses[n][2] for n in scene)) if scene else 0.0
        S = cfg.n_slots
        self.valid = np.array([True] + [True] * len(order) + [False] * (cfg.n_max - len(order)))  # (S,)
        self.role = np.where(self.valid, ROLE_OBJECT, ROLE_PAD)
        self.role[0] = ROLE_ROBOT
        has_ref = bool(reference) and reference != target and reference in order
        self.role_target = np.array([1, 2 if has_ref else -1])
        self.distractor_mask = self.valid.copy()
        self.distractor_mask[:3] = False
        if not has_ref and S > 2:
            self.distractor_mask[2] = self.valid[2]
        lab = self.labels([p for p in self.slot_phrases if p])  # (n_valid, label_dim)
        self.label = torch.zeros(S, cfg.label_dim)
        self.label[torch.from_numpy(self.valid)] = lab.float()
        first = self.frame(obs)
        self.addr_in = torch.cat([self.label, first["feat"]], -1)  # (S, addr_in_dim), [label | f^(0)]
        first["addr_in"] = self.addr_in
        return first

    # ---- every frame ----------------------------------------------------------------------------
    def frames(self, obs_list: list[dict]) -> dict[str, torch.Tensor]:
        """Batched `frame` over N observations: every value gets a leading N axis.

        Without slots (`cfg.use_slots` False: the holistic baseline reads the VQ codes, not the slot rows) an
        observation may come without 'seg' (the evaluation renders none after the first frame): its masks, and so
        its shape descriptors, pooled features and visibility, are then all zeros."""
        if not self.slot_names:
            raise RuntimeError("EpisodePerception: call reset(obs, suite, task_id) first")
        cfg = self.cfg
        S, C = cfg.n_slots, cfg.camera_size
        for obs in obs_list:
            _check_obs(cfg, obs, need_seg=cfg.use_slots)
        N = len(obs_list)
        masks = np.zeros((N, S, C, C), dtype=bool)
        pose = np.zeros((N, S, cfg.pose_dim), dtype=np.float32)
        shape = np.zeros((N, S, cfg.shape_dim), dtype=np.float32)
        camera = cfg.pose_source == "camera"
        for i, obs in enumerate(obs_list):
            seg = np.asarray(obs["seg"]) if "seg" in obs else None
            ids = {n: k for k, n in enumerate(obs["seg_names"])} if seg is not None else {}
            robot_ids = [k for n, k in ids.items() if is_robot(n)]
            masks[i, 0] = np.isin(seg, robot_ids) if seg is not None else False
            st = np.asarray(obs["state"], dtype=np.float64)
            pose[i, 0] = pose9(st[:3], axisangle_to_matrix(st[3:6]), self.surface_z)
            if camera:
                pts = backproject(obs["agentview_depth"], np.asarray(obs["agentview_intrinsics"], dtype=np.float64))
            for k, name in enumerate(self.slot_names[1:], start=1):
                if not name:
                    continue
                if name in ids:
                    masks[i, k] = seg == ids[name]
                if camera:  # position from mask + depth, no orientation estimate; zeros where the mask is empty
                    xyz = camera_position(pts, masks[i, k])
                    if xyz is not None:
                        pose[i, k, :3] = normalize_camera_position(xyz)
                    continue
                p = obs["object_poses"].get(name)
                if p is None:
                    raise ValueError(f"perception: 'object_poses' lacks '{name}' (tracked since t=0)")
                p = np.asarray(p, dtype=np.float64)
                if p.shape != (7,) or not np.isfinite(p).all():
                    raise ValueError(f"perception: pose of '{name}' must be 7 finite numbers, got {p}")
                pose[i, k] = pose9(p[:3], quat_wxyz_to_matrix(p[3:]), self.surface_z)
            for k in range(S):
                shape[i, k] = shape_descriptor(masks[i, k])
        img = preprocess(np.stack([np.asarray(o["agentview_rgb"]) for o in obs_list]), cfg.image_size)
        m = torch.from_numpy(masks).float()  # (N, S, C, C)
        if C != cfg.image_size:
            m = F.interpolate(m, size=(cfg.image_size, cfg.image_size), mode="area")
        codes, feat = self.vq.tokenize(img, m)  # (N, K), (N, S, feat_proj_dim); zero where the mask is empty
        feat = feat.float()
        valid = torch.from_numpy(self.valid)
        visible = torch.from_numpy(masks.any((-1, -2))) & valid  # (N, S)
        flags = torch.stack([valid.expand(N, S), visible, torch.zeros(N, S, dtype=torch.bool),
                             torch.tensor(self.named).expand(N, S)], -1).float()
        flags[:, 0, 2] = 1.0  # is robot
        pose_t, shape_t = torch.from_numpy(pose), torch.from_numpy(shape)
        raw = torch.cat([feat, pose_t, self.label.expand(N, S, -1), shape_t, flags], -1)  # (N, S, raw_dim)
        raw = raw * valid[None, :, None]  # padding slots are all zeros
        return {"raw": raw, "pose": pose_t * valid[None, :, None], "valid": valid.expand(N, S).clone(),
                "visible": visible, "role": torch.from_numpy(self.role).long().expand(N, S).clone(),
                "feat": feat * valid[None, :, None], "vq": codes.long()}

    def frame(self, obs: dict) -> dict[str, torch.Tensor]:
        """One frame: raw (S, raw_dim), pose (S, 9), valid (S,), visible (S,), role (S,), feat (S, feat_proj_dim),
        vq (K,). (`addr_in` (S, addr_in_dim) is cached at reset.)"""
        return {k: v[0] for k, v in self.frames([obs]).items()}

    def describe(self) -> list[dict]:
        """One row per slot: name, phrase, role, valid (for tables in the notebook)."""
        return [{"slot": k, "instance": n or "(padding)", "phrase": p, "role": ["robot", "object", "padding"][r],
                 "named": nm} for k, (n, p, r, nm) in enumerate(zip(self.slot_names, self.slot_phrases, self.role,
                                                                     self.named, strict=True))]


__all__ = ["EpisodePerception", "LanguageError", "raw_slot_layout", "shape_descriptor", "pose9", "rot6d",
           "rot6d_to_matrix", "quat_wxyz_to_matrix", "axisangle_to_matrix", "normalize_position", "FLAGS",
           "normalize_camera_position", "backproject", "camera_position", "CAMERA_BOX"]


# ---- notebook 02 exercises ----------------------------------------------------------------------
def _register_exercises() -> None:
    from .exercises import exercise

    @exercise("02.shape_area", "The 15-d shape descriptor of a 4x8-pixel rectangle in a 16x16 mask: what is its area entry?",
              tol=1e-6)
    def _shape_area() -> float:
        m = np.zeros((16, 16), bool)
        m[4:8, 2:10] = True
        return float(shape_descriptor(m)[13])


_register_exercises()
