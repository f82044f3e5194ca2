"""Training samples: normalization, the perception cache, (episode, pivot) samples and the batch (App. B).

App. B fixes the data side:
- action normalization: the six delta dimensions are clipped per dimension to the 1st/99th percentile of
  the training split and rescaled to [-1, 1]; the gripper is binarized to -1 (open) / +1 (close). The
  statistics are fitted on the training split only and saved as JSON next to the cache (`stats.json`).
  Proprioception for path S is normalized the same way (percentile clip + rescale, the kit's choice of
  range for the 256 uniform bins);
- frozen perception runs once per demonstration and is cached (`build_cache`);
- a sample is a demonstration and a pivot t: the T history frames t-T+1..t (left-padded with the first
  frame), the past-action window a_{t-T+1..t-1} (zeros before the episode starts), and the H-step chunk
  a_{t..t+H-1}, right-padded with the terminal action; explicit masks (`action_mask`, `world_mask`,
  `vq_mask`) carry the padding to every loss.

`collate(samples)` gives exactly the batch dict of `docs/interfaces.md`; `online_batch` builds the same
batch from a live episode (the policy at evaluation time). `fake_episode` makes synthetic observations in
the simulator's obs format, for tests.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import torch

from .config import PRIVILEGED_INPUTS, Config, demo_source, nonprivileged, perception_inputs
from .paths import cache_dir, demos_dir
from .sequence import build_sequence, sequence_layout

STATS_FILE = "stats.json"
INDEX_FILE = "index.json"


# ---- normalization (App. B "Action normalization") ----------------------------------------------
def fit_stats(actions: list[np.ndarray], states: list[np.ndarray], episodes: list[str] | None = None) -> dict:
    """Per-dimension 1st/99th percentiles of the TRAINING episodes' actions (N_i, 7) and states (N_i, 7)."""
    if not actions:
        raise ValueError("fit_stats: no training episodes")
    a = np.concatenate([np.asarray(x, dtype=np.float64) for x in actions])
    s = np.concatenate([np.asarray(x, dtype=np.float64) for x in states])
    return {"action_p01": np.percentile(a[:, :6], 1, axis=0).tolist(),
            "action_p99": np.percentile(a[:, :6], 99, axis=0).tolist(),
            "state_p01": np.percentile(s, 1, axis=0).tolist(), "state_p99": np.percentile(s, 99, axis=0).tolist(),
            "gripper": "sign: a >= 0 -> +1 (close), a < 0 -> -1 (open)", "fitted_on": "train",
            "n_frames": int(len(a)), "episodes": list(episodes or [])}


def _rescale(x: np.ndarray, lo, hi) -> np.ndarray:
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    span = np.where(hi - lo > 1e-8, hi - lo, 1.0)
    y = 2 * (np.clip(x, lo, hi) - lo) / span - 1
    return np.where(hi - lo > 1e-8, y, 0.0)  # a constant dimension maps to 0


def _check_stats(stats: dict | None) -> dict:
    if stats is None:
        raise ValueError("normalization statistics are missing (build the cache with `oawam cache` or pass "
                         "the checkpoint's data_stats)")
    for k in ("action_p01", "action_p99", "state_p01", "state_p99"):
        if k not in stats:
            raise ValueError(f"normalization statistics lack key '{k}'")
    return stats


def normalize_action(a: np.ndarray, stats: dict) -> np.ndarray:
    """(..., 7) env actions -> (..., 7) in [-1, 1]: percentile clip + rescale, gripper binarized to +-1."""
    st = _check_stats(stats)
    a = np.asarray(a, dtype=np.float64)
    if not np.isfinite(a).all():
        raise ValueError("normalize_action: NaN/inf in the actions")
    out = np.empty_like(a)
    out[..., :6] = _rescale(a[..., :6], st["action_p01"], st["action_p99"])
    out[..., 6] = np.where(a[..., 6] >= 0, 1.0, -1.0)
    return out.astype(np.float32)


def unnormalize_action(a: np.ndarray, stats: dict) -> np.ndarray:
    """Inverse of `normalize_action` inside the clip range: (..., 7) in [-1, 1] -> env actions."""
    st = _check_stats(stats)
    a = np.clip(np.asarray(a, dtype=np.float64), -1, 1)
    lo, hi = np.asarray(st["action_p01"]), np.asarray(st["action_p99"])
    out = np.empty_like(a)
    out[..., :6] = lo + (a[..., :6] + 1) / 2 * (hi - lo)
    out[..., 6] = np.where(a[..., 6] >= 0, 1.0, -1.0)
    return out


def normalize_state(s: np.ndarray, stats: dict) -> np.ndarray:
    """(..., 7) proprioception -> [-1, 1] (percentile clip + rescale), the input of path S's 256 bins."""
    st = _check_stats(stats)
    s = np.asarray(s, dtype=np.float64)
    if not np.isfinite(s).all():
        raise ValueError("normalize_state: NaN/inf in the state")
    return _rescale(s, st["state_p01"], st["state_p99"]).astype(np.float32)


# ---- synthetic episodes (for tests) -------------------------------------------------------------
FAKE_BDDL = {"language": "pick up the ketchup and place it in the basket",
             "objects": {"ketchup_1": "ketchup", "basket_1": "basket", "milk_1": "milk", "butter_1": "butter",
                         "bbq_sauce_1": "bbq_sauce", "cream_cheese_1": "cream_cheese", "tomato_sauce_1": "tomato_sauce",
                         "orange_juice_1": "orange_juice", "salad_dressing_1": "salad_dressing",
                         "alphabet_soup_1": "alphabet_soup", "chocolate_pudding_1": "chocolate_pudding",
                         "floor": "floor"},
             "obj_of_interest": ("ketchup_1", "basket_1"), "goal": (("in", "ketchup_1", "basket_1_contain_region"),)}


def _draw_box(img: np.ndarray, seg: np.ndarray, xy: np.ndarray, k: int, h: int, color: np.ndarray) -> None:
    """Paint instance k as a square of half-width h at world xy (x -> row, y -> column) in img and seg."""
    C = img.shape[0]
    u, v = int((xy[1] + 0.5) * C), int((xy[0] + 0.5) * C)
    seg[max(v - h, 0):v + h, max(u - h, 0):u + h] = k
    img[max(v - h, 0):v + h, max(u - h, 0):u + h] = color


def fake_episode(cfg: Config, n_frames: int = 8, seed: int = 0, n_objects: int = 4, depth: bool = False) -> dict:
    """A synthetic episode in the simulator's obs format (docs/interfaces.md), no simulator needed.

    A floor scene with `n_objects` boxes (ketchup_1, basket_1, then other LIBERO objects); the gripper
    carries the ketchup towards the basket. Returns {'obs': [n_frames obs dicts], 'actions': (n_frames, 7),
    'bddl': a parsed-BDDL dict for `EpisodePerception.reset(obs, bddl=...)`, 'instruction', 'suite', 'task_id'}.
    With `depth`, every obs also has 'agentview_depth' and 'agentview_intrinsics' (cfg.pose_source="camera")
    of a virtual camera 1 m above the floor looking down (pixel = world xy as drawn; boxes 5 cm tall, the
    gripper's square at its height); without it the episode is exactly as before.
    """
    C = cfg.camera_size
    rng = np.random.default_rng(seed)
    names = [n for n in FAKE_BDDL["objects"] if n != "floor"][:n_objects]
    if len(names) < n_objects:
        raise ValueError(f"fake_episode: at most {len(names)} objects")
    seg_names = ["background"] + names + ["OnTheGroundPanda0", "PandaGripper0"]
    xy = rng.uniform(-0.35, 0.35, (n_objects, 2))
    xy[1] = [0.0, 0.3]  # basket
    colors = rng.integers(30, 255, (n_objects + 1, 3))
    obs, acts = [], []
    for t in range(n_frames):
        a = t / max(n_frames - 1, 1)
        pos = xy.copy()
        pos[0] = (1 - a) * xy[0] + a * xy[1]  # the ketchup travels to the basket
        ee_t = np.array([pos[0, 0], pos[0, 1], 0.3 - 0.2 * min(2 * a, 1)])
        img = np.full((C, C, 3), 90, np.uint8)
        seg = np.zeros((C, C), np.int32)
        half = max(C // 16, 1)

        for k in range(n_objects - 1, -1, -1):
            _draw_box(img, seg, pos[k], k + 1, half * (2 if k == 1 else 1), colors[k])
        _draw_box(img, seg, ee_t[:2] + np.array([0.05, 0.0]), n_objects + 2, half // 2 + 1, colors[n_objects])
        quat = np.array([np.cos(0.1 * t), 0.0, 0.0, np.sin(0.1 * t)])
        poses = {n: np.concatenate([[pos[k, 0], pos[k, 1], 0.05], quat if k == 0 else [1, 0, 0, 0]])
                 for k, n in enumerate(names)}
        state = np.concatenate([ee_t, [np.pi, 0.0, 0.0], [0.08 if a < 0.5 else 0.02]])
        obs.append({"agentview_rgb": img, "eye_in_hand_rgb": img[::-1].copy(), "seg": seg, "seg_names": seg_names,
                    "object_poses": poses, "state": state, "instruction": FAKE_BDDL["language"], "success": t == n_frames - 1})
        if depth:
            dep = np.where(seg > 0, 1.0 - 0.05, 1.0).astype(np.float32)
            dep[seg == n_objects + 2] = 1.0 - ee_t[2]
            obs[-1].update(agentview_depth=dep, agentview_intrinsics=np.array([[C, 0, C / 2], [0, C, C / 2], [0, 0, 1.0]]))
        d = np.concatenate([rng.normal(0, 0.3, 6), [1.0 if a >= 0.5 else -1.0]])
        acts.append(d)
    return {"obs": obs, "actions": np.asarray(acts, dtype=np.float32), "bddl": FAKE_BDDL,
            "instruction": FAKE_BDDL["language"], "suite": "libero_object", "task_id": None}


# ---- demos -> observations ----------------------------------------------------------------------
def demo_observations(demo: dict) -> list[dict]:
    """A demo dict from `data.read_demo` -> one obs dict per frame (the simulator's format).

    With 'agentview_depth' (N, C, C) and 'agentview_intrinsics' (3, 3) in the demo (`render_depths`, for
    cfg.pose_source = "camera"), each obs carries them too."""
    names = list(demo["object_names"])
    poses = np.asarray(demo["object_poses"])
    grip = np.asarray(demo["gripper_states"])
    ee = np.asarray(demo["ee_states"])
    out = []
    for i in range(len(demo["actions"])):
        out.append({"agentview_rgb": demo["agentview_rgb"][i], "seg": demo["agentview_seg"][i],
                    "seg_names": list(demo["seg_names"]), "object_poses": {n: poses[i, m] for m, n in enumerate(names)},
                    "state": np.concatenate([ee[i], [grip[i, 0] - grip[i, 1]]]), "instruction": demo["instruction"]})
        if "agentview_depth" in demo:
            out[-1].update(agentview_depth=demo["agentview_depth"][i], agentview_intrinsics=demo["agentview_intrinsics"])
    return out


def render_depths(env, states: np.ndarray, seg: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Replay recorded MuJoCo states (N, D) in a depth-rendering `LiberoEnv` of the demo's task ->
    (agentview metric depth (N, C, C) float32, intrinsics (3, 3)). Demo files store no depth; the cache of
    cfg.pose_source = "camera" renders it so (one render a frame: ~50 ms at 64 px on one core here). With the recorded masks `seg` (N, C, C),
    the middle frame is also observed in full, and masks that differ from the recorded ones on more than 1% of
    the pixels raise ValueError (the replay is not the recorded scene; replayed states match the recorded masks
    on ~99.7% of the pixels)."""
    if not getattr(env, "depth", False):
        raise ValueError("render_depths: the env renders no depth; build LiberoEnv(..., depth=True)")
    depths = []
    states = np.asarray(states, dtype=np.float64)
    for st in states:
        env.set_state(st)
        depths.append(env.render_depth())
    if seg is not None:  # one full observation checks that the replay is the recorded scene
        i = len(states) // 2
        env.set_state(states[i])
        bad = float((env.observe()["seg"] != np.asarray(seg[i])).mean())
        if bad > 0.01:
            raise ValueError(f"render_depths: frame {i}: the replayed masks differ from the recorded ones on "
                             f"{bad:.1%} of the pixels (not the recorded scene?)")
    return np.stack(depths).astype(np.float32), np.asarray(env.intrinsics(), dtype=np.float64)


# ---- the perception cache -----------------------------------------------------------------------
def settle_frames(actions: np.ndarray) -> int:
    """Leading no-op frames of a demo (zero motion, gripper open): the expert's wait for objects to settle.

    The cache drops them, so a training episode starts from a settled scene at frame 0, as a closed-loop
    episode does (`evaluate.run_episode` steps LIBERO's 10 settle no-ops before the policy's first frame).
    At least one frame is always kept."""
    a = np.asarray(actions)
    still = (np.abs(a[:, :6]).max(-1) == 0) & (a[:, 6] < 0)
    n = int(np.argmin(still)) if not still.all() else len(a) - 1
    return min(n, len(a) - 1)


def perceive_episode(perception, obs: list[dict], suite: str | None = None, task_id: int | None = None,
                     bddl: dict | None = None, instruction: str | None = None, chunk: int = 64) -> dict:
    """Run frozen perception over one episode's observations -> numpy arrays of the cache."""
    first = perception.reset(obs[0], suite, task_id, instruction=instruction, bddl=bddl)
    parts = [perception.frames(obs[i:i + chunk]) for i in range(0, len(obs), chunk)]
    fr = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    # float32, as the policy's online path computes them: an fp16 cache would train on rounded slot vectors
    # (positions off by up to ~0.5 mm) that the live policy never sees (tests/test_policy.py, skew test)
    return {"raw": fr["raw"].numpy().astype(np.float32), "pose": fr["pose"].numpy().astype(np.float32),
            "feat": fr["feat"].numpy().astype(np.float32), "visible": fr["visible"].numpy(),
            "vq": fr["vq"].numpy().astype(np.int32), "valid": perception.valid.copy(), "role": perception.role.copy(),
            "addr_in": first["addr_in"].numpy().astype(np.float32), "role_target": perception.role_target.copy(),
            "distractor_mask": perception.distractor_mask.copy(),
            "state": np.stack([np.asarray(o["state"], dtype=np.float32) for o in obs])}


def split_episodes(keys: list[str], seed: int, val_frac: float = 0.1) -> dict[str, str]:
    """Seeded train/val split by episode (at least one val episode when there are two or more)."""
    rng = np.random.default_rng(seed)
    n_val = int(round(len(keys) * val_frac)) if len(keys) >= 2 else 0
    n_val = max(n_val, 1) if len(keys) >= 2 else 0
    val = set(rng.choice(len(keys), n_val, replace=False).tolist()) if n_val else set()
    return {k: ("val" if i in val else "train") for i, k in enumerate(keys)}


def default_cache(cfg: Config) -> Path:
    """Where the preset's perception cache lives: `data/cache/<preset>` with the privileged inputs (the default),
    `data/cache/<preset>__<field>-<value>...` for a non-privileged setting (config.PRIVILEGED_INPUTS), so that
    building one never overwrites the other."""
    diff = [f"{k}-{v}" for k, v in nonprivileged(perception_inputs(cfg)).items()]
    root = cache_dir(cfg.name)
    return root if not diff else root.with_name("__".join([root.name, *diff]))


def cache_inputs(index: dict) -> dict[str, str]:
    """The perception inputs a cache was built with (its index.json backend 'privileged' entry, written whenever
    they are not the defaults; a cache without it was built with the defaults)."""
    return {**PRIVILEGED_INPUTS, **((index.get("backend") or {}).get("privileged") or {})}


def write_cache(cfg: Config, episodes: list[dict], out: Path | None = None, backend: dict | None = None) -> Path:
    """Write perceived episodes (dicts of `perceive_episode` + 'actions', 'instruction', 'key', ...) as a cache.

    Splits by episode, fits the normalization statistics on the train split only and writes `stats.json`.
    """
    out = Path(out) if out is not None else default_cache(cfg)
    backend = dict(backend or {})
    if nonprivileged(perception_inputs(cfg)):  # the setting the slots were computed with, checked on read
        backend["privileged"] = perception_inputs(cfg)
    out.mkdir(parents=True, exist_ok=True)
    keys = [e["key"] for e in episodes]
    if len(set(keys)) != len(keys):
        raise ValueError("write_cache: episode keys are not unique")
    split = split_episodes(keys, cfg.seed)
    index = []
    for e in episodes:
        arrays = {k: v for k, v in e.items() if isinstance(v, np.ndarray)}
        np.savez(out / f"{e['key']}.npz", **arrays)
        index.append({"key": e["key"], "split": split[e["key"]], "n_frames": int(len(e["actions"])),
                      "instruction": e["instruction"], "suite": e.get("suite"), "task_id": e.get("task_id"),
                      "source": e.get("source", ""), "settle_frames_dropped": int(e.get("settle_frames_dropped", 0))})
    train = [e for e in episodes if split[e["key"]] == "train"]
    stats = fit_stats([e["actions"] for e in train], [e["state"] for e in train], [e["key"] for e in train])
    (out / STATS_FILE).write_text(json.dumps(stats, indent=1))
    (out / INDEX_FILE).write_text(json.dumps({"preset": cfg.name, "backend": backend or {}, "episodes": index}, indent=1))
    return out


def check_demo_origin(attrs: dict, path, suite: str, preset: str) -> None:
    """Refuse a demo file written for another suite or preset than the one being cached (both names in the error).
    `attrs`: the file's `data` attributes (`data.file_attrs`). An attribute the file lacks (LIBERO's own hdf5 files
    have no `preset`) is not a mismatch."""
    from .data import DatasetError

    for what, wanted in (("suite", suite), ("preset", preset)):
        made_for = str(attrs.get(what, ""))
        if made_for and made_for != wanted:
            raise DatasetError(path, f"data.attrs['{what}']", f"is {made_for!r}, but this cache is built for {what} "
                                                              f"{wanted!r}: the file was written for another {what}; "
                                                              f"move it out of {Path(path).parent}")


def build_cache(cfg: Config, out: Path | None = None, vq=None, labels=None, max_episodes: int | None = None) -> Path:
    """Run frozen perception once over the preset's demos (all of cfg.suites) and cache it."""
    from .data import file_attrs, list_demos, read_demo
    from .perception import EpisodePerception
    from .sim.env import resolve_task
    from .vq import load_vq

    by_suite = {}  # every suite's demos listed and each file's origin checked before any perception is spent
    src = demo_source(cfg)  # lite4 reads lite's demos
    for suite in cfg.suites:
        d = demos_dir(src, suite)
        if not d.exists():
            raise FileNotFoundError(f"no demos for suite {suite} at {d}; run `oawam demos --preset {src} "
                                    f"--suite {suite}` first")
        by_suite[suite] = list_demos(d)
        for path in dict.fromkeys(p for p, _ in by_suite[suite]):
            check_demo_origin(file_attrs(path), path, suite, src)
    perception = EpisodePerception(cfg, vq if vq is not None else load_vq(cfg), labels)
    print(f"[cache] backends: {perception.backend}")
    episodes = []
    depth_env = None  # pose_source="camera": one depth-rendering env of the current task (one per process)
    for suite, demos in by_suite.items():
        for path, i in demos:
            if max_episodes is not None and len(episodes) >= max_episodes:
                break
            demo = read_demo(path, i)
            task_id, _ = resolve_task(suite, demo["task_name"] or Path(path).name.replace("_demo.hdf5", ""))
            lead = settle_frames(demo["actions"])
            if cfg.pose_source == "camera":
                if depth_env is None or (depth_env.suite, depth_env.task_id) != (suite, task_id):
                    from .sim.env import LiberoEnv

                    if depth_env is not None:
                        depth_env.close()
                    depth_env = LiberoEnv(suite, task_id, cfg, wrist=False, depth=True,
                                          mesh_grid_mm=0.0)  # the demos' own meshes
                demo["agentview_depth"], demo["agentview_intrinsics"] = render_depths(
                    depth_env, demo["states"], demo["agentview_seg"])
            ep = perceive_episode(perception, demo_observations(demo)[lead:], suite, task_id,
                                  instruction=demo["instruction"])
            ep.update(actions=np.asarray(demo["actions"][lead:], dtype=np.float32), instruction=demo["instruction"],
                      settle_frames_dropped=np.int64(lead),
                      key=f"{suite}__t{task_id}__{Path(path).stem}__d{i}", suite=suite, task_id=task_id,
                      source=f"{path}:demo_{i}")
            episodes.append(ep)
            print(f"[cache] {ep['key']}: {len(ep['actions'])} frames")
    if depth_env is not None:
        depth_env.close()
    if not episodes:
        raise FileNotFoundError(f"no demonstrations found for preset '{cfg.name}' in suites {cfg.suites}")
    path = write_cache(cfg, episodes, out, perception.backend)
    print(f"[cache] {len(episodes)} episodes -> {path}")
    return path


# ---- samples ------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=8)
def _tokenizer(cfg: Config):
    from .language import TextTokenizer

    return TextTokenizer(cfg)


def make_sample(cfg: Config, ep: dict, t: int, stats: dict, text_ids: torch.Tensor) -> dict:
    """One training sample at pivot t of a cached episode (numpy arrays, see module docstring)."""
    T, H = cfg.history, cfg.chunk
    n = len(ep["actions"])
    if not 0 <= t < n:
        raise IndexError(f"pivot {t} outside the episode's {n} frames")
    hist = np.arange(t - T + 1, t + 1)
    real = hist >= 0  # False on left padding
    fidx = np.clip(hist, 0, None)
    nxt = fidx + 1
    has_next = real & (nxt < n)
    nxt = np.clip(nxt, 0, n - 1)
    valid, role = ep["valid"].astype(bool), ep["role"].astype(np.int64)
    obj = valid & (role == 1)
    acts = normalize_action(ep["actions"], stats)  # (n, 7)
    past_idx = np.arange(t - T + 1, t)  # a_{t-T+1..t-1}
    past = np.where((past_idx >= 0)[:, None], acts[np.clip(past_idx, 0, None)], 0.0).astype(np.float32)
    chunk_idx = np.arange(t, t + H)
    action_mask = chunk_idx < n
    chunk = acts[np.clip(chunk_idx, 0, n - 1)]  # right-padded with the terminal action
    return {
        "text_ids": text_ids, "state": normalize_state(ep["state"][t], stats),
        "vq": ep["vq"][fidx].astype(np.int64), "past_actions": past,
        "slot_raw": ep["raw"][fidx].astype(np.float32), "slot_addr_in": ep["addr_in"].astype(np.float32),
        "slot_valid": valid, "slot_role": role, "slot_pose": ep["pose"][fidx].astype(np.float32),
        "frame_index": fidx.astype(np.int64),
        "world_cnt": ep["feat"][nxt].astype(np.float32), "world_pose": ep["pose"][nxt].astype(np.float32),
        "world_mask": has_next[:, None] & obj[None, :], "vq_target": ep["vq"][nxt].astype(np.int64),
        "vq_mask": has_next, "actions": chunk.astype(np.float32), "action_mask": action_mask,
        "role_target": ep["role_target"].astype(np.int64), "distractor_mask": ep["distractor_mask"].astype(bool),
    }


def _demo_number(entry: dict) -> int:
    """The demo's index in its task file, from the cache key's '__d<k>' suffix (-1 if it has none)."""
    tail = str(entry.get("key", "")).rsplit("__d", 1)
    return int(tail[1]) if len(tail) == 2 and tail[1].isdigit() else -1


class SampleDataset(torch.utils.data.Dataset):
    """Every (episode, pivot t) of one split of the cache; item -> one sample dict (see `make_sample`)."""

    def __init__(self, cfg: Config, split: str = "train", cache: Path | None = None):
        if split not in ("train", "val"):
            raise ValueError(f"SampleDataset: split must be 'train' or 'val', got {split!r}")
        self.cfg, self.split = cfg, split
        root = Path(cache) if cache is not None else default_cache(cfg)
        sets = "".join(f" --set {k}={v}" for k, v in nonprivileged(perception_inputs(cfg)).items())
        if not (root / INDEX_FILE).exists():
            raise FileNotFoundError(f"no perception cache at {root}; build it with `oawam cache --preset {cfg.name}"
                                    f"{sets}`")
        index = json.loads((root / INDEX_FILE).read_text())
        if cache_inputs(index) != perception_inputs(cfg):  # slots computed with other inputs than the model reads
            raise ValueError(f"perception cache {root} was built with {cache_inputs(index)}, but the config asks for "
                             f"{perception_inputs(cfg)}: build the matching cache with `oawam cache --preset "
                             f"{cfg.name}{sets}`")
        self.stats = json.loads((root / STATS_FILE).read_text())
        self.backend = index.get("backend", {})
        self.episodes, self.items = [], []
        tok = _tokenizer(cfg)
        chosen = [e for e in index["episodes"] if e["split"] == split]
        if split == "train" and cfg.train_demos > 0:  # the demos curve: the first k training demos of each task
            def task_of(e: dict) -> tuple[str, int]:
                return str(e.get("suite") or ""), -1 if e.get("task_id") is None else int(e["task_id"])

            chosen.sort(key=lambda e: (*task_of(e), _demo_number(e)))
            seen: dict[tuple, int] = {}
            keep = []
            for e in chosen:
                task = task_of(e)
                if seen.get(task, 0) < cfg.train_demos:
                    seen[task] = seen.get(task, 0) + 1
                    keep.append(e)
            chosen = keep
        for e in chosen:
            with np.load(root / f"{e['key']}.npz") as z:
                ep = {k: z[k] for k in z.files}
            if ep["raw"].shape[1:] != (cfg.n_slots, cfg.raw_dim) or ep["vq"].shape[1] != cfg.n_codes:
                raise ValueError(f"cache {root / (e['key'] + '.npz')}: key 'raw' or 'vq' has shape "
                                 f"{ep['raw'].shape}/{ep['vq'].shape}, not preset '{cfg.name}''s")
            ep["text_ids"] = tok.encode(e["instruction"])
            ep["key"] = e["key"]
            k = len(self.episodes)
            self.episodes.append(ep)
            self.items += [(k, t) for t in range(e["n_frames"])]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        k, t = self.items[i]
        ep = self.episodes[k]
        sample = make_sample(self.cfg, ep, t, self.stats, ep["text_ids"])
        sample["_cfg"] = self.cfg  # lets `collate(samples)` build the sequence without a cfg argument
        return sample


# ---- batches ------------------------------------------------------------------------------------
BATCH_KEYS = ("input_ids", "token_type", "position_ids", "attn_mask", "slot_raw", "slot_addr_in", "slot_valid",
              "slot_role", "slot_pose", "frame_index", "world_cnt", "world_pose", "world_mask", "vq_target", "vq_mask",
              "actions", "action_mask", "role_target", "distractor_mask")
_FLOAT = ("slot_raw", "slot_addr_in", "slot_pose", "world_cnt", "world_pose", "actions")
_BOOL = ("slot_valid", "world_mask", "vq_mask", "action_mask", "distractor_mask")


def collate(samples: list[dict], cfg: Config | None = None) -> dict[str, torch.Tensor]:
    """Stack samples and build the sequence: exactly the batch dict of docs/interfaces.md."""
    if not samples:
        raise ValueError("collate: no samples")
    cfg = cfg or samples[0].get("_cfg")
    st = {k: torch.stack([torch.as_tensor(np.asarray(s[k])) for s in samples])
          for k in samples[0] if not k.startswith("_")}
    if cfg is None:
        raise ValueError("collate: pass cfg (samples from SampleDataset carry it)")
    seq = build_sequence(cfg, st["text_ids"], st["state"], st["vq"], st["past_actions"], st["slot_valid"].bool(),
                         layout=_layout(cfg))
    batch = dict(seq)
    for k in BATCH_KEYS[4:]:
        v = st[k]
        batch[k] = v.float() if k in _FLOAT else (v.bool() if k in _BOOL else v.long())
    return batch


@functools.lru_cache(maxsize=8)
def _layout(cfg: Config):
    return sequence_layout(cfg)


def online_batch(cfg: Config, history: dict, stats: dict, instruction: str | None = None) -> dict[str, torch.Tensor]:
    """The batch (B = 1) for a live episode, as the policy builds it at evaluation time.

    history: {'frames': T perception frame dicts (oldest first), 'frame_index': T ints, 'past_actions':
    (T-1, 7) normalized, 'state': (7,) raw proprioception, 'instruction', 'addr_in' (S, addr_in_dim),
    'role_target' (2,), 'distractor_mask' (S,)}. Targets are zeros and their masks False.
    """
    T, S = cfg.history, cfg.n_slots
    frames = history["frames"]
    if len(frames) != T:
        raise ValueError(f"online_batch: history has {len(frames)} frames, expected T={T}")
    text = instruction or history.get("instruction")
    if not text:
        raise ValueError("online_batch: no instruction in the history")
    past = np.asarray(history["past_actions"], dtype=np.float32).reshape(T - 1, cfg.action_dim)

    def stack(key):
        return np.stack([np.asarray(f[key]) for f in frames])

    valid = np.asarray(frames[-1]["valid"], dtype=bool)
    sample = {
        "text_ids": _tokenizer(cfg).encode(text), "state": normalize_state(history["state"], stats),
        "vq": stack("vq").astype(np.int64), "past_actions": past, "slot_raw": stack("raw").astype(np.float32),
        "slot_addr_in": np.asarray(history["addr_in"], dtype=np.float32), "slot_valid": valid,
        "slot_role": np.asarray(frames[-1]["role"], dtype=np.int64), "slot_pose": stack("pose").astype(np.float32),
        "frame_index": np.asarray(history["frame_index"], dtype=np.int64),
        "world_cnt": np.zeros((T, S, cfg.cnt_dim), np.float32), "world_pose": np.zeros((T, S, cfg.pose_dim), np.float32),
        "world_mask": np.zeros((T, S), bool), "vq_target": np.zeros((T, cfg.n_codes), np.int64),
        "vq_mask": np.zeros(T, bool), "actions": np.zeros((cfg.chunk, cfg.action_dim), np.float32),
        "action_mask": np.zeros(cfg.chunk, bool), "role_target": np.asarray(history["role_target"], dtype=np.int64),
        "distractor_mask": np.asarray(history["distractor_mask"], dtype=bool),
    }
    return collate([sample], cfg)
