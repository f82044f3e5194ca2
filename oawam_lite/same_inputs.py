"""Which episodes a perception switch changes (issue 13's `slot_source` and `roles_from`).

These two switches of config.PRIVILEGED_INPUTS act through `EpisodePerception.reset` alone (`pose_source`
changes every frame's pose; it is trained, and can only be the base here): after reset, every frame's slots
follow from the observation and the episode state that reset fixed (slot order, phrases and labels, named flags,
roles, the distractor mask, the surface height, addr_in). `check` compares that state under a base setting (the
privileged inputs, or the camera-frame pose) and under the base plus the switch on

- every training demonstration of the preset (its first frame after the settle no-ops, as the cache starts), and
- every episode of the attribution table's cells (`scripts/nonpriv.sh`): in distribution, tasks x init states
  0..9, and the camera axis at levels 1, 3, 5, tasks x init states 0..4, each from the episode's own settled
  first observation (`evaluate.run_episode`, run seed 0, with no policy step).

One row per episode: the setting and the base it is compared against, where ("demo" / "eval"), task, axis,
level, episode (the demo's key or the init state), the fields that differ ('' where none), the objects unseen in
the first frame, the switch's warnings.

Where no training demonstration differs, training with the switch reads the same cache to the bit as the
base's training: `relabel` then ships the base's weights under the switch's config (meta.json records where
they come from and why) instead of a second training of ~2 h per variant. The evaluation still runs with the
switch on; episodes whose first frame the check finds unchanged must then give the base's rows' success
(episodes are deterministic per seed on one host), which `matches` counts.
"""

from __future__ import annotations

import json
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from .config import PRIVILEGED_INPUTS, demo_source, get_config, nonprivileged

COLUMNS = ["setting", "against", "where", "suite", "task", "axis", "level", "episode", "differs", "unseen", "warning"]
# the attribution table's cells (scripts/nonpriv.sh): (axis, level, init states), run seed 0
CELLS = (("none", 0, 10), ("camera", 1, 5), ("camera", 3, 5), ("camera", 5, 5))
_FIELDS = ("slot_names", "slot_phrases", "named", "role_target", "distractor_mask", "surface_z")


def episode_state(p) -> dict:
    """The per-episode state an `EpisodePerception` fixed at reset (every later frame follows from it)."""
    return {"slot_names": list(p.slot_names), "slot_phrases": list(p.slot_phrases), "named": list(p.named),
            "role_target": p.role_target.tolist(), "distractor_mask": p.distractor_mask.tolist(),
            "surface_z": float(p.surface_z), "addr_in": p.addr_in.clone()}


def differences(a: dict, b: dict) -> list[str]:
    """The fields of two `episode_state`s that differ (addr_in only where nothing else does)."""
    diff = [f for f in _FIELDS if a[f] != b[f]]
    if not diff and not torch.equal(a["addr_in"], b["addr_in"]):
        diff.append("addr_in")
    return diff


def setting(inputs: dict) -> str:
    """The label of a perception setting, as the attribution table names it ('pose_source=camera, slot_source=
    visible'; fields in config.PRIVILEGED_INPUTS order); 'privileged' for the defaults."""
    return ", ".join(f"{k}={v}" for k, v in nonprivileged(inputs).items()) or "privileged"  # PRIVILEGED_INPUTS order


def check(preset: str, switch: dict, suite: str = "libero_object", tasks=range(10), evals: bool = True,
          base: dict | None = None, progress=print) -> pd.DataFrame:
    """Compare the episode state of `base` (default: the privileged inputs; `{'pose_source': 'camera'}` for the
    camera-frame pose) with that of `base` + `switch` on every demo and attribution episode (rows above). The
    rows' `setting` names base + switch, `against` names base."""
    from .data import list_demos, read_demo
    from .dataset import demo_observations, demos_dir, render_depths, settle_frames
    from .perception import EpisodePerception
    from .sim.env import resolve_task
    from .vq import load_vq

    base = dict(base or {})
    if not nonprivileged(switch) or set(switch) - set(PRIVILEGED_INPUTS) or set(switch) & set(base):
        raise ValueError(f"same_inputs.check: give non-privileged values of {sorted(PRIVILEGED_INPUTS)} outside the "
                         f"base {base}, got {switch}")
    if "pose_source" in switch:
        raise ValueError("same_inputs.check: pose_source=camera changes every frame's pose, not only the episode "
                         "state fixed at reset; it is trained, not checked (scripts/nonpriv.sh); give it as the base")
    ref_cfg = get_config(preset, **base)
    cfg = get_config(preset, **base, **switch)
    depth = ref_cfg.pose_source == "camera"  # the first frame's back-projection needs the rendered depth
    vq = load_vq(ref_cfg)
    ref, alt = EpisodePerception(ref_cfg, vq), EpisodePerception(cfg, vq)
    label, against, rows = setting({**base, **switch}), setting(base), []

    def compare(obs, task: int, where: str, axis: str, level: int, episode) -> None:
        ref.reset(obs, suite, task)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            alt.reset(obs, suite, task)
        seg0, names = np.asarray(obs["seg"]), list(obs["seg_names"])
        unseen = [n for n in ref.slot_names[1:] if n and (n not in names or not (seg0 == names.index(n)).any())]
        rows.append(dict(setting=label, against=against, where=where, suite=suite, task=task, axis=axis, level=level,
                         episode=episode, differs=";".join(differences(episode_state(ref), episode_state(alt))),
                         unseen=";".join(unseen), warning=" | ".join(str(w.message) for w in caught)))

    t0 = time.time()
    depth_env = None
    try:
        for path, i in list_demos(demos_dir(demo_source(ref_cfg), suite)):  # lite4 reads lite's demos
            demo = read_demo(path, i)
            task, _ = resolve_task(suite, demo["task_name"] or Path(path).name.replace("_demo.hdf5", ""))
            if task not in tasks:
                continue
            lead = settle_frames(demo["actions"])
            if depth:  # the first kept frame's depth, replayed as the cache does (`dataset.render_depths`)
                if depth_env is None or depth_env.task_id != task:
                    from .sim.env import LiberoEnv

                    if depth_env is not None:
                        depth_env.close()
                    depth_env = LiberoEnv(suite, task, ref_cfg, wrist=False, depth=True, mesh_grid_mm=0.0)
                d, K = render_depths(depth_env, demo["states"][lead:lead + 1], demo["agentview_seg"][lead:lead + 1])
                demo["agentview_depth"] = np.repeat(d, len(demo["actions"]), 0)  # only frame `lead` is read
                demo["agentview_intrinsics"] = K
            compare(demo_observations(demo)[lead], task, "demo", "none", 0, f"{Path(path).stem}:{i}")
    finally:
        if depth_env is not None:
            depth_env.close()
    progress(f"[same-inputs] {label}: {len(rows)} demos in {time.time() - t0:.0f} s")
    if evals:
        from .evaluate import _make_env, episode_seed, run_episode

        class _FirstFrame:  # a policy that only looks at the episode's first observation
            def reset(self, obs, suite_, task_, seed=None):
                compare(obs, task_, "eval", self.axis, self.level, self.init)

            def episode_info(self):
                return {}

            def needs_frame(self, step):
                return True

        probe = _FirstFrame()
        for t in tasks:
            for axis, level, n in CELLS:
                env = _make_env(suite, t, ref_cfg, axis, level, 0)
                try:
                    for e in range(n):
                        probe.axis, probe.level, probe.init = axis, level, e
                        run_episode(env, probe, suite, t, e, episode_seed(0, suite, t, axis, level, e), 0)
                finally:
                    env.close()
            progress(f"[same-inputs] {label}: task {t} evaluated ({time.time() - t0:.0f} s)")
    return pd.DataFrame(rows, columns=COLUMNS)


def summary(df: pd.DataFrame) -> pd.DataFrame:
    """Per setting, base and group (training demos; in distribution; camera level k): episodes, how many differ,
    how many have an object unseen in their first frame."""
    d = df.fillna("")
    group = np.where(d["where"] == "demo", "training demos",
                     np.where(d["axis"] == "none", "in distribution", "camera " + d["level"].astype(str)))
    d = d.assign(group=group, differ=d["differs"].astype(str) != "", hidden=d["unseen"].astype(str) != "")
    return d.groupby(["setting", "against", "group"], sort=False).agg(
        episodes=("differ", "size"), differ=("differ", "sum"), unseen=("hidden", "sum")).reset_index()


def relabel(src: Path | str, dst: Path | str, switch: dict, check_csv: Path | str) -> Path:
    """Ship checkpoint `src` (trained with some perception setting, the base) as the checkpoint of base + `switch`
    where no training demo differs between the two (`check` with that base).

    The weights and the train log are copied unchanged (same sha256); meta.json gets the switch in its config and
    'relabeled' = {from, switch, check, demos, why}. Refuses (ValueError) where the check CSV lacks the setting's
    demo rows against that base or any of them differs: then the switch changes the training inputs and must be
    trained.
    """
    from .checkpoint import META, read_meta, resolve

    src, dst = resolve(src), Path(dst)
    meta = read_meta(src)
    cfg = meta.get("config")
    if not isinstance(cfg, dict):
        raise ValueError(f"relabel: {src} records no config in meta.json")
    base = nonprivileged(cfg)
    if set(switch) & set(base):
        raise ValueError(f"relabel: {src} was already trained with {setting(base)}; the switch {switch} must add "
                         "fields it does not set")
    label, against = setting({**base, **switch}), setting(base)
    df = pd.read_csv(check_csv, keep_default_na=False)
    demos = df[(df["setting"] == label) & (df["against"] == against) & (df["where"] == "demo")]
    if not len(demos):
        raise ValueError(f"relabel: {check_csv} has no training-demo rows of {label} against {against}; run "
                         "`oawam same-inputs` first")
    changed = demos[demos["differs"].astype(str) != ""]
    if len(changed):
        raise ValueError(f"relabel: {len(changed)} of {len(demos)} training demos read other inputs under {label} "
                         f"than under {against} (first: {changed['episode'].iloc[0]}): train the switch, do not "
                         "relabel")
    if dst.exists():
        raise FileExistsError(f"relabel: {dst} exists; remove it first")
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    cfg.update(switch)
    meta["relabeled"] = {"from": str(src), "switch": switch, "check": str(check_csv), "demos": int(len(demos)),
                         "why": f"every one of the {len(demos)} training demos reads the same inputs under {label} "
                                f"as under {against}, so its training is the training of {src.name}; the switch "
                                "acts at evaluation"}
    (tmp / META).write_text(json.dumps(meta, indent=1))
    tmp.rename(dst)
    return dst


def matches(rows: pd.DataFrame, ref: pd.DataFrame, inputs: pd.DataFrame) -> dict:
    """Of the episodes in `rows` (a switch's rollout rows) whose first frame `inputs` (the check) finds unchanged,
    how many give the `ref` rows' success ('same') and also their steps ('exact'), of 'of'; 'differ' lists the
    episodes whose success differs. (A re-run of the same checkpoint on another host can move an episode's end by
    a step or two through floating-point differences, so exact steps are reported apart from success.)"""
    key = ["task", "axis", "level", "init_state"]
    ev = inputs[inputs["where"] == "eval"].rename(columns={"episode": "init_state"})
    ev = ev.assign(init_state=ev["init_state"].astype(int), same_inputs=ev["differs"].fillna("").astype(str) == "")
    a = rows.merge(ref, on=key, suffixes=("", "_ref")).merge(ev[key + ["same_inputs"]], on=key)
    a = a[a["same_inputs"]]
    same = a["success"].astype(str).str.lower() == a["success_ref"].astype(str).str.lower()
    exact = same & (a["steps"] == a["steps_ref"])
    return {"same": int(same.sum()), "exact": int(exact.sum()), "of": int(len(a)),
            "differ": a.loc[~same, key].to_dict("records")}
