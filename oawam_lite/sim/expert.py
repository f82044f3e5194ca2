"""Scripted expert on privileged state: the kit's source of demonstrations (docs/design.md §4).

The paper trains on LIBERO's human demonstrations (§4); they cannot be fetched offline,
so the kit writes its own with this expert. It reads privileged simulator state (object
collision geometry, fixture sites, the BDDL goal) and emits OSC_POSE delta actions
(dx, dy, dz in [-1, 1] x 5 cm, drot in [-1, 1] x 0.5 rad, gripper -1 open / +1 close),
the same action space a policy uses.

What made it work (docs/simulator.md): plan from the collision geometry's vertices in the
world frame (body frames are rotated), wait for objects to settle after a reset, choose
among several grasp yaws the one whose fingers clear neighbouring objects, and lower the
object inside the container's `contain_region` before opening.

A plan is a sequence of primitives (generators yielding actions); `ScriptedExpert.act()`
advances it one step. `success_table` measures the expert per task over seeds.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import OSC_POS_SCALE, OSC_ROT_SCALE, SUITE_MAX_STEPS, Config
from ..util import atomic_write
from .settle import EXPERT_SETTLE_STEPS

POS_SCALE, ROT_SCALE = OSC_POS_SCALE, OSC_ROT_SCALE  # m, rad per unit action (config: robosuite OSC_POSE)
OPEN, CLOSE = -1.0, 1.0
MAX_OPENING = 0.075  # widest object extent the Panda hand can close across (m)
PUSH_TILT = np.radians(35.0)  # the pushing hand's tilt towards the push (`_pushing_hand`)
PUSH_LEAD = 0.013 * np.cos(PUSH_TILT) + 0.009 * np.sin(PUSH_TILT)  # its fingertips' leading face ahead of the grip site


@dataclass(frozen=True)
class ExpertParams:
    """Gains and clearances of the scripted expert (metres, steps at 20 Hz)."""

    # wait after reset for objects to fall and settle: 15, recorded as every demo's leading no-op frames; not the
    # evaluation's 10 (sim/settle.py says why the two differ)
    settle_steps: int = EXPERT_SETTLE_STEPS
    kp_pos: float = 1.6  # action = kp * error / POS_SCALE
    kp_rot: float = 1.5
    v_max: float = 1.0  # |action| cap while moving freely
    v_carry: float = 0.7  # cap while carrying an object
    hover: float = 0.08  # approach height above an object's top
    grip_steps: int = 12  # steps to close or open the gripper
    grasp_depth: float = 0.035  # grasp this far below a tall object's top
    min_grasp_height: float = 0.012  # grip site at least this far above an object's bottom
    release_clearance: float = 0.025  # object bottom this far above a region's floor at release
    tol: float = 0.008  # position tolerance of a waypoint
    max_wait: int = 60  # step cap of one waypoint
    # push flat, wide objects (plates) to a region of their own surface instead of pinching their rim: off, because
    # it does worse (libero_goal 5, seeds 10000-10019, 2026-12-24: 9/20 pushed vs 13/20 carried; the straight push
    # line shoves the neighbours, docs/simulator.md). `drag_flat` below takes such objects when this is off
    push_flat: bool = False
    # drag flat, wide objects to a region of their own surface with the rim pinched, sliding on the table, instead
    # of lifting them (`drag`): a rim pinch of LIBERO's 11 g plate grips it but lets it swing down when lifted.
    # libero_goal 5, seeds 10000-10019, 2026-12-24: 20/20 dragged (129-220 steps, mean 180) vs 13/20 carried
    drag_flat: bool = True
    # take an object out of a drawer's sweep before opening it (libero_goal 3: the bowl under the top drawer) with
    # `drag` (rim pinched, slid on the table) instead of `push` (closed fingers behind it). An opening over the bowl
    # and a slide from under it after does not work: the 20 cm hand and the arm above it meet the open drawer
    sweep_drag: bool = True
    push_stall_steps: int = 20  # a push that moved the object < 5 mm in this many steps re-approaches at another contact
    # put things "in" a roofed region through its open side (`insert_side`: libero_10 9, the microwave). It did not
    # work before `widen_door` (seed 10000, 0/2 traces, 2026-12-21: the open door at -1.31 rad leant into the approach
    # and left the 20 cm-long hand a ~1 cm corridor); with the door pushed open to -1.84 rad first, 10/10 on seeds
    # 10000-10009 (state-only traces, 2026-12-22). Regions without a roof (baskets, plates, drawers) are not affected
    side_insert: bool = True
    # before a side insertion, push the region owner's door (if it has one) further open (`widen_door`)
    widen_door: bool = True
    # where a region's extent comes from: "libero" reads LIBERO's own region sizes (`object_sites_dict[site].size`,
    # what its success check reads), with cameras or not. "model" reads MuJoCo's site_size, which robosuite shrinks
    # to 1e-8 in every env with segmentation cameras (robot_env.py: "a hacky way to prevent them from being rendered
    # in the segmentation mask"), so with cameras an "in" region's floor is its centre and a push goal box a point:
    # every demo set before 2026-12-18 was made that way (demo files record it: data.attrs['expert_site_sizes'])
    site_sizes: str = "libero"


# ---------------------------------------------------------------------------------- geometry
def _geom_points(m, d, g: int) -> np.ndarray:
    """World-frame points of one collision geom: box corners, mesh vertices, or a cylinder hull."""
    import mujoco

    pos, mat, size = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
    t = m.geom_type[g]
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        s = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        local = s * size
    elif t == mujoco.mjtGeom.mjGEOM_MESH:
        mid = m.geom_dataid[g]
        a, n = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
        local = m.mesh_vert[a:a + n].astype(float)
        if n > 400:
            local = local[:: n // 400 + 1]
    elif t in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
        ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        r, h = size[0], size[1] + (size[0] if t == mujoco.mjtGeom.mjGEOM_CAPSULE else 0)
        ring = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
        local = np.concatenate([np.c_[ring, np.full(12, -h)], np.c_[ring, np.full(12, h)]])
    elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
        s = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        local = s * size[0]
    else:
        local = np.zeros((1, 3))
    return pos + local @ mat.T


def _solid_points(env, name: str, step: float = 0.006) -> np.ndarray:
    """World points filling `name`'s collision geoms: box geoms as a grid of `step` (at most 12 a side), others as
    `_geom_points`."""
    import mujoco

    m, d = env.sim.model._model, env.sim.data._data
    out = []
    for g in collision_geoms(m, object_bodies(env, name)):
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            size = m.geom_size[g]
            n = np.clip(np.ceil(2 * size / step).astype(int) + 1, 2, 12)
            grid = np.stack(np.meshgrid(*[np.linspace(-size[i], size[i], n[i]) for i in range(3)], indexing="ij"), -1)
            out.append(d.geom_xpos[g] + grid.reshape(-1, 3) @ d.geom_xmat[g].reshape(3, 3).T)
        else:
            out.append(_geom_points(m, d, g))
    return np.concatenate(out) if out else object_points(env, name)


def body_subtree(m, root: int) -> list[int]:
    """Body ids of `root` and all its descendants."""
    out = []
    for b in range(m.nbody):
        a = b
        while a not in (0, root):
            a = m.body_parentid[a]
        if a == root:
            out.append(b)
    return out


def object_bodies(env, name: str) -> set[int]:
    """Body ids of object or fixture `name` (its whole subtree)."""
    m, raw = env.sim.model._model, env.raw
    obj = raw.objects_dict.get(name) or raw.fixtures_dict.get(name)
    return set(body_subtree(m, m.body(obj.root_body).id))


def object_points(env, name: str) -> np.ndarray:
    """(P, 3) world points of `name`'s collision geoms (its whole body subtree)."""
    m, d = env.sim.model._model, env.sim.data._data
    bodies = object_bodies(env, name)
    pts = [_geom_points(m, d, g) for g in collision_geoms(m, bodies)]
    if not pts:  # visual-only objects: use every geom
        pts = [_geom_points(m, d, g) for g in range(m.ngeom) if m.geom_bodyid[g] in bodies]
    return np.concatenate(pts)


def xy_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre (2,), principal axes (2, 2) rows major/minor, extents (2,) of points' xy footprint."""
    xy = points[:, :2]
    mu = xy.mean(0)
    cov = np.cov((xy - mu).T) + 1e-9 * np.eye(2)
    w, v = np.linalg.eigh(cov)
    axes = v[:, ::-1].T  # major first
    proj = (xy - mu) @ axes.T
    lo, hi = proj.min(0), proj.max(0)
    centre = mu + ((lo + hi) / 2) @ axes
    return centre, axes, hi - lo


def site_box(env, site: str, sizes: str = "model") -> tuple[np.ndarray, np.ndarray]:
    """(centre (3,), world half-extents (3,)) of a site, as LIBERO's `in_box` treats it. `sizes`: "model" (MuJoCo's
    site_size: 1e-8 in an env with segmentation cameras) or "libero" (LIBERO's own size of the region, cameras or
    not; `ExpertParams.site_sizes` says why both exist)."""
    m, d = env.sim.model._model, env.sim.data._data
    sid = m.site(site).id
    mat = d.site_xmat[sid].reshape(3, 3)
    if sizes == "model":
        size = m.site_size[sid]
    elif sizes == "libero":
        region = env.raw.object_sites_dict.get(site)
        if region is None:
            raise KeyError(f"site_box: {site!r} is not one of LIBERO's regions ({sorted(env.raw.object_sites_dict)})")
        size = np.asarray(region.size, dtype=np.float64)
    else:
        raise ValueError(f"site_box: sizes must be 'model' or 'libero', got {sizes!r}")
    return np.array(d.site_xpos[sid]), np.abs(mat @ size)


def collision_geoms(m, bodies: set[int] | None = None, exclude: set[int] = frozenset()) -> list[int]:
    """Collision geoms (contype or conaffinity set) of `bodies` (None: every body) outside `exclude`."""
    return [g for g in range(m.ngeom) if m.geom_contype[g] + m.geom_conaffinity[g] > 0
            and (bodies is None or m.geom_bodyid[g] in bodies) and m.geom_bodyid[g] not in exclude]


class Obstacles:
    """The scene's collision geometry (minus excluded bodies) for clearance and height queries.

    Boxes are kept as boxes (exact point distances: cabinet walls and drawer fronts are thin boxes whose
    eight corners say little about where they are); other geoms as their world-frame points.
    """

    def __init__(self, env, exclude_bodies: set[int], min_top: float = -np.inf) -> None:
        import mujoco

        m, d = env.sim.model._model, env.sim.data._data
        self.boxes, self.clouds = [], []
        for g in collision_geoms(m, exclude=exclude_bodies):
            pts = _geom_points(m, d, g)
            if pts[:, 2].max() <= min_top or m.geom_bodyid[g] == 0 and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
                continue
            lo, hi = pts.min(0), pts.max(0)
            if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
                self.boxes.append((np.array(d.geom_xpos[g]), d.geom_xmat[g].reshape(3, 3).copy(),
                                   np.array(m.geom_size[g]), lo, hi, g))
            else:
                self.clouds.append((pts, lo, hi, g))

    def clearance(self, q: np.ndarray, cap: float = 0.1) -> float:
        """Smallest distance (m, at most `cap`) from any point of `q` (N, 3) to the obstacles."""
        qlo, qhi = q.min(0) - cap, q.max(0) + cap
        best = cap
        for pos, mat, size, lo, hi, _g in self.boxes:
            if np.any(lo > qhi) or np.any(hi < qlo):
                continue
            local = np.abs((q - pos) @ mat)
            best = min(best, float(np.min(np.linalg.norm(np.maximum(local - size, 0.0), axis=1))))
        for pts, lo, hi, _g in self.clouds:
            if np.any(lo > qhi) or np.any(hi < qlo):
                continue
            sel = pts[np.all((pts > qlo) & (pts < qhi), axis=1)]
            if len(sel):
                best = min(best, float(np.min(np.linalg.norm(q[:, None] - sel[None], axis=-1))))
        return best

    def depth(self, q: np.ndarray) -> float:
        """How deep (m) the deepest point of `q` (N, 3) lies inside any of the boxes (0: none inside; other geoms are
        not counted)."""
        qlo, qhi = q.min(0), q.max(0)
        best = 0.0
        for pos, mat, size, lo, hi, _g in self.boxes:
            if np.any(lo > qhi) or np.any(hi < qlo):
                continue
            local = np.abs((q - pos) @ mat)
            best = max(best, float(np.max(np.min(size - local, axis=1))))
        return best

    def top_along(self, a: np.ndarray, b: np.ndarray, radius: float) -> float:
        """Highest obstacle top whose footprint comes within `radius` of the xy segment a -> b (-inf: none)."""
        n = max(2, int(np.linalg.norm(b - a) / 0.01) + 1)
        path = a[None] + np.linspace(0, 1, n)[:, None] * (b - a)[None]
        top = -np.inf
        for pos, mat, size, _lo, hi, _g in self.boxes:
            if hi[2] <= top:
                continue
            q = np.c_[path, np.full(n, pos[2])]
            local = np.abs((q - pos) @ mat)
            if np.min(np.linalg.norm(np.maximum(local - size, 0.0), axis=1)) < radius:
                top = hi[2]
        for pts, _lo, hi, _g in self.clouds:
            if hi[2] <= top:
                continue
            d2 = np.min(np.linalg.norm(pts[:, None, :2] - path[None], axis=-1), axis=1)
            near = d2 < radius
            if near.any():
                top = max(top, float(pts[near, 2].max()))
        return top


def _inside_goal(c: np.ndarray, goal: np.ndarray, half: np.ndarray) -> bool:
    """Whether a pushed or dragged object's centre `c` (xy) lies 1.2 cm inside a goal box (centre `goal`,
    half-extents `half`; 5 mm where the box is narrower than that)."""
    return bool(np.all(np.abs(goal[:2] - c) < np.maximum(half[:2] - 0.012, 0.005)))


def _wrap_pi(a: float) -> float:
    """Angle difference of two directions, in [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def _wrap_half_pi(a: float) -> float:
    """Angle difference of two undirected axes, in (-pi/2, pi/2]."""
    return (a + np.pi / 2) % np.pi - np.pi / 2


# ---------------------------------------------------------------------------------- the expert
class ScriptedExpert:
    """Privileged-state expert for one LiberoEnv episode. Call `act()` once per step."""

    def __init__(self, env, params: ExpertParams | None = None) -> None:
        self.env = env
        self.p = params or ExpertParams()
        if self.p.site_sizes not in ("model", "libero"):
            raise ValueError(f"ExpertParams.site_sizes must be 'model' or 'libero', got {self.p.site_sizes!r}")
        self.goal = [tuple(g) for g in env.raw.parsed_problem["goal_state"]]
        self.plan = self._make_plan()
        self.done = False
        self.failed_reason = ""
        self.phase = "settle"  # what the plan is doing now: a timeout names it
        self.rim_tried: list[float] = []  # rim-pinch sides (finger-axis yaw) of the current pick's attempts
        m = env.sim.model._model
        self._hand = m.body(env.raw.robots[0].robot_model.eef_name).id
        self._grip_site = env.raw.robots[0].eef_site_id
        self._fingers = [m.body("gripper0_leftfinger").id, m.body("gripper0_rightfinger").id]
        self._gen = self._run()

    # ------------------------------------------------------------ state readers
    def ee(self) -> np.ndarray:
        return np.array(self.env.sim.data.site_xpos[self._grip_site])

    def finger_axis_angle(self) -> float:
        d = self.env.sim.data
        v = d.xpos[self._fingers[0]] - d.xpos[self._fingers[1]]
        return float(np.arctan2(v[1], v[0]))

    def _robot_root(self) -> int:
        """Body id of the robot's root (its base)."""
        return int(self.env.sim.model._model.body(self.env.raw.robots[0].robot_model.root_body).id)

    def _toward_base(self) -> np.ndarray:
        """Unit xy vector from the grip site towards the robot's base."""
        v = self.env.sim.data.xpos[self._robot_root()][:2] - self.ee()[:2]
        return v / max(np.linalg.norm(v), 1e-9)

    def robot_bodies(self) -> set[int]:
        return set(body_subtree(self.env.sim.model._model, self._robot_root()))

    def hand_points_local(self) -> np.ndarray:
        """(P, 3) points filling the open hand's collision geoms, in the grip-site frame
        (x: finger axis, z: approach direction), measured once from the model with the gripper open."""
        if getattr(self, "_hand_local", None) is None:
            m, d = self.env.sim.model._model, self.env.sim.data._data
            hand = set(body_subtree(m, self._hand))
            site = self.ee()
            fx = d.xpos[self._fingers[0]] - d.xpos[self._fingers[1]]
            fx = fx / np.linalg.norm(fx)
            z = d.xmat[self._hand].reshape(3, 3)[:, 2]
            fx = fx - z * np.dot(fx, z)
            fx /= np.linalg.norm(fx)
            frame = np.stack([fx, np.cross(z, fx), z], axis=1)  # columns: world axes of the site frame
            pts = []
            for g in collision_geoms(m, hand):
                local = (_geom_points(m, d, g) - site) @ frame
                lo, hi = local.min(0), local.max(0)
                n = np.clip(np.ceil((hi - lo) / 0.012).astype(int) + 1, 2, 12)
                grid = np.stack(np.meshgrid(*[np.linspace(lo[i], hi[i], n[i]) for i in range(3)], indexing="ij"), -1)
                pts.append(grid.reshape(-1, 3))  # the geom's box in the site frame, filled (thin walls fall between vertices)
            self._hand_local = np.concatenate(pts)
        return self._hand_local

    def hand_points(self, grip: np.ndarray, yaw: float) -> np.ndarray:
        """World points of the open hand pointing down with its grip site at `grip` and finger axis `yaw`."""
        fx = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        z = np.array([0.0, 0.0, -1.0])
        return grip + self.hand_points_local() @ np.stack([fx, np.cross(z, fx), z])

    def hand_points_rot(self, grip: np.ndarray, r: np.ndarray) -> np.ndarray:
        """World points of the open hand with its grip site at `grip` and rotation `r` (columns: the hand's x, y
        (finger axis) and z (approach) axes, as `_pushing_hand` gives)."""
        y, z = r[:, 1], r[:, 2]
        return grip + self.hand_points_local() @ np.stack([y, np.cross(z, y), z])

    def gripper_width(self) -> float:
        d = self.env.sim.data
        return float(np.linalg.norm(d.xpos[self._fingers[0]] - d.xpos[self._fingers[1]]))

    # ------------------------------------------------------------ control law
    def _rot_action(self, yaw: float | None) -> np.ndarray:
        """Keep the hand pointing down; turn the finger axis to `yaw` (undirected)."""
        z = self.env.sim.data.xmat[self._hand].reshape(3, 3)[:, 2]
        tilt = np.cross(z, np.array([0.0, 0.0, -1.0]))
        s = np.linalg.norm(tilt)
        err = tilt / s * np.arcsin(min(s, 1.0)) if s > 1e-9 else np.zeros(3)
        if yaw is not None:
            err[2] += _wrap_half_pi(yaw - self.finger_axis_angle())
        return np.clip(self.p.kp_rot * err / ROT_SCALE, -1, 1)

    def _action(self, target: np.ndarray, yaw, grip: float, vmax: float) -> np.ndarray:
        """Delta action towards `target`; `yaw` is a finger-axis angle (hand down) or a (3, 3) hand rotation."""
        dpos = np.clip(self.p.kp_pos * (target - self.ee()) / POS_SCALE, -vmax, vmax)
        rot = self._rot_to(yaw) if isinstance(yaw, np.ndarray) else self._rot_action(yaw)
        return np.concatenate([dpos, rot, [grip]])

    def _rot_to(self, r_des: np.ndarray) -> np.ndarray:
        """Rotation action turning the hand frame to `r_des` (world-frame axis-angle error)."""
        import mujoco

        r = r_des @ self.env.sim.data.xmat[self._hand].reshape(3, 3).T
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(r).reshape(9))
        if q[0] < 0:
            q = -q
        s = np.linalg.norm(q[1:])
        err = q[1:] / s * 2 * np.arctan2(s, q[0]) if s > 1e-9 else np.zeros(3)
        return np.clip(self.p.kp_rot * err / ROT_SCALE, -1, 1)

    # ------------------------------------------------------------ primitives (generators)
    def wait(self, n: int, grip: float) -> Iterator[np.ndarray]:
        for _ in range(n):
            yield np.array([0, 0, 0, 0, 0, 0, grip], float)

    def move(self, target, yaw=None, grip=OPEN, vmax=None, tol=None, max_steps=None) -> Iterator[np.ndarray]:
        target = np.asarray(target, float)
        tol = tol or self.p.tol
        for _ in range(max_steps or self.p.max_wait):
            e = target - self.ee()
            if isinstance(yaw, np.ndarray):
                cur = self.env.sim.data.xmat[self._hand].reshape(3, 3)
                yaw_ok = np.trace(yaw @ cur.T) > 1 + 2 * np.cos(0.08)
            else:
                yaw_ok = yaw is None or abs(_wrap_half_pi(yaw - self.finger_axis_angle())) < 0.05
            if np.linalg.norm(e) < tol and yaw_ok:
                return
            yield self._action(target, yaw, grip, vmax or self.p.v_max)

    def grip(self, value: float, orient=None, steps: int | None = None) -> Iterator[np.ndarray]:
        """Close (+1) or open (-1) in place for `steps` (default `grip_steps`); `orient` as in `_action` (None: hand
        down, yaw free)."""
        ee = self.ee()
        for _ in range(steps or self.p.grip_steps):
            yield self._action(ee, orient, value, 0.3)

    def close_on(self, g: np.ndarray, yaw: float, top: float) -> Iterator[np.ndarray]:
        """The approach of every grasp: over grip site `g` at `hover` above `top` (the object's top), down onto `g`
        at half speed, then close the fingers."""
        yield from self.travel(np.r_[g[:2], top + self.p.hover], yaw, OPEN)
        yield from self.move(g, yaw, OPEN, vmax=0.5, max_steps=40)
        yield from self.grip(CLOSE)

    # ------------------------------------------------------------ grasp planning
    def plan_grasp(self, name: str) -> tuple[np.ndarray, float, np.ndarray]:
        """(grasp position (3,), finger-axis yaw, object points) for picking `name`."""
        env, p = self.env, self.p
        pts = object_points(env, name)
        top, bottom = pts[:, 2].max(), pts[:, 2].min()
        gz = max(bottom + p.min_grasp_height, top - p.grasp_depth)
        # for bowls and other hollow objects, grasp the rim: a point on the footprint's edge
        centre, axes, ext = xy_frame(pts)
        others = [object_points(env, o) for o in list(env.raw.objects_dict) if o != name]
        others = np.concatenate(others) if others else np.zeros((0, 3))
        near = others[(others[:, 2] > gz - 0.03) & (others[:, 2] < gz + 0.12)]
        # fixtures around the object (drawer walls, a cabinet's top, a stove's frame): the whole open hand must clear
        # them; the supports under the object (the table, a drawer's floor) are left out
        objects = set().union(*[object_bodies(env, o) for o in env.raw.objects_dict])
        fixtures = Obstacles(env, self.robot_bodies() | objects, min_top=bottom + 0.005)
        best, best_score = None, -np.inf
        major = np.arctan2(axes[0, 1], axes[0, 0])
        for k, dyaw in enumerate([0.0, 0.35, -0.35, 0.7, -0.7, np.pi / 2]):
            yaw = major + np.pi / 2 + dyaw  # finger axis across the minor extent first
            u = np.array([np.cos(yaw), np.sin(yaw)])
            proj = (pts[:, :2] - centre) @ u
            width = proj.max() - proj.min()
            if width > MAX_OPENING:
                continue
            fingers = centre + np.outer([proj.min() - 0.012, proj.max() + 0.012], u)
            clear = np.min(np.linalg.norm(near[:, None, :2] - fingers[None], axis=-1)) if len(near) else 1.0
            clear = min(clear, fixtures.clearance(self.hand_points(np.r_[centre, gz], yaw)))
            score = min(clear, 0.06) - 0.01 * k - 0.2 * width
            if score > best_score:
                best, best_score = yaw, score
        if best is None and not self._hollow(pts, centre):  # too wide every way and solid (a moka pot): a narrow part
            narrow = self._narrow_grasp(name, pts, gz, centre, near, fixtures)
            if narrow is not None:
                return narrow
        if best is None:  # too wide every way (bowls, plates): pinch the rim
            return self._rim_grasp(pts, centre, near, fixtures)
        g = np.array([centre[0], centre[1], gz])
        # the hand's body (20 cm along the finger axis, 6.4 cm across) over the centre can land on a tall neighbour that
        # the fingertips' check above misses (libero_10 1: the milk carton 9-10 cm beside a 1.8 cm-tall cream cheese box,
        # across its narrow axis, the hand's body 1.6-2.4 cm into it; the hand stalled on the carton's top, 8 cm above
        # the box: "could not lift"). Then: a pinch off the centre along the object, turned, whose whole hand clears the
        # neighbours as well as the fixtures. A grazing overlap is left alone: the hand's corner pushes a round can
        # aside (libero_object 1, the tomato sauce: up to 9 mm over seeds 10000-10019, 20/20 as it is)
        crowd = Obstacles(env, self.robot_bodies() | object_bodies(env, name), min_top=bottom + 0.005)
        if crowd.depth(self.hand_points(g, best)) > 0.012:
            alt = self._narrow_grasp(name, pts, gz, centre, near, crowd, inside=0.008)
            if alt is not None and crowd.clearance(self.hand_points(alt[0], alt[1])) > 0.005:
                return alt
        return g, float(best), pts

    @staticmethod
    def _hollow(pts: np.ndarray, centre: np.ndarray) -> bool:
        """Whether the object is open at the top (a bowl, a plate): its points within 2 cm of its footprint's centre
        stay 1 cm or more below its top."""
        inner = pts[np.linalg.norm(pts[:, :2] - centre, axis=1) < 0.02]
        return len(inner) == 0 or bool(inner[:, 2].max() < pts[:, 2].max() - 0.01)

    def _narrow_grasp(self, name: str, pts: np.ndarray, gz: float, centre: np.ndarray, near: np.ndarray,
                      fixtures: Obstacles, toward: np.ndarray | None = None, inside: float = 0.0):
        """A pinch across a narrow part of a solid object too wide to grip whole (a moka pot's handle): finger axis u
        (12 yaws) through a line offset from the centre (1 cm steps); the object's points in the fingers' slab (1 cm
        either side of the line, from 1 cm below to 3 cm above the grip height) must span under the hand's opening
        less 1.5 cm. Of those, the one nearest the centre whose fingers and open hand clear the rest; None if none.
        `toward` (unit xy): instead the one that lets the object reach furthest past the hand's body the other way
        (the object's centre behind the grip less the hand body's extent ahead of it), gripped at the middle of the
        part in the slab (a mug's handle on the side facing an opening the mug goes through: `insert_side`).
        `inside` > 0: the object's points in the slab must reach that far past the line on both sides (the fingers'
        pads on the object, not on its end: an off-centre pinch of a box, `plan_grasp`)."""
        solid = _solid_points(self.env, name)  # boxes filled: their corners miss a slab through their middle
        band = solid[(solid[:, 2] > gz - 0.01) & (solid[:, 2] < gz + 0.03)]
        if not len(band):
            return None
        best, best_score = None, -np.inf
        for ang in np.linspace(0, np.pi, 12, endpoint=False):
            u, w = np.array([np.cos(ang), np.sin(ang)]), np.array([-np.sin(ang), np.cos(ang)])
            pw, pu = (band[:, :2] - centre) @ w, (band[:, :2] - centre) @ u
            for off in np.arange(-0.1, 0.1001, 0.01):
                sel = np.abs(pw - off) < 0.01
                if sel.sum() < 2:
                    continue
                wide = pw[np.abs(pw - off) < 0.02]  # the box fill's grid is up to 7 mm coarse: look 2 cm either side
                if inside and (wide.min() > off - inside or wide.max() < off + inside):
                    continue
                lo, hi = pu[sel].min(), pu[sel].max()
                if hi - lo > MAX_OPENING - 0.015:
                    continue
                # the fingers' paths down must miss the object's other parts beside the slab
                g = centre + w * (off if toward is None else float(np.mean(pw[sel]))) + u * (lo + hi) / 2
                fingers = g + np.outer([lo - (lo + hi) / 2 - 0.012, hi - (lo + hi) / 2 + 0.012], u)
                rest = solid[(solid[:, 2] > gz - 0.01)]
                hit = np.min(np.linalg.norm(rest[:, None, :2] - fingers[None], axis=-1))
                if hit < 0.008:
                    continue
                clear = np.min(np.linalg.norm(near[:, None, :2] - fingers[None], axis=-1)) if len(near) else 1.0
                clear = min(clear, fixtures.clearance(self.hand_points(np.r_[g, gz], ang)))
                if toward is None:
                    score = min(clear, 0.05) - 0.3 * abs(off)
                else:  # how far the object reaches past the hand's body the other way (into the opening)
                    hp = self.hand_points(np.r_[g, gz], ang)
                    hp = hp[hp[:, 2] > gz + 0.045]  # the hand's body above the fingers
                    score = min(clear, 0.02) + (g - centre) @ toward + float(np.min((hp[:, :2] - g) @ toward))
                if clear > 0.005 and score > best_score:
                    best, best_score = (g, ang), score
        if best is None:
            return None
        g, ang = best
        return np.array([g[0], g[1], gz]), float(ang), pts

    def _rim_grasp(self, pts: np.ndarray, centre: np.ndarray, near: np.ndarray, fixtures: Obstacles):
        """Grip site on the rim wall, fingers radial (either side of the wall), wall nearest the robot first. A retry
        (`pick_place`'s next attempt) takes another side than the pinches that failed (`self.rim_tried`): on a plate's
        sloped rim of overlapping slabs whether a pinch holds changes with the side from one 10-deg step to the next
        (libero_goal 5, seed 10001: 108, 112.5 and 124 deg held, 96, 104, 116, 120 and 135 did not), so the same side
        again fails again."""
        top = pts[:, 2].max()
        gz = max(top - 0.02, pts[:, 2].min() + self.p.min_grasp_height)  # a plate's rim is lower than a bowl's
        rim = pts[pts[:, 2] > top - 0.015]
        base = self.env.sim.data.xpos[self.env.sim.model._model.body(self.env.raw.robots[0].robot_model.root_body).id]
        best, best_score = None, -np.inf
        for ang in np.linspace(0, 2 * np.pi, 16, endpoint=False):
            u = np.array([np.cos(ang), np.sin(ang)])
            r = np.max((rim[:, :2] - centre) @ u)  # outer rim radius along u
            g = centre + u * (r - 0.012)
            fingers = g + np.outer([-0.03, 0.03], u)
            clear = np.min(np.linalg.norm(near[:, None, :2] - fingers[None], axis=-1)) if len(near) else 1.0
            clear = min(clear, fixtures.clearance(self.hand_points(np.r_[g, gz], ang)))
            toward = -np.dot(u, (centre - base[:2]) / max(np.linalg.norm(centre - base[:2]), 1e-6))
            score = min(clear, 0.05) + 0.02 * toward
            if any(abs(_wrap_pi(ang - t)) < np.radians(12) for t in self.rim_tried):
                score -= 1.0  # a side that failed: last
            if score > best_score:
                best, best_score = (g, ang), score
        g, ang = best
        self.rim_tried.append(float(ang))
        return np.array([g[0], g[1], gz]), float(ang), pts

    # ------------------------------------------------------------ plans
    def _make_plan(self) -> list[tuple]:
        plan, closes = [], []
        for g in self.goal:
            pred = g[0].lower()
            if pred == "open" and len(g) == 2 and self._drawer(g[1]) is not None:
                plan.append(("open_drawer", g[1]))
            elif pred in ("in", "on") and len(g) == 3:
                if pred == "in" and self._drawer(g[2]) is not None:
                    plan.append(("open_drawer", g[2]))  # a drawer must be open before anything goes in
                plan.append(("pick_place", g[1], g[2], pred))
            elif pred == "turnon" and len(g) == 2 and self._knob(g[1]) is not None:
                plan.append(("turn_on", g[1]))
            elif pred == "close" and len(g) == 2 and (self._drawer(g[1]) is not None or self._door(g[1]) is not None):
                closes.append(("close", g[1]))
            else:
                plan.append(("unsupported", *g))
        return plan + closes  # close last: the goal may list it first (libero_10 3) but something goes inside first

    def _site_owner(self, site: str):
        """(name, LIBERO object) of the fixture or object whose region `site` is (its name starts with the owner's,
        fixtures looked up first), or (None, None)."""
        raw = self.env.raw
        owner = next((o for o in list(raw.fixtures_dict) + list(raw.objects_dict) if site.startswith(o)), None)
        return owner, (raw.fixtures_dict.get(owner) or raw.objects_dict.get(owner)) if owner is not None else None

    def _drawer(self, site: str):
        """(slide joint id, opening direction (3,), open qpos threshold) of the drawer holding `site`, or None."""
        m = self.env.sim.model._model
        try:
            b = m.site_bodyid[m.site(site).id]
        except KeyError:
            return None
        if m.body_jntnum[b] != 1 or m.jnt_type[m.body_jntadr[b]] != 2:  # a body on one slide joint
            return None
        j = m.body_jntadr[b]
        axis = self.env.sim.data.xmat[b].reshape(3, 3) @ m.jnt_axis[j]
        _, obj = self._site_owner(site)
        opens = getattr(obj, "object_properties", {}).get("articulation", {}).get("default_open_ranges", [-0.16, -0.14])
        sign = -1.0 if max(opens) <= 0 else 1.0  # LIBERO's cabinets open towards negative qpos
        return int(j), sign * axis, float(max(opens) if sign < 0 else min(opens))

    def _widen_drawer(self, site: str) -> Iterator[np.ndarray]:
        """Pull an open drawer further out, up to its stop, when the part of it open from above (`_drawer_opening`) is
        narrower along the slide than the widest object the plan puts in it (plus 1.2 cm): the closed fingers, hand
        down, lowered into that part 1.5 cm behind the drawer's front wall, pull the wall from inside. (libero_10 3:
        the bottom drawer starts open at -0.14 under the middle one, a 9.5 cm gap for a 10.7 cm bowl; its low handle
        is out of reach of the horizontal hand `open_drawer` grips with.)"""
        m, d, env = self.env.sim.model._model, self.env.sim.data._data, self.env
        j, opendir, thresh = self._drawer(site)
        into = [step[1] for step in self.plan if step[0] == "pick_place" and step[2] == site]
        need = max([xy_frame(object_points(env, o))[2].max() + 0.012 for o in into] or [0.0])
        centre, width = self._drawer_opening(site)
        limit = m.jnt_range[j][0] if thresh < 0 else m.jnt_range[j][1]
        room = abs(limit - d.qpos[m.jnt_qposadr[j]]) - 0.002
        if width >= need or room < 0.005:
            return
        self.phase = f"widen {site}"
        u = opendir[:2] / max(np.linalg.norm(opendir[:2]), 1e-9)
        c, half = site_box(env, site, self.p.site_sizes)
        wall = np.concatenate([_geom_points(m, d, g) for g in collision_geoms(m, {m.jnt_bodyid[j]})])
        front = centre + u * (width / 2 - 0.015)  # 1.5 cm inside the front wall
        z = max(c[2] - half[2] + 0.02, wall[:, 2].max() - 0.026)  # the hand's body above the wall's top
        yaw = float(np.arctan2(u[1], u[0])) + np.pi / 2  # finger axis along the wall
        yield from self.travel(np.r_[front, z + 0.08], yaw, CLOSE)
        yield from self.move(np.r_[front, z], yaw, CLOSE, vmax=0.4, max_steps=30)
        pull = min(need - width + 0.005, room)
        start = self.ee()
        for k in range(1, 40):
            yield self._action(start + np.r_[u * min(0.005 * k, pull + 0.01), 0.0], yaw, CLOSE, 0.4)
            if self._drawer_opening(site)[1] >= need or abs(d.qpos[m.jnt_qposadr[j]] - limit) < 0.002:
                break
        yield from self.move(self.ee() + np.r_[0, 0, 0.08], yaw, CLOSE, max_steps=20)

    def _drawer_opening(self, site: str) -> tuple[np.ndarray, float]:
        """(xy centre, length along the opening direction) of the part of drawer region `site` that is open from above:
        the region's box less what lies over it (the drawer or cabinet top above, within 15 cm of the region's floor),
        the drawer's own body, the robot and the objects left out. A bottom drawer under a closed middle one
        (libero_10 3) shows 9.5 cm of its 15 cm at LIBERO's open position: a bowl lowered over the region's centre
        lands on the middle drawer's front, tilted, and jams the drawer when it is pushed shut."""
        env, m, d = self.env, self.env.sim.model._model, self.env.sim.data._data
        j, opendir, _ = self._drawer(site)
        c, half = site_box(env, site, self.p.site_sizes)
        u = opendir[:2] / max(np.linalg.norm(opendir[:2]), 1e-9)
        v = np.array([-u[1], u[0]])
        corners = c[:2] + np.array([[sx * half[0], sy * half[1]] for sx in (-1, 1) for sy in (-1, 1)])
        r_lo, r_hi = (corners @ u).min(), (corners @ u).max()
        w_lo, w_hi = (corners @ v).min() + 0.01, (corners @ v).max() - 0.01
        floor = c[2] - half[2]
        skip = self.robot_bodies() | set(body_subtree(m, m.jnt_bodyid[j]))
        skip |= set().union(*[object_bodies(env, o) for o in env.raw.objects_dict])
        lo = r_lo
        for g in collision_geoms(m, exclude=skip):
            pts = _geom_points(m, d, g)
            pts = pts[(pts[:, 2] > floor + 0.005) & (pts[:, 2] < floor + 0.15)]
            if not len(pts):
                continue
            pu, pv = pts[:, :2] @ u, pts[:, :2] @ v
            if pv.max() < w_lo or pv.min() > w_hi or pu.min() > r_hi or pu.max() < r_lo:
                continue
            lo = max(lo, float(pu.max()))
        lo = min(lo, r_hi)
        centre = c[:2] + u * ((lo + r_hi) / 2 - float(c[:2] @ u))
        return centre, float(r_hi - lo)

    def _is_open(self, j: int, thresh: float, margin: float = 0.0) -> bool:
        q = self.env.sim.data.qpos[self.env.sim.model._model.jnt_qposadr[j]]
        return bool(q < thresh - margin) if thresh < 0 else bool(q > thresh + margin)

    def open_drawer(self, site: str) -> Iterator[np.ndarray]:
        """Grasp the drawer's front-most part (its handle) with the hand horizontal, pull along the slide."""
        m, d = self.env.sim.model._model, self.env.sim.data._data
        j, opendir, thresh = self._drawer(site)
        if self._is_open(j, thresh):
            yield from self._widen_drawer(site)
            return
        later = [step[1] for step in self.plan[self.plan.index(("open_drawer", site)) + 1:] if step[0] == "pick_place"]
        in_sweep = self._in_sweep(j, opendir, thresh, later)
        clear = self.drag if self.p.sweep_drag else self.push
        for obj, goal_box in in_sweep:
            yield from clear(obj, f"out of the sweep of {site}", max_steps=120, goal_box=goal_box)
            if self.failed_reason:
                return
        # after clearing the sweep the step budget is short (libero_goal 3): one approach waypoint fewer, shorter grips,
        # a 1 cm/step pull. Not the default: on libero_goal 0 (middle drawer) the fast pull lost the handle in 11/20 seeds
        fast = bool(in_sweep)
        self.phase = f"open {site}"
        b = m.jnt_bodyid[j]
        geoms = collision_geoms(m, {b})
        front = max(geoms, key=lambda g: float(np.dot(d.geom_xpos[g], opendir)))
        c = _geom_points(m, d, front).mean(0)
        # hand pointing into the drawer front, fingers vertical: they close on the horizontal handle bar
        z_des = -opendir / np.linalg.norm(opendir)
        y_des = np.array([0.0, 0.0, 1.0])
        r_des = np.stack([np.cross(y_des, z_des), y_des, z_des], axis=1)
        out = c + opendir * 0.10
        yield from self.move(np.r_[self.ee()[:2], max(self.ee()[2], c[2] + 0.05)], None, OPEN, max_steps=20)
        if not fast:
            yield from self.move(np.r_[out[:2], c[2] + 0.05], r_des, OPEN, max_steps=60)
        yield from self.move(out, r_des, OPEN, max_steps=60 if fast else 40)
        yield from self.move(c - opendir * 0.01, r_des, OPEN, vmax=0.4, max_steps=60)
        yield from self.grip(CLOSE, r_des, steps=8 if fast else None)
        start = self.ee()
        rate, vmax = (0.01, 1.0) if fast else (0.005, 0.5)
        for k in range(1, 60):  # pull: the goal slides out along the axis, `rate` m per step
            yield self._action(start + opendir * min(rate * k, 0.2), r_des, CLOSE, vmax)
            if self._is_open(j, thresh, 0.01):
                break
        if fast:
            yield from self.grip(OPEN, r_des, steps=6)
            yield from self.move(self.ee() + opendir * 0.06 + np.r_[0, 0, 0.06], r_des, OPEN, max_steps=20)
        else:
            yield from self.grip(OPEN, r_des)
            yield from self.move(self.ee() + opendir * 0.06, r_des, OPEN, max_steps=20)
            yield from self.move(self.ee() + np.r_[0, 0, 0.1], r_des, OPEN, max_steps=20)
        # back towards the robot with the hand turning down: rising straight up from a drawer far out in front of
        # the base (the next travel's first move) can run the arm into its elbow limit (libero_goal 3, seed 10003)
        yield from self.move(self.ee() + np.r_[0.1 * self._toward_base(), 0.04], None, OPEN, max_steps=20)

    def _in_sweep(self, j: int, opendir: np.ndarray, thresh: float, objects: Sequence[str], margin: float = 0.025):
        """Those of `objects` (the ones the plan picks later) that opening drawer joint `j` would cover, each with a
        goal box to push it to first: [(name, (centre (3,), half (3,)))].

        The sweep is the drawer body's collision geometry from its current slide position to the open one (the
        threshold + 1 cm), in the frame (opening direction, across it). An object in it (footprints overlapping,
        its bottom below the drawer's top, its top less than a hand's height, 13 cm, under the drawer's bottom) and
        not riding in the drawer is to be pushed by the shortest shift (16 directions, 1 cm steps up to 25 cm) that
        takes its footprint `margin` out of the sweep, beside it or in front of it, and keeps it 8 mm clear of the
        other objects and fixtures. (libero_goal 3: the opened top drawer passes 10 cm above the bowl and covers
        3 cm of it; no top-down grasp fits under it.)"""
        m, d, env = self.env.sim.model._model, self.env.sim.data._data, self.env
        b = m.jnt_bodyid[j]
        pts = np.concatenate([_geom_points(m, d, g) for g in collision_geoms(m, {b})])
        q = d.qpos[m.jnt_qposadr[j]]
        travel = abs(thresh - q) + 0.01
        u = opendir[:2] / max(np.linalg.norm(opendir[:2]), 1e-9)
        frame = np.stack([u, [-u[1], u[0]]])  # rows: along the opening, across it
        now = pts[:, :2] @ frame.T
        swept = np.concatenate([now, now + [travel, 0.0]])
        s_lo, s_hi = swept.min(0), swept.max(0)
        z_lo, z_hi = pts[:, 2].min(), pts[:, 2].max()
        out = []
        for obj in objects:
            op = object_points(env, obj)
            o2 = op[:, :2] @ frame.T
            o_lo, o_hi = o2.min(0), o2.max(0)
            if np.any(o_lo > s_hi) or np.any(o_hi < s_lo) or op[:, 2].min() > z_hi or op[:, 2].max() < z_lo - 0.13:
                continue
            c = o2.mean(0)
            if np.all(c > now.min(0)) and np.all(c < now.max(0)) and op[:, 2].min() > z_lo - 0.01:
                continue  # it rides in the drawer
            obst = Obstacles(env, self.robot_bodies() | object_bodies(env, obj), min_top=op[:, 2].min() + 0.005)
            best = None
            for dist in np.arange(0.02, 0.255, 0.01):
                for ang in np.linspace(0, 2 * np.pi, 16, endpoint=False):
                    sh = dist * np.array([np.cos(ang), np.sin(ang)])  # in the (along, across) frame
                    lo, hi = o_lo + sh, o_hi + sh
                    if not (lo[0] > s_hi[0] + margin or lo[1] > s_hi[1] + margin or hi[1] < s_lo[1] - margin):
                        continue
                    if obst.clearance(op + np.r_[sh @ frame, 0.0], cap=0.02) >= 0.008:
                        best = sh
                        break
                if best is not None:
                    break
            if best is None:
                continue  # nowhere to push it: open anyway
            centre, _, _ = xy_frame(op)
            out.append((obj, (np.r_[centre + best @ frame, op[:, 2].min()], np.array([0.022, 0.022, 0.05]))))
        return out

    def _knob(self, name: str):
        """(hinge joint id, on threshold) of fixture `name`'s turn-on knob (a vertical hinge), or None."""
        obj, arts = self._articulation(name)
        if "default_turnon_ranges" not in arts:
            return None
        hinge = self._vertical_hinge(obj)
        if hinge is None:
            return None
        j, axis = hinge
        return j, float(min(arts["default_turnon_ranges"])) * np.sign(axis[2])

    def _articulation(self, name: str):
        """(fixture or object `name`, or None; its LIBERO articulation properties, {} if none)."""
        raw = self.env.raw
        obj = raw.fixtures_dict.get(name) or raw.objects_dict.get(name)
        return obj, (getattr(obj, "object_properties", {}).get("articulation", {}) if obj is not None else {})

    def _vertical_hinge(self, obj):
        """(joint id, world axis) of the first hinge joint in `obj`'s body subtree whose axis is vertical, or None."""
        m, d = self.env.sim.model._model, self.env.sim.data._data
        for b in body_subtree(m, m.body(obj.root_body).id):
            for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
                axis = d.xmat[b].reshape(3, 3) @ m.jnt_axis[j]
                if m.jnt_type[j] == 3 and abs(axis[2]) > 0.9:
                    return int(j), axis
        return None

    def turn_on(self, name: str) -> Iterator[np.ndarray]:
        """Grip the knob's raised ridge from above and twist the hand about z past the on threshold."""
        m, d = self.env.sim.model._model, self.env.sim.data._data
        j, thresh = self._knob(name)
        self.phase = f"turn on {name}"
        b = m.jnt_bodyid[j]
        pts = np.concatenate([_geom_points(m, d, g) for g in collision_geoms(m, {b})])
        top = pts[:, 2].max()
        ridge = pts[pts[:, 2] > top - 0.025]
        centre, axes, _ = xy_frame(ridge)
        yaw0 = float(np.arctan2(axes[1, 1], axes[1, 0]))  # fingers across the ridge (its minor axis)
        g = np.r_[centre, top - 0.015]
        qa = m.jnt_qposadr[j]
        for _attempt in range(2):
            yield from self.move(np.r_[self.ee()[:2], max(self.ee()[2], top + 0.1)], yaw0, OPEN, max_steps=30)
            yield from self.move(np.r_[g[:2], top + 0.06], yaw0, OPEN)
            yield from self.move(g, yaw0, OPEN, vmax=0.4, max_steps=40)
            yield from self.grip(CLOSE)
            turn = np.sign(thresh) if thresh != 0 else 1.0
            for _k in range(1, 40):  # twist in small yaw increments (the error is wrapped to +-pi/2)
                target_yaw = self.finger_axis_angle() + turn * 0.25
                yield self._action(g, target_yaw, CLOSE, 0.3)
                if d.qpos[qa] * turn > abs(thresh) + 0.2:
                    break
            yield from self.grip(OPEN)
            yield from self.move(np.r_[self.ee()[:2], top + 0.1], None, OPEN, max_steps=20)
            if d.qpos[qa] * turn > abs(thresh):
                return

    # ------------------------------------------------------------ putting things in through a side opening
    def _side_opening(self, site: str):
        """How to put something "in" region `site` when its owner roofs it over (a microwave's heating region): None
        unless most of the region's footprint (5 of 9 points) is under the owner's own static geometry (its door and other jointed
        parts left out) and one horizontal side is open. Rays from inside the region (3 heights x 3 lateral offsets)
        along the region box's four horizontal axes: the open side is the one none of them hits the owner's static
        boxes through. Returns dict(out: unit xy out of the opening, lat: unit xy along it, face: depth -p.out of the
        roof's front edge, floor: the highest owner top under the region, roof: the lowest owner bottom above it,
        lat_lo/lat_hi: the free lateral interval at mid height, centre: the region's centre (3,), owner: the fixture or
        object whose region it is). Drawers and
        regions without a roof (baskets, plates, a cabinet's top) give None."""
        if self._drawer(site) is not None:
            return None
        env, m, d = self.env, self.env.sim.model._model, self.env.sim.data._data
        if site not in env.raw.object_sites_dict:
            return None
        owner, obj = self._site_owner(site)
        if owner is None:
            return None
        root = m.body(obj.root_body).id
        static = set()
        for b in body_subtree(m, root):
            a, moving = b, False
            while a not in (0, root):
                moving |= m.body_jntnum[a] > 0
                a = m.body_parentid[a]
            if not moving and not (b == root and m.body_jntnum[b] > 0 and m.jnt_type[m.body_jntadr[b]] != 0):
                static.add(b)
        box_geoms = [g for g in collision_geoms(m, static) if m.geom_type[g] == 6]  # mjGEOM_BOX
        if not box_geoms:
            return None
        boxes = [(np.array(d.geom_xpos[g]), d.geom_xmat[g].reshape(3, 3).copy(), np.array(m.geom_size[g]))
                 for g in box_geoms]
        pts = [_geom_points(m, d, g) for g in box_geoms]
        c, half = site_box(env, site, self.p.site_sizes)

        def inside_xy(q, pp):  # q (2,) within the xy hull box of points pp (a box's footprint, world-aligned bound)
            return np.all(q > pp[:, :2].min(0)) and np.all(q < pp[:, :2].max(0))

        grid = [c[:2] + np.array([fx * half[0], fy * half[1]]) for fx in (-0.6, 0, 0.6) for fy in (-0.6, 0, 0.6)]
        above = [pp for pp in pts if pp[:, 2].min() > c[2]]
        below = [pp for pp in pts if pp[:, 2].max() < c[2]]
        covered = sum(any(inside_xy(q, pp) for pp in above) for q in grid)
        if covered < 5 or not below:  # the microwave's roof covers 6 of 9 (the region reaches into its control panel)
            return None
        roof = min(pp[:, 2].min() for pp in above if any(inside_xy(q, pp) for q in grid))
        floor = max(pp[:, 2].max() for pp in below if any(inside_xy(q, pp) for q in grid))

        def hit(o, u, reach=0.5):  # distance along u to the first static box of the owner, or inf
            best = np.inf
            for pos, mat, size in boxes:
                ol, ul = (o - pos) @ mat, u @ mat
                with np.errstate(divide="ignore", invalid="ignore"):
                    t1, t2 = (-size - ol) / ul, (size - ol) / ul
                lo = np.nanmax(np.where(np.abs(ul) < 1e-12, np.where(np.abs(ol) <= size, -np.inf, np.inf), np.minimum(t1, t2)))
                hi = np.nanmin(np.where(np.abs(ul) < 1e-12, np.where(np.abs(ol) <= size, np.inf, -np.inf), np.maximum(t1, t2)))
                if lo <= hi and hi > 0 and lo < reach:
                    best = min(best, max(lo, 0.0))
            return best

        zs = floor + (roof - floor) * np.array([0.25, 0.5, 0.75])
        best = None
        for k, sgn in ((0, 1), (0, -1), (1, 1), (1, -1)):
            u = np.zeros(3)
            u[k] = sgn
            lat = np.zeros(3)
            lat[1 - k] = 1.0
            hits = sum(np.isfinite(hit(np.r_[c[:2], z] + lat * f * half[1 - k], u)) for z in zs for f in (-0.5, 0, 0.5))
            if best is None or hits < best[0]:
                best = (hits, u, lat)
        if best[0] > 0:
            return None
        out, lat = best[1][:2], best[2][:2]
        face = min(float(np.min(-(pp[:, :2] @ out))) for pp in above if any(inside_xy(q, pp) for q in grid))
        mid = np.r_[c[:2], (floor + roof) / 2]
        lat_lo, lat_hi = -hit(mid, -np.r_[lat, 0.0]), hit(mid, np.r_[lat, 0.0])
        lat_lo, lat_hi = float(c[:2] @ lat + max(lat_lo, -1.0)), float(c[:2] @ lat + min(lat_hi, 1.0))
        return dict(out=out, lat=lat, face=face, floor=float(floor), roof=float(roof), lat_lo=lat_lo, lat_hi=lat_hi,
                    centre=c, owner=owner)

    def _body_pos(self, obj: str) -> np.ndarray:
        """The object's body position: what LIBERO's In and On checks read."""
        return np.array(self.env.sim.data.xpos[self.env.sim.model._model.body(self.env.raw.objects_dict[obj].root_body).id])

    def insert_side(self, obj: str, target: str, side: dict) -> Iterator[np.ndarray]:
        """Put `obj` "in" a roofed region through its open side (`_side_opening`: a microwave). A top-down hand does
        not fit under the roof, so first the owner's door, if it has one, is pushed further open (`widen_door`:
        the microwave's leans into the way at its initial angle); the object is gripped by the narrow part furthest out towards the opening (a mug's
        handle), carried in front of the opening with its bottom 2 cm above the region's floor, slid in as deep as the
        hand allows with the hand's body outside the roof's front edge, set down and released; then, hand down and
        tilted (`_pushing_hand`), its near side is pushed in until all of it is 1 cm behind the opening's front (a
        door must close in front of it) and its body position 1.5 cm inside the region."""
        p, env = self.p, self.env
        if p.widen_door and self._door(side["owner"]) is not None:
            yield from self.widen_door(side["owner"])
        out, lat = side["out"], side["lat"]
        depth = lambda q: -(np.asarray(q)[..., :2] @ out)  # noqa: E731 (into the opening)
        latc = lambda q: np.asarray(q)[..., :2] @ lat  # noqa: E731
        self.phase = f"grasp {obj}"
        pts = object_points(env, obj)
        if pts[:, 2].max() - pts[:, 2].min() > side["roof"] - side["floor"] - 0.03:
            self.failed_reason = f"{obj} is too tall for {target}"
            return
        gz0 = max(pts[:, 2].min() + p.min_grasp_height, pts[:, 2].max() - p.grasp_depth)
        centre = xy_frame(pts)[0]
        objects = set().union(*[object_bodies(env, o) for o in env.raw.objects_dict])
        fixtures = Obstacles(env, self.robot_bodies() | objects, min_top=pts[:, 2].min() + 0.005)
        others = [object_points(env, o) for o in env.raw.objects_dict if o != obj]
        others = np.concatenate(others) if others else np.zeros((0, 3))
        near = others[(others[:, 2] > gz0 - 0.03) & (others[:, 2] < gz0 + 0.12)]
        grasp = self._narrow_grasp(obj, pts, gz0, centre, near, fixtures, toward=out)
        if grasp is None:
            self.failed_reason = f"no grasp of {obj} that keeps the hand out of {target}"
            return
        g, yaw, _ = grasp
        yield from self.close_on(g, yaw, pts[:, 2].max())
        z_in = side["floor"] + 0.02 + (g[2] - pts[:, 2].min())  # grip height with the object's bottom 2 cm up
        yield from self.move(np.r_[g[:2], max(z_in, g[2] + 0.08)], yaw, CLOSE, vmax=p.v_carry, max_steps=40)
        if object_points(env, obj)[:, 2].min() < pts[:, 2].min() + 0.03:
            self.failed_reason = f"could not lift {obj}"
            return
        held, ee = object_points(env, obj), self.ee()
        offset = self._grip_offset(obj)
        body = self._body_pos(obj)
        # the hand's points above the roof's underside may not pass the roof's front edge
        hand = self.hand_points(np.r_[ee[:2], z_in], yaw)
        high = hand[hand[:, 2] > side["roof"] - 0.01]
        lead = float(depth(high).max() - depth(ee)) if len(high) else 0.0
        grip_max = side["face"] - 0.01 - lead  # deepest grip-site depth
        c_depth = float(depth(side["centre"]))
        want = c_depth - float(depth(body) - depth(ee))  # grip depth putting the body position at the region's centre
        grip_in = min(want, grip_max)
        # laterally: the body centred in the free interval, the hand's clearance from the scene's front checked
        half_lat = (latc(held).max() - latc(held).min()) / 2
        lat_mid = (side["lat_lo"] + side["lat_hi"]) / 2
        room = max((side["lat_hi"] - side["lat_lo"]) / 2 - half_lat - 0.01, 0.0)
        shift = float(latc(body) - latc(ee))  # body's lateral offset from the grip site
        skip = self.robot_bodies() | object_bodies(env, obj)
        obst = Obstacles(env, skip)
        # the later push (`push_in`): fingertips against the object's near side 2.5 cm above the floor, from where
        # it is set down until that side is 1 cm behind the opening's front
        r_push = self._pushing_hand(-out, PUSH_TILT)
        tip = PUSH_LEAD + 0.004
        near_rel = float(depth(held).min() - depth(ee))
        z_push = side["floor"] + 0.025
        push_from, push_to = grip_in + near_rel - tip, side["face"] + 0.01 - tip
        best = None
        for f in np.linspace(-1, 1, 9):
            l_body = lat_mid + f * room
            gxy = lat * (l_body - shift) - out * grip_in
            moved = held + np.r_[gxy - ee[:2], z_in - ee[2]]  # the held object there
            clear = min(obst.clearance(self.hand_points(np.r_[gxy, z_in], yaw), cap=0.03),
                        obst.clearance(moved, cap=0.03))
            for dp in (push_from - 0.03, push_from, max(push_to, push_from)):
                q = np.r_[lat * (l_body - shift) - out * dp, z_push]
                clear = min(clear, obst.clearance(self.hand_points_rot(q, r_push), cap=0.03))
            if best is None or clear > best[0] + 1e-6 or (abs(clear - best[0]) < 1e-6 and abs(f) < abs(best[2])):
                best = (clear, gxy, f)
        g_in = best[1]
        # in front of the opening: the held object's deepest point 3 cm short of the roof's front edge
        ahead = float(depth(held).max() - depth(ee))
        g_pre = g_in + out * (grip_in + ahead - side["face"] + 0.03)
        self.phase = f"carry {obj}"
        yield from self.travel(np.r_[g_pre, z_in], yaw, CLOSE, held=obj)
        if not self._holding(obj, offset):
            self.failed_reason = f"dropped {obj} while carrying it"
            return
        self.phase = f"place {obj}"
        yield from self.move(np.r_[g_in, z_in], yaw, CLOSE, vmax=0.4, max_steps=60)
        yield from self.move(np.r_[g_in, z_in - 0.015], yaw, CLOSE, vmax=0.3, max_steps=20)
        yield from self.grip(OPEN)
        up = min(self.ee()[2] + p.grasp_depth + 0.01, side["roof"] + 0.1)  # fingertips above the part it held
        yield from self.move(np.r_[self.ee()[:2], up], yaw, OPEN, max_steps=20)
        yield from self.move(np.r_[self.ee()[:2] + out * 0.06, up], yaw, OPEN, max_steps=20)
        yield from self.push_in(obj, target, side)

    def push_in(self, obj: str, target: str, side: dict, max_steps: int = 80) -> Iterator[np.ndarray]:
        """Push `obj`, resting inside a side opening (`insert_side`), deeper along it with the closed fingertips, hand
        down and tilted 35 deg towards the push (`_pushing_hand`: the hand's body trails behind and above them, out
        from under the roof), 2.5 cm above the floor, until the object's nearest point is 1 cm behind the opening's
        front and its body position 1.5 cm inside the region (nothing to do if it already is)."""
        env, out = self.env, side["out"]
        depth = lambda q: -(np.asarray(q)[..., :2] @ out)  # noqa: E731
        c, half = site_box(env, target, self.p.site_sizes)
        near_face = float(depth(c)) - float(np.abs(half[:2]) @ np.abs(out))
        far_face = float(depth(c)) + float(np.abs(half[:2]) @ np.abs(out))

        def done():
            q = object_points(env, obj)
            return depth(q).min() >= side["face"] + 0.01 and depth(self._body_pos(obj)) >= near_face + 0.015

        if done():
            return
        self.phase = f"push {obj} into {target}"
        r_des = self._pushing_hand(-out, PUSH_TILT)
        lead = PUSH_LEAD
        z = side["floor"] + 0.025
        q = object_points(env, obj)
        band = q[(q[:, 2] > z - 0.015) & (q[:, 2] < z + 0.03)]
        band = band if len(band) else q
        back = band[np.argsort(depth(band))[:5]].mean(0)  # the object's nearest part at push height
        contact = np.r_[back[:2] + out * (lead + 0.004), z]
        ee = self.ee()
        yield from self.move(np.r_[contact[:2] + out * 0.03, max(ee[2], z + 0.08)], r_des, CLOSE, max_steps=40)
        yield from self.move(np.r_[contact[:2] + out * 0.03, z], r_des, CLOSE, max_steps=40)
        yield from self.move(contact, r_des, CLOSE, vmax=0.4, max_steps=30)
        start = self.ee()
        # deepest the object's body may go: its far side 1 cm short of the region's far face
        q = object_points(env, obj)
        room = far_face - 0.01 - float(depth(q).max())
        for k in range(1, max_steps):
            if done():
                break
            yield self._action(start - np.r_[out, 0.0] * min(0.01 * k, max(room, 0.0) + 0.01), r_des, CLOSE, 0.5)
        yield from self.move(self.ee() + np.r_[out * 0.08, 0.0], r_des, CLOSE, max_steps=20)
        yield from self.move(self.ee() + np.r_[0, 0, 0.08], None, OPEN, max_steps=20)
        if not done():
            self.failed_reason = f"could not push {obj} into {target}"

    # ------------------------------------------------------------ closing drawers and doors
    def _door(self, name: str):
        """(hinge joint id, closing sign (+1: closing raises qpos)) of fixture `name`'s door: an articulated object
        with LIBERO close ranges (and no turn-on ranges: a stove's knob is a vertical hinge too) on a vertical
        hinge, or None (microwave_1: a door on the hinge `microjoint`, open at -1.3 rad, closed above -0.005)."""
        obj, arts = self._articulation(name)
        if "default_close_ranges" not in arts or "default_turnon_ranges" in arts:
            return None
        hinge = self._vertical_hinge(obj)
        if hinge is None:
            return None
        j = hinge[0]
        closed = float(np.mean(arts["default_close_ranges"]))
        opened = float(np.mean(arts.get("default_open_ranges", [self.env.sim.model._model.jnt_range[j].mean()])))
        return j, 1.0 if closed > opened else -1.0

    def _closed(self, name: str) -> bool:
        """LIBERO's own (Close name) check."""
        return bool(self.env.raw._eval_predicate(("close", name)))

    def _pushing_hand(self, push: np.ndarray, tilt: float) -> np.ndarray:
        """Hand rotation for pushing along `push` (unit, horizontal) with the closed fingertips: pointing down, tilted
        `tilt` rad towards `push`, the finger axis horizontal across it. Tilted 35 deg the fingertips lead and the
        hand's body trails above and behind them (upright, the body's 3.2 cm half width is 1.9 cm ahead of the
        fingers'), so a drawer front can be pushed flush with the front above it. Of the two such rotations (finger
        axis either way), the one nearer the hand's current rotation."""
        h = np.r_[push[:2], 0.0] / max(np.linalg.norm(push[:2]), 1e-9)
        z = np.array([0.0, 0.0, -np.cos(tilt)]) + h * np.sin(tilt)
        y = np.cross(np.array([0.0, 0.0, 1.0]), h)
        cur = self.env.sim.data.xmat[self._hand].reshape(3, 3)
        best = None
        for sgn in (1.0, -1.0):
            r = np.stack([np.cross(sgn * y, z), sgn * y, z], axis=1)
            score = np.trace(r @ cur.T)
            if best is None or score > best[0]:
                best = (score, r)
        return best[1]

    def close_drawer(self, site: str, max_steps: int = 80) -> Iterator[np.ndarray]:
        """Push the drawer holding `site` shut along its slide: the closed fingertips (hand down, tilted towards the
        push: `_pushing_hand`) against the middle of the drawer's front-most part (its handle) 2 cm below that
        part's top, then a goal sliding 1 cm per step towards the closed position until LIBERO's (Close) holds."""
        m, d = self.env.sim.model._model, self.env.sim.data._data
        if self._closed(site):
            return
        j, opendir, _thresh = self._drawer(site)
        self.phase = f"close {site}"
        shut = -opendir / np.linalg.norm(opendir)
        b = m.jnt_bodyid[j]
        geoms = collision_geoms(m, {b})
        front = max(geoms, key=lambda g: float(np.dot(d.geom_xpos[g], opendir)))
        fp = _geom_points(m, d, front)
        c = fp.mean(0)
        c[2] = max(fp[:, 2].min() + 0.01, fp[:, 2].max() - 0.02)
        contact = c - shut * (float(np.max((fp - c) @ -shut)) + PUSH_LEAD + 0.004)  # fingertips just off the front face
        r_des = self._pushing_hand(shut, PUSH_TILT)
        out = contact - shut * 0.08
        ee = self.ee()
        yield from self.move(np.r_[ee[:2], max(ee[2], c[2] + 0.10)], None, CLOSE, max_steps=20)
        yield from self.move(np.r_[out[:2], max(self.ee()[2], c[2] + 0.06)], r_des, CLOSE, max_steps=60)
        yield from self.move(out, r_des, CLOSE, max_steps=40)
        yield from self.move(contact, r_des, CLOSE, vmax=0.4, max_steps=30)
        q0 = d.qpos[m.jnt_qposadr[j]]
        start = self.ee()
        for k in range(1, max_steps):
            yield self._action(start + shut * min(0.01 * k, abs(q0) + 0.03), r_des, CLOSE, 0.6)
            if self._closed(site):
                break
        for _ in range(3):  # hold it there a moment: a drawer released at the limit can spring back a little
            yield self._action(self.ee(), r_des, CLOSE, 0.3)
        yield from self.move(self.ee() - shut * 0.08, r_des, CLOSE, max_steps=20)
        yield from self.move(self.ee() + np.r_[0, 0, 0.08], None, OPEN, max_steps=20)
        if not self._closed(site):
            self.failed_reason = f"could not close {site} (qpos {d.qpos[m.jnt_qposadr[j]]:.3f})"

    def close_door(self, name: str, max_steps: int = 160) -> Iterator[np.ndarray]:
        """Push `name`'s door shut about its hinge (`_swing_door`) until LIBERO's (Close) holds."""
        if self._closed(name):
            return
        self.phase = f"close {name}"
        yield from self._swing_door(name, closing=True, done=lambda: self._closed(name), max_steps=max_steps)
        if not self._closed(name):
            m, d = self.env.sim.model._model, self.env.sim.data._data
            self.failed_reason = f"could not close {name} (qpos {d.qpos[m.jnt_qposadr[self._door(name)[0]]]:.3f})"

    def widen_door(self, name: str, margin: float = 0.25, max_steps: int = 120) -> Iterator[np.ndarray]:
        """Push `name`'s door further open (`_swing_door`), to `margin` rad short of its hinge's open limit (the
        microwave: -1.31 -> -1.84 of -2.09 rad), so that the door no longer leans into the way to the opening (nothing to
        do if it is open that far already). A door that does not get there is not a failure of the task: the
        insertion is still tried."""
        m, d = self.env.sim.model._model, self.env.sim.data._data
        j, sign = self._door(name)
        lo, hi = m.jnt_range[j]
        target = lo + margin if sign > 0 else hi - margin  # opening lowers qpos where closing raises it
        wide = lambda: sign * (d.qpos[m.jnt_qposadr[j]] - target) <= 0  # noqa: E731
        if wide():
            return
        self.phase = f"open {name} wider"
        yield from self._swing_door(name, closing=False, done=wide, max_steps=max_steps)

    def _swing_door(self, name: str, closing: bool, done, max_steps: int) -> Iterator[np.ndarray]:
        """Turn `name`'s door about its hinge with the closed fingers, hand pointing down, shut (`closing`) or open.

        Closed loop: each step the contact is the door's point 70% of its length from the hinge, on the face the
        rotation moves away from (the door's points rotate as the door turns); the grip site aims 2.5 cm past that
        face along the rotation's tangent, at the door's mid height, so the hand follows the arc as the door turns.
        A hand that loses the door (5 cm along it off the contact, or 4 cm past its face) goes back round to the
        approach point, at most twice. Ends when `done()` holds, then backs off and lifts the hand."""
        m, d = self.env.sim.model._model, self.env.sim.data._data
        j, sign = self._door(name)
        turn = sign if closing else -sign
        b = m.jnt_bodyid[j]
        geoms = collision_geoms(m, {b}) or [g for g in range(m.ngeom) if m.geom_bodyid[g] == b]
        axis = d.xmat[b].reshape(3, 3) @ m.jnt_axis[j]
        axis = axis / np.linalg.norm(axis)

        def frame():
            pts = np.concatenate([_geom_points(m, d, g) for g in geoms])
            h = np.array(d.xanchor[j])
            rel = pts[:, :2] - h[:2]
            far = rel[np.argmax(np.linalg.norm(rel, axis=1))]
            length = float(np.linalg.norm(far))
            u = far / max(length, 1e-9)  # hinge -> the door's far edge
            t = turn * np.sign(axis[2]) * np.array([-u[1], u[0]])  # the far edge's direction of travel
            back = float(np.min(rel @ t))  # the face the rotation moves away from
            z = float((pts[:, 2].min() + pts[:, 2].max()) / 2)
            return h, u, t, length, back, z

        h, u, t, length, back, z = frame()
        face = h[:2] + u * 0.7 * length + t * back  # on the door's trailing face
        approach = np.r_[face - t * 0.06, z]
        yaw = float(np.arctan2(u[1], u[0]))  # finger axis along the door
        ee = self.ee()
        yield from self.move(np.r_[ee[:2], max(ee[2], z + 0.15)], None, CLOSE, max_steps=30)
        yield from self.travel(approach, yaw, CLOSE)
        resets = 0
        for _ in range(max_steps):
            if done():
                break
            h, u, t, length, back, z = frame()
            face = h[:2] + u * 0.7 * length + t * back
            rel = self.ee()[:2] - face
            if abs(np.dot(rel, u)) > 0.05 or np.dot(rel, t) > 0.04:  # slipped off or past the door: go round again
                resets += 1
                if resets > 2:
                    break
                yield from self.move(np.r_[self.ee()[:2] - t * 0.04, z + 0.15], None, CLOSE, max_steps=20)
                yield from self.travel(np.r_[face - t * 0.06, z], float(np.arctan2(u[1], u[0])), CLOSE)
                continue
            yield self._action(np.r_[face + t * 0.025, z], float(np.arctan2(u[1], u[0])), CLOSE, 0.5)
        for _ in range(3):
            yield self._action(self.ee(), None, CLOSE, 0.3)
        yield from self.move(np.r_[self.ee()[:2] - t * 0.06, self.ee()[2]], None, CLOSE, max_steps=20)
        yield from self.move(self.ee() + np.r_[0, 0, 0.1], None, OPEN, max_steps=20)

    # ------------------------------------------------------------ pushing
    def pushable(self, obj: str, target: str, pred: str) -> bool:
        """Push rather than carry: `obj` is flat (under 3 cm tall) and wider than the hand every way, and the goal
        is a region of the surface it already rests on (a plate to the front of the stove)."""
        m = self.env.sim.model._model
        if pred != "on" or target not in [m.site(i).name for i in range(m.nsite)]:
            return False
        pts = object_points(self.env, obj)
        if pts[:, 2].max() - pts[:, 2].min() > 0.03:
            return False
        centre, axes, ext = xy_frame(pts)
        if ext.min() <= MAX_OPENING:
            return False
        c, half = site_box(self.env, target, self.p.site_sizes)
        return abs(c[2] + half[2] - pts[:, 2].min()) < 0.02

    def push(self, obj: str, target: str, max_steps: int = 200, goal_box=None) -> Iterator[np.ndarray]:
        """Push `obj` along the table into the `target` region's box with the closed fingers.

        Closed loop: each step the pusher aims a little past its contact point on the line from the object's
        current centre to the region's centre, so a sideways drift is corrected by re-aiming. The contact is the
        object's back edge, or, where the hand would hit a fixture there (a cabinet's handles behind a plate), the
        inside of its front rim (fingers down inside a plate). A pusher that loses the object (off the line, or
        past its contact) lifts, goes round and sets down again (twice at most). `goal_box` (centre (3,),
        half-extents (3,)) replaces the target site's box; `target` then only names the goal in messages.
        """
        env = self.env
        goal, half = site_box(env, target, self.p.site_sizes) if goal_box is None else goal_box
        self.phase = f"push {obj}"
        resets, contact, z_push, d = -1, None, None, np.zeros(2)
        stalled, last, since, turn = None, None, 0, 0.0  # the contact that stalled; the object's centre `since` steps ago
        for _ in range(max_steps):
            pts = object_points(env, obj)
            c, z1 = xy_frame(pts)[0], pts[:, 2].max()
            e = goal[:2] - c
            if _inside_goal(c, goal, half):
                break
            d = e / max(np.linalg.norm(e), 1e-6)
            rel = self.ee()[:2] - c
            lateral = np.linalg.norm(rel - d * np.dot(rel, d))
            since += 1
            if since >= self.p.push_stall_steps:  # pushing without moving it (jammed, tipping): try the other contact
                if contact is not None and np.linalg.norm(c - last) < 0.005:
                    stalled, contact = (contact, turn), None
                last, since = c, 0
            if contact is None or lateral > 0.035 or np.dot(rel, d) > contact + 0.02:
                resets += 1
                if resets > 2:
                    self.failed_reason = f"lost {obj} while pushing it (3 approaches)"
                    return
                contact, z_push, turn = self._push_contact(obj, pts, c, d, avoid=stalled)
                start = c + d * (contact - 0.02)
                yaw = float(np.arctan2(d[1], d[0])) + turn
                yield from self.move(np.r_[self.ee()[:2], max(self.ee()[2], z1 + 0.05)], None, CLOSE, max_steps=20)
                yield from self.travel(np.r_[start, z1 + 0.05], yaw, CLOSE)
                yield from self.move(np.r_[start, z_push], yaw, CLOSE, vmax=0.5, max_steps=40)
                last, since = xy_frame(object_points(env, obj))[0], 0
                continue
            yaw = float(np.arctan2(d[1], d[0])) + turn
            yield self._action(np.r_[c + d * (contact + 0.025), z_push - 0.01], yaw, CLOSE, 0.5)
        else:
            self.failed_reason = f"push of {obj} did not reach {target} in {max_steps} steps"
            return
        ee = self.ee()
        yield from self.move(np.r_[ee[:2] - d * 0.03, ee[2]], None, CLOSE, max_steps=15)
        yield from self.move(np.r_[self.ee()[:2], ee[2] + 0.08], None, OPEN, max_steps=20)

    def _drag_route(self, obj: str, pts: np.ndarray, goal: np.ndarray, half: np.ndarray, grip: np.ndarray,
                    yaw: float) -> list[np.ndarray]:
        """Waypoints (xy of the object's centre) from where `obj` (points `pts`) lies into the goal box (centre
        `goal`, half-extents `half`) for `drag`, its hand gripping at `grip` with finger axis `yaw`. Candidates: an
        end point on a 3 x 3 grid of the box shrunk by 1.5 cm, reached straight or along x then y or y then x. The
        route whose swept footprint (a disc of the object's radius) and hand keep furthest from everything else
        wins (clearance capped at 1.5 cm), then the shortest. Where every candidate runs into something (libero_goal
        5: the cream cheese box lies between the plate and the region, the bowl on the plate's left), the one that
        runs in least wins, and the pinched plate shoves what is in the way."""
        env = self.env
        c = xy_frame(pts)[0]
        radius = float(np.max(np.linalg.norm(pts[:, :2] - c, axis=1)))
        z0, z1 = pts[:, 2].min(), pts[:, 2].max()
        others = [object_points(env, o) for o in env.raw.objects_dict if o != obj]
        low = np.concatenate(others) if others else np.zeros((0, 3))
        low = low[(low[:, 2] < z1 + 0.01) & (low[:, 2] > z0 + 0.003)]  # what the object itself would run into
        tall = Obstacles(env, self.robot_bodies() | object_bodies(env, obj), min_top=z0 + 0.005)
        hand0 = self.hand_points(grip, yaw)
        hand0 = hand0[hand0[:, 2] > z1 + 0.005]  # the hand above the object's top: its fingers travel with it
        room = np.maximum(half[:2] - 0.015, 0.0)
        best, best_key = None, None
        for fx in (-1.0, 0.0, 1.0):
            for fy in (-1.0, 0.0, 1.0):
                end = goal[:2] + room * np.array([fx, fy])
                for kind in ("line", "xy", "yx"):
                    mid = {"line": [], "xy": [np.array([end[0], c[1]])], "yx": [np.array([c[0], end[1]])]}[kind]
                    way = [c, *mid, end]
                    samples = [a + t * (b - a) for a, b in zip(way[:-1], way[1:], strict=True)
                               for t in np.linspace(0, 1, max(2, int(np.linalg.norm(b - a) / 0.02) + 1))]
                    clear = 0.015
                    for q in samples:
                        if len(low):
                            clear = min(clear, float(np.min(np.linalg.norm(low[:, :2] - q, axis=1))) - radius)
                        if len(hand0):
                            clear = min(clear, tall.clearance(hand0 + np.r_[q - c, 0.0], cap=0.015))
                    length = sum(float(np.linalg.norm(b - a)) for a, b in zip(way[:-1], way[1:], strict=True))
                    key = (round(clear, 3), -length)
                    if best_key is None or key > best_key:
                        best, best_key = way[1:], key
        return best

    def drag(self, obj: str, target: str, max_steps: int = 260, goal_box=None) -> Iterator[np.ndarray]:
        """Slide a flat, wide object (a plate) along the table into the `target` region with its rim pinched.

        A rim pinch (`plan_grasp`) of LIBERO's plate grips it, but when lifted the 11 g plate swings about the
        fingers' two contacts until it hangs from its rim (libero_goal 5: 6 of 20 'could not lift'); sliding needs
        only a tenth of a newton of pull and no torque. The object's centre follows the waypoints `_drag_route`
        picks, steered closed loop: each step the hand moves by the centre's error, at the grip's height. A pinch that
        closed on nothing, or an object that stops following the hand (more than 2 cm off the grip's offset), is
        released and tried at another side of the rim (3 attempts). `goal_box` (centre (3,), half-extents (3,))
        replaces the target site's box, as in `push`."""
        env, p = self.env, self.p
        goal, half = site_box(env, target, p.site_sizes) if goal_box is None else goal_box
        self.rim_tried = []
        for attempt in range(3):
            self.phase = f"grasp {obj}" + (f" (attempt {attempt + 1})" if attempt else "")
            g, yaw, pts = self.plan_grasp(obj)
            yield from self.close_on(g, yaw, pts[:, 2].max())
            if self.gripper_width() < 0.006:  # closed on nothing
                yield from self.move(np.r_[self.ee()[:2], g[2] + 0.08], yaw, OPEN, max_steps=20)
                continue
            pts = object_points(env, obj)
            route = self._drag_route(obj, pts, goal, half, self.ee(), yaw)
            offset = self.ee()[:2] - xy_frame(pts)[0]
            z = self.ee()[2] + 0.003
            self.phase = f"drag {obj}"
            lost, steps = False, 0
            for k, w in enumerate(route):
                last = k == len(route) - 1
                while steps < max_steps:
                    c = xy_frame(object_points(env, obj))[0]
                    if np.linalg.norm(self.ee()[:2] - c - offset) > 0.02:
                        lost = True
                        break
                    e = w - c
                    inside = _inside_goal(c, goal, half)
                    if np.linalg.norm(e) < 0.01 or (last and inside and np.linalg.norm(e) < 0.02):
                        break
                    steps += 1
                    yield self._action(np.r_[self.ee()[:2] + e, z], yaw, CLOSE, 0.5)
                if lost or steps >= max_steps:
                    break
            yield from self.grip(OPEN)
            yield from self.move(np.r_[self.ee()[:2], self.ee()[2] + 0.08], yaw, OPEN, max_steps=20)
            if not lost and steps < max_steps:
                return
            if steps >= max_steps:
                self.failed_reason = f"drag of {obj} did not reach {target} in {max_steps} steps"
                return
        self.failed_reason = f"could not drag {obj} (3 pinches)"

    def _push_contact(self, obj: str, pts: np.ndarray, c, d, avoid=None) -> tuple[float, float, float]:
        """How to push `obj` (points `pts`, centre `c`) along `d`: (signed distance along `d` from its centre to
        the pusher's grip site at contact, grip-site height, finger-axis angle to `d`). Contacts: behind its back
        edge, or inside its front rim (fingers down inside a plate); finger axis across the push or along it. The
        candidate whose hand clears the scene best there wins; the first listed on a tie (outside, across). `avoid`
        ((distance, angle) of a contact that stalled): another contact where there is one (same distance: its other
        finger-axis angle)."""
        z0, z1 = pts[:, 2].min(), pts[:, 2].max()
        proj = (pts[:, :2] - c) @ d
        side = np.abs((pts[:, :2] - c) @ np.array([-d[1], d[0]]))
        finger = 0.011  # the closed fingers' half thickness
        contacts = [(-(float(np.max(-proj)) + finger), max(z0 + 0.015, z1 - 0.002))]  # fingertips against its side
        ahead = (pts[:, 2] > z1 - 0.008) & (proj > 0) & (side < 0.02)  # the rim straight ahead of the centre
        if ahead.any():
            front_in = float(np.min(proj[ahead]))
            floor = pts[np.linalg.norm(pts[:, :2] - c, axis=1) < front_in - 0.01, 2]
            if len(floor) and floor.max() < z1 - 0.008 and front_in > 0.03:  # a raised rim round a lower floor
                contacts.append((front_in - 0.005 - finger, floor.max() + 0.005))
        obst = Obstacles(self.env, self.robot_bodies() | object_bodies(self.env, obj), min_top=z0 + 0.005)
        best, best_clear = None, -1.0
        for s, z in contacts:
            for turn in (np.pi / 2, 0.0):
                if avoid is not None and abs(s - avoid[0]) < 1e-6 and (len(contacts) > 1 or abs(turn - avoid[1]) < 1e-6):
                    continue
                yaw = float(np.arctan2(d[1], d[0])) + turn
                clear = min(obst.clearance(self.hand_points(np.r_[c + d * (s - 0.02), z], yaw)), 0.01)
                if clear > best_clear + 1e-9:
                    best, best_clear = (s, z, turn), clear
        return float(best[0]), float(best[1]), float(best[2])

    def supported(self) -> bool:
        return all(step[0] != "unsupported" for step in self.plan)

    def _run(self) -> Iterator[np.ndarray]:
        missing = [step[1:] for step in self.plan if step[0] == "unsupported"]
        if missing:  # fail at once, named: no primitive for a goal predicate (nothing is tried, nothing retried)
            self.failed_reason = f"unsupported goal {missing[0]}"
            return
        yield from self.wait(self.p.settle_steps, OPEN)
        for step in self.plan:
            if step[0] == "pick_place" and self.p.push_flat and self.pushable(step[1], step[2], step[3]):
                yield from self.push(step[1], step[2])
            elif step[0] == "pick_place" and self.p.drag_flat and self.pushable(step[1], step[2], step[3]):
                yield from self.drag(step[1], step[2])
            elif (step[0] == "pick_place" and step[3] == "in" and self.p.side_insert
                  and (side := self._side_opening(step[2])) is not None):
                yield from self.insert_side(step[1], step[2], side)
            elif step[0] == "pick_place":
                yield from self.pick_place(step[1], step[2], step[3])
            elif step[0] == "open_drawer":
                yield from self.open_drawer(step[1])
            elif step[0] == "turn_on":
                yield from self.turn_on(step[1])
            elif step[0] == "close" and self._drawer(step[1]) is not None:
                yield from self.close_drawer(step[1])
            elif step[0] == "close":
                yield from self.close_door(step[1])
            else:
                self.failed_reason = f"unsupported goal {step[1:]}"
                return
        yield from self.wait(10, OPEN)

    def _slot(self, target: str, pred: str, obj: str | None, half: np.ndarray) -> np.ndarray:
        """Offset (2,) from region `target`'s centre for `obj` when the plan puts several objects on that one region
        (libero_10 8: both moka pots on the stove's 15 x 15 cm cook region, where LIBERO checks each one's position):
        side by side along the world axis where their footprints overlap least, each slot's centre at most 1 cm
        inside the region's edge. Zero for a region with one object, or for "in" (a basket takes them on top of
        each other)."""
        same = [st[1] for st in self.plan if st[0] == "pick_place" and st[2] == target and st[3] == pred]
        if pred != "on" or obj not in same or len(same) < 2:
            return np.zeros(2)
        ext = np.array([np.ptp(object_points(self.env, o)[:, :2], axis=0) for o in same])  # (k, 2) world x, y
        best = None
        for a in (0, 1):
            centres = np.cumsum(ext[:, a] + 0.01) - (ext[:, a] + 0.01) / 2
            centres = centres - (centres[0] + centres[-1]) / 2
            room = max(half[a] - 0.01, 0.0)
            squeeze = max(0.0, float(np.abs(centres).max()) - room)
            if best is None or squeeze < best[0]:
                best = (squeeze, a, np.clip(centres, -room, room))
        off = np.zeros(2)
        off[best[1]] = best[2][same.index(obj)]
        return off

    def _target_place(self, target: str, pred: str, held_pts: np.ndarray, grip_z: float, obj: str | None = None):
        """(xy (2,), release z of the grip site, clearance z) for putting the held object (`obj`) in/on `target`."""
        env, p = self.env, self.p
        below = grip_z - held_pts[:, 2].min()  # grip site height above the held object's bottom
        m = env.sim.model._model
        names = [m.site(i).name for i in range(m.nsite)]
        if target in names:
            c, half = site_box(env, target, p.site_sizes)
            floor = c[2] - half[2] if pred == "in" else c[2]
            owner = target.split("_")[0]
            surround = [o for o in list(env.raw.objects_dict) + list(env.raw.fixtures_dict) if target.startswith(o)]
            rim = max([object_points(env, o)[:, 2].max() for o in surround] or [floor]) if owner else floor
            xy = c[:2] + self._slot(target, pred, obj, half)
            if pred == "in" and self._drawer(target) is not None:
                xy = self._drawer_opening(target)[0]  # over the part open from above, not under the drawer above
            return xy, floor + below + p.release_clearance, max(rim, floor) + below + 0.04
        pts = object_points(env, target)
        centre, _, _ = xy_frame(pts)
        top = pts[:, 2].max()
        return centre, top + below + 0.01, top + below + 0.04

    def travel(self, target, orient, grip: float, held: str | None = None, vmax=None) -> Iterator[np.ndarray]:
        """Move the grip site to `target` over everything in the way: rise at the current xy to a transit height,
        cross at it, descend onto `target` (`orient` as in `_action`; `held`: the object carried, if any).

        The transit height clears the highest collision geometry (robot and held object excluded) within the
        hand's (or the held object's) footprint radius of the straight xy path: drawer walls and fronts, the
        cabinet an object sits on, a neighbour taller than the target.
        """
        p, ee, target = self.p, self.ee(), np.asarray(target, float)
        vmax = vmax or (p.v_carry if held else p.v_max)
        radius, below, skip = 0.05, 0.015, self.robot_bodies()
        if held is not None:
            pts = object_points(self.env, held)
            radius = max(radius, float(np.max(np.linalg.norm(pts[:, :2] - ee[:2], axis=1))) + 0.01)
            below = max(below, ee[2] - pts[:, 2].min())
            skip = skip | object_bodies(self.env, held)
        top = Obstacles(self.env, skip).top_along(ee[:2], target[:2], radius)
        z = float(min(max(ee[2], target[2], top + below + 0.03), max(ee[2], target[2]) + 0.35))
        if z > ee[2] + p.tol:
            yield from self.move(np.r_[ee[:2], z], orient, grip, vmax=vmax, max_steps=40)
        if z > target[2] + p.tol:
            yield from self.move(np.r_[target[:2], z], orient, grip, vmax=vmax, max_steps=80)
        yield from self.move(target, orient, grip, vmax=vmax, max_steps=80)

    def _grip_offset(self, obj: str) -> np.ndarray:
        pts = object_points(self.env, obj)
        return (pts.min(0) + pts.max(0)) / 2 - self.ee()

    def _holding(self, obj: str, offset: np.ndarray) -> bool:
        """Whether `obj` still moves with the hand: its centre within 3 cm of where it sat when lifted."""
        return bool(np.linalg.norm(self._grip_offset(obj) - offset) < 0.03)

    def pick_place(self, obj: str, target: str, pred: str) -> Iterator[np.ndarray]:
        p = self.p
        self.rim_tried = []
        for attempt in range(3):
            self.phase = f"grasp {obj}" + (f" (attempt {attempt + 1})" if attempt else "")
            g, yaw, pts = self.plan_grasp(obj)
            z0 = pts[:, 2].min()
            yield from self.close_on(g, yaw, pts[:, 2].max())
            xy, release_z, clear_z = self._target_place(target, pred, pts, g[2], obj)
            lift = np.r_[g[:2], max(clear_z, g[2] + 0.08)]
            yield from self.move(lift, yaw, CLOSE, vmax=p.v_carry, max_steps=40)
            if object_points(self.env, obj)[:, 2].min() > z0 + 0.03:
                break
            yield from self.grip(OPEN)
            yield from self.move(np.r_[g[:2], g[2] + 0.1], yaw, OPEN, max_steps=20)
        else:
            self.failed_reason = f"could not lift {obj}"
            return
        held = object_points(self.env, obj)
        offset = self._grip_offset(obj)
        yaw = self._fit_yaw(target, pred, held, yaw)
        xy, release_z, clear_z = self._target_place(target, pred, held, self.ee()[2], obj)
        xy = xy + (self.ee()[:2] - xy_frame(held)[0])  # keep the grip's offset from the object's centre
        self.phase = f"carry {obj}"
        yield from self.travel(np.r_[xy, clear_z], yaw, CLOSE, held=obj)
        if not self._holding(obj, offset):
            self.failed_reason = f"dropped {obj} while carrying it"
            return
        self.phase = f"place {obj}"
        yield from self.move(np.r_[xy, release_z], yaw, CLOSE, vmax=0.4, max_steps=40)
        # opened wide, a finger would push a neighbour (and wedge the held object): libero_10 8, the second moka pot
        # beside the first. Only for "on": an "in" release (a basket) is left as the libero_object demos were made
        if pred == "on" and self._neighbour_beside_fingers(obj):
            yield from self.grip(OPEN, steps=3)  # robosuite moves the fingers 1/8 of their range per step: ~3 cm apart
            yield from self.move(np.r_[xy, clear_z + 0.05], yaw, 0.0, max_steps=20)  # 0: the fingers stay where they are
        else:
            yield from self.grip(OPEN)
            yield from self.move(np.r_[xy, clear_z + 0.05], yaw, OPEN, max_steps=20)

    def _fit_yaw(self, target: str, pred: str, held: np.ndarray, yaw: float) -> float:
        """The hand's yaw for carrying the held object (points `held`) "in" region `target`: turned so that the object's
        footprint's long axis lies along the region's long axis when the footprint does not fit the region's box as it
        is but does turned (libero_10 5: a book standing 20 deg off the world x axis, 10.5 x 3 cm, into the caddy's
        back compartment, 5.6 x 12.4 cm along y; carried unturned it rested on the compartment's walls). Else `yaw`
        (drawers and regions it fits as it is, or fits neither way, are left as they were)."""
        m = self.env.sim.model._model
        if pred != "in" or target not in [m.site(i).name for i in range(m.nsite)] or self._drawer(target) is not None:
            return yaw
        _c, half = site_box(self.env, target, self.p.site_sizes)
        room = 2 * half[:2] - 0.01
        if np.all(np.ptp(held[:, :2], axis=0) <= room):
            return yaw
        _centre, axes, ext = xy_frame(held)
        long_ax = int(np.argmax(half[:2]))
        if ext[0] > room[long_ax] or ext[1] > room[1 - long_ax]:
            return yaw
        major = float(np.arctan2(axes[0, 1], axes[0, 0]))
        return self.finger_axis_angle() + _wrap_half_pi((0.0 if long_ax == 0 else np.pi / 2) - major)

    def _neighbour_beside_fingers(self, obj: str) -> bool:
        """Whether another object lies where the fingers would go opening wide at the grip site: within 2 cm of the
        finger axis's line, 1.5-6 cm from the grip site along it, from 3 cm below the grip site to 5 cm above."""
        ee, a = self.ee(), self.finger_axis_angle()
        u, w = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
        for o in self.env.raw.objects_dict:
            if o == obj:
                continue
            q = object_points(self.env, o)
            q = q[(q[:, 2] > ee[2] - 0.03) & (q[:, 2] < ee[2] + 0.05)]
            pu, pw = np.abs((q[:, :2] - ee[:2]) @ u), np.abs((q[:, :2] - ee[:2]) @ w)
            if np.any((pw < 0.02) & (pu > 0.015) & (pu < 0.06)):
                return True
        return False

    # ------------------------------------------------------------ public
    def act(self) -> np.ndarray | None:
        """The next action, or None when the plan is finished."""
        if self.done:
            return None
        try:
            return next(self._gen)
        except StopIteration:
            self.done = True
            return None


def unmet_goals(env) -> list[tuple]:
    """The BDDL goal predicates that do not hold now (LIBERO's own check, one predicate at a time)."""
    return [tuple(g) for g in env.raw.parsed_problem["goal_state"] if not env.raw._eval_predicate(g)]


def failure_reason(env, expert: ScriptedExpert, timed_out: bool) -> str:
    """Why an episode failed, named: the expert's own reason (unsupported goal, could not lift, dropped ...),
    else 'timeout in <phase>' or 'plan ended, unmet: <predicates>'."""
    if expert.failed_reason:
        return expert.failed_reason
    unmet = " ".join("(" + " ".join(str(x) for x in g) + ")" for g in unmet_goals(env))
    if timed_out:
        return f"timeout in {expert.phase}" + (f", unmet: {unmet}" if unmet else "")
    return f"plan ended, unmet: {unmet}"


def run_episode(env, seed: int | None = None, init_state=None, max_steps: int | None = None,
                params: ExpertParams | None = None, record=None, noise: float = 0.0) -> dict:
    """Reset `env` (sampled with `seed`, or a fixed `init_state`) and run the expert.

    `record(obs, action)` is called before every step (demo writing) with the expert's own action,
    the label a policy learns. `noise` > 0 executes that action plus Gaussian noise of this standard
    deviation on the three translation dimensions (action units; 0.1 = 5 mm per step), seeded by `seed`:
    DART-style disturbance injection, so the demonstrations visit states off the expert's ideal path
    and label them with the expert's corrections (the closed-loop policy meets such states). The
    gripper and rotation dimensions are executed as the expert emits them. Returns
    {success, steps, reason}. The episode stops at success (after 5 more steps so the
    scene is at rest), at the end of the plan, or at `max_steps`.
    """
    if noise < 0:
        raise ValueError(f"run_episode: noise must be >= 0, got {noise}")
    obs = env.reset(init_state=init_state, seed=seed)
    expert = ScriptedExpert(env, params)
    max_steps = max_steps or SUITE_MAX_STEPS.get(env.suite, 400) + 100
    rng = np.random.default_rng(None if seed is None else seed + 7_919)
    t, succ_at = 0, None
    while t < max_steps:
        a = expert.act()
        if a is None:
            break
        if record is not None:
            record(obs, a)
        if noise > 0:
            a = a.copy()
            a[:3] = np.clip(a[:3] + rng.normal(0.0, noise, 3), -1.0, 1.0)
        obs, _, done, _ = env.step(a)
        t += 1
        if done and succ_at is None:
            succ_at = t
        if succ_at is not None and t >= succ_at + 5:
            break
    success = bool(env.check_success())
    reason = "" if success else failure_reason(env, expert, timed_out=t >= max_steps)
    return dict(success=success, steps=t, reason=reason, obs=obs)


def _init_kind(df):
    """Per row of an expert table: "fixed" (one of LIBERO's init states, `init_state` >= 0) or "sampled"."""
    return np.where(df["init_state"] >= 0, "fixed", "sampled")


def success_table(cfg: Config, suites: Sequence[str], n_seeds: int, tasks: Sequence[int] | None = None,
                  out_csv: Path | None = None, seed0: int = 10_000, fixed: bool = False,
                  kinds: Sequence[str] | None = None, resume: bool = False, episode_fn=None):
    """The expert's success per (suite, task, seed), sampled initial states, no cameras.

    Seeds are `seed0 + k` (k < n_seeds), disjoint from the demo seeds' default range; column `init_state` is -1.
    `fixed`: LIBERO's fixed init states 0..n_seeds-1 instead (column `init_state`; `seed` is -1). `kinds`: any of
    "sampled", "fixed" (default: the one `fixed` names); both = issue 14's table, each task on 50 sampled and on
    LIBERO's 50 fixed states. Each failed row names its reason (column `reason`: unsupported goal, could not lift,
    dropped, timeout in <phase>, plan ended with the unmet predicates). Prints one summary line per task and kind and
    saves the table to `out_csv` after each. `resume`: keep the rows `out_csv` already has for a (suite, task, kind)
    that has all its episodes (those are not re-run); a part-measured one is measured again whole.
    `episode_fn(env, seed=, init_state=)` replaces `run_episode` (tests)."""
    import pandas as pd

    from .env import LiberoEnv, task_names

    if isinstance(suites, str):
        suites = [suites]
    kinds = list(kinds) if kinds else ["fixed" if fixed else "sampled"]
    bad = [k for k in kinds if k not in ("sampled", "fixed")]
    if bad:
        raise ValueError(f"success_table: kinds must be 'sampled' or 'fixed', got {bad}")
    episode_fn = episode_fn or run_episode
    rows: list[dict] = []
    done: set[tuple] = set()
    ran, n_old = False, None  # whether an episode ran; the rows the file had (a resume that runs nothing keeps it)
    ids_of = {su: list(tasks) if tasks is not None else list(range(len(task_names(su)))) for su in suites}
    covered = {(su, int(t), k) for su, ids in ids_of.items() for t in ids for k in kinds}
    if resume and out_csv is not None and Path(out_csv).is_file():
        old = pd.read_csv(out_csv)
        need = {"suite", "task_id", "seed", "init_state", "success", "steps", "reason"}
        if not need <= set(old.columns):
            raise ValueError(f"{out_csv}: not an expert table (columns {sorted(need - set(old.columns))} missing); "
                             "move it away or name another --out")
        old["kind"] = _init_kind(old)
        n_old = len(old)
        for (su, tid, kind), g in old.groupby(["suite", "task_id", "kind"]):
            want = set(range(n_seeds)) if kind == "fixed" else set(range(seed0, seed0 + n_seeds))
            have = set(g["init_state"] if kind == "fixed" else g["seed"])
            if want <= have:
                done.add((su, int(tid), kind))
                keep = g[g["init_state"].isin(want)] if kind == "fixed" else g[g["seed"].isin(want)]
                rows += keep.drop(columns="kind").to_dict("records")
            elif (su, int(tid), kind) not in covered:  # part-measured, and not this run's: kept as it is
                rows += g.drop(columns="kind").to_dict("records")
    for suite, ids in ids_of.items():
        for tid in ids:
            todo = [k for k in kinds if (suite, tid, k) not in done]
            if not todo:
                print(f"{suite:15s} {tid:2d} kept from {out_csv} ({', '.join(kinds)})", flush=True)
                continue
            env = LiberoEnv(suite, tid, cfg, cameras=False)
            ran = True
            try:
                for kind in todo:
                    t0, sub = time.time(), []
                    for k in range(n_seeds):
                        r = (episode_fn(env, init_state=k) if kind == "fixed"
                             else episode_fn(env, seed=seed0 + k))
                        sub.append(dict(suite=suite, task_id=tid, task=env.task_name,
                                        seed=-1 if kind == "fixed" else seed0 + k,
                                        init_state=k if kind == "fixed" else -1, success=int(r["success"]),
                                        steps=r["steps"], reason=r["reason"]))
                    rows += sub
                    rate = np.mean([r["success"] for r in sub])
                    print(f"{suite:15s} {tid:2d} {env.task_name[:60]:60s} {kind:7s} {rate * 100:5.1f}% "
                          f"({sum(r['success'] for r in sub)}/{len(sub)}) {np.mean([r['steps'] for r in sub]):.0f} "
                          f"steps {(time.time() - t0) / max(n_seeds, 1):.1f} s/ep", flush=True)
                    _save(pd.DataFrame(rows), out_csv)  # after every task and kind: an interrupted run keeps it
            finally:
                env.close()
    df = pd.DataFrame(rows)
    if ran or n_old != len(rows):  # else every row was kept: the file stays as it is, byte for byte
        _save(df, out_csv)
    return df


def success_markdown(df, solved_at: float = 0.9) -> str:
    """The expert table of docs/simulator.md from `success_table`'s rows: per task the successes on sampled and on
    fixed initial states (k/n, %), mean steps, the successes that end within the suite's evaluation horizon
    (config.SUITE_MAX_STEPS: the steps LIBERO's protocol gives a policy; a demonstration longer than it teaches a
    policy an episode it cannot finish in time), whether both kinds reach `solved_at`, and the failure reasons seen
    (the phase names only, counted), in the order of config.SUITES and task ids; the last lines count the tasks
    solved within the horizon and solved at all."""
    import pandas as pd

    from ..config import SUITE_MAX_STEPS, SUITES

    df = df.copy()
    df["kind"] = _init_kind(df)
    rank = {s: i for i, s in enumerate(SUITES)}
    df = df.assign(_rank=df["suite"].map(lambda s: rank.get(s, len(rank)))).sort_values(["_rank", "task_id"],
                                                                                         kind="stable")
    lines = ["| suite | id | task | sampled | fixed | mean steps | solved within the eval horizon | status | "
             "failure reasons |", "|---|---|---|---|---|---|---|---|---|"]
    n_ok = n_all = 0
    late: list[str] = []  # tasks solved, but at < solved_at within the horizon
    for (suite, tid), g in df.groupby(["suite", "task_id"], sort=False):
        cells, ok = {}, True
        for kind in ("sampled", "fixed"):
            h = g[g["kind"] == kind]
            if len(h):
                cells[kind] = f"{int(h['success'].sum())}/{len(h)} ({100 * h['success'].mean():.0f}%)"
                ok = ok and h["success"].mean() >= solved_at
            else:
                cells[kind], ok = "not run", False
        reasons = pd.Series([str(r).split(",")[0].split(" (")[0] for r in g.loc[g["success"] == 0, "reason"]])
        why = "; ".join(f"{k} x{v}" for k, v in reasons.value_counts().items()) if len(reasons) else ""
        status = "solved" if ok else "**not solved**"
        n_ok, n_all = n_ok + ok, n_all + 1
        horizon = SUITE_MAX_STEPS.get(suite)
        if horizon is None:
            in_time = "no horizon"
        else:
            k = int(((g["success"] == 1) & (g["steps"] <= horizon)).sum())
            in_time = f"{k}/{len(g)} ({100 * k / len(g):.0f}%) in {horizon}"
            if ok and k / len(g) < solved_at:
                late.append(f"{suite} {int(tid)} ({k}/{len(g)})")
        lines.append(f"| {suite} | {int(tid)} | {str(g['task'].iloc[0]).replace('_', ' ')} | {cells['sampled']} | "
                     f"{cells['fixed']} | {g['steps'].mean():.0f} | {in_time} | {status} | {why} |")
    lines += ["", f"Solved but under {solved_at:.0%} within the suite's evaluation horizon (both kinds together; "
              "the steps counted as the expert counts them, up to 5 after the success): "
              + (", ".join(late) if late else "none") + ".",
              "", f"Solved (>= {solved_at:.0%} on both kinds): {n_ok} of the {n_all} tasks in the table."]
    return "\n".join(lines) + "\n"


EXPERT_TABLE_MARKS = ("<!-- expert-table: begin (oawam expert --doc) -->", "<!-- expert-table: end -->")


def write_doc_table(doc: Path, table_md: str, source: str) -> None:
    """Replace the block between EXPERT_TABLE_MARKS in `doc` with `table_md` (and a line naming `source`); a doc
    without both marks is refused by name and left as it is."""
    doc = Path(doc)
    text = doc.read_text()
    begin, end = EXPERT_TABLE_MARKS
    i, j = text.find(begin), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"{doc}: no expert-table block (a line '{begin}' and, after it, '{end}'): add both where the "
                         "table goes; nothing was written")
    block = f"{begin}\nRows: `{source}`.\n\n{table_md}"
    atomic_write(doc, lambda tmp: tmp.write_text(text[:i] + block + text[j:]))


def _save(df, out_csv: Path | None) -> None:
    """Write the table atomically (temporary name, then rename)."""
    if out_csv is not None:
        atomic_write(Path(out_csv), lambda tmp: df.to_csv(tmp, index=False))
