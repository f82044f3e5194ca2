"""Closed-loop evaluation (paper §4 "Setup", App. H "Evaluation protocol", App. I "Diagnostic metrics").

Three kinds of runs, each writing one row per episode to a CSV under `data/results/`:

- :func:`evaluate`: rollouts of a checkpoint's policy on a LIBERO suite from LIBERO's fixed init states
  (episode e starts from init state e mod 50), with the suite's standard step limit
  (`config.SUITE_MAX_STEPS`), unperturbed (`axis='none'`) or on one of the seven perturbation axes at graded
  levels (`sim.perturb`). Success is the environment's own BDDL check. Columns: :data:`ROLLOUT_COLUMNS`.
- :func:`swap_binding` (A2, Tab. "causal slot intervention"): each episode is rolled out twice from the
  same init state with the same seed, once as is and once with the target slot's address swapped with
  another in-scene slot's (`slot_addr` in the batch, docs/interfaces.md); everything else is fixed. The
  metric is the cosine between the end-effector residual trajectory (swapped minus unswapped) and the
  displacement from the target towards the swapped object (:func:`swap_cosine`).
- :func:`diagnostics` (App. I table): target attention mass (role query r_1's alpha on the target slot),
  permutation KL and action L2 under a distractor permutation, insertion drift under a distractor insertion
  (App. F's two L_compose augmentations, applied at test time), and alpha's mass over slot types.

Every rollout row also says whether the target's mask was empty in some frame (`target_lost`): a failed
episode with a lost target is charged to perception, the others to the policy (the perception / policy
failure split of the diagnostics table).

Determinism: each episode seeds numpy, torch and the policy's noise generator from (seed, task, axis,
level, episode) alone (:func:`episode_seed`), so the same checkpoint and seed give the same rows whichever
worker runs the episode. Episodes are spread over worker processes, one render env per process (robosuite
cannot switch GL contexts, design.md §4); only the parent writes the CSV.

Heavy imports (torch, the simulator, the model) are inside functions so the table code can read the column
lists without them.
"""

from __future__ import annotations

import csv
import hashlib
import io
import os
import time
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

# ---- CSV schemas (tables.py reads these files) ---------------------------------------------------------------
ROLLOUT_COLUMNS = ("checkpoint", "variant", "suite", "task", "axis", "level", "seed", "episode", "success", "steps")
# extra per-episode facts: which init state, whether the target's mask was lost (perception failure), the
# mean attention mass of role query r_1 on the target slot, the preset, and wall-clock seconds
ROLLOUT_EXTRA = ("preset", "init_state", "target_lost", "target_attn", "wall_s")
SWAP_COLUMNS = ("checkpoint", "variant", "preset", "suite", "task", "seed", "episode", "init_state", "target_slot",
                "swap_slot", "target_name", "swap_name", "intervention", "horizon", "cosine", "residual_norm",
                "disp_norm")
SLOT_TYPES = ("robot", "target", "reference", "distractor", "padding")
DIAG_COLUMNS = ("checkpoint", "variant", "preset", "suite", "task", "axis", "level", "seed", "episode", "queries",
                "target_attn", "perm_kl", "action_l2", "insertion_drift")
TRAJ_COLUMNS = ("checkpoint", "variant", "suite", "task", "seed", "episode", "condition", "t", "x", "y", "z")


def attn_columns(n_roles: int) -> tuple[str, ...]:
    """Diagnostics columns of alpha's mass per role query r and slot type, e.g. `attn_r0_target`."""
    return tuple(f"attn_r{r}_{s}" for r in range(n_roles) for s in SLOT_TYPES)


# ---- the CSV writer ------------------------------------------------------------------------------------------
def append_rows(path: Path | str, rows: Sequence[dict], columns: Sequence[str]) -> Path:
    """Append `rows` to the CSV at `path`, atomically: the old content plus the new rows are written to a
    temporary file beside it, which is then renamed over it (`os.replace`), so a crash never loses earlier
    rows or leaves half a row. An existing file with another header raises ValueError naming the file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = list(columns)
    old = ""
    if path.exists() and path.stat().st_size > 0:
        old = path.read_text()
        header = next(csv.reader(io.StringIO(old)), [])
        if header != columns:
            raise ValueError(f"result file '{path}' has columns {header}, not the expected {columns}: "
                             f"write to another --out file or move the old one away")
        if not old.endswith("\n"):
            old += "\n"
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="raise", lineterminator="\n")
    if not old:
        w.writeheader()
    for r in rows:
        missing = [c for c in columns if c not in r]
        if missing:
            raise ValueError(f"row for '{path}' lacks the column(s) {missing}: {r}")
        w.writerow({c: r[c] for c in columns})
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", newline="") as f:
            f.write(old + buf.getvalue())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


# ---- seeds ---------------------------------------------------------------------------------------------------
def episode_seed(seed: int, suite: str, task: int, axis: str, level: int, episode: int, salt: str = "") -> int:
    """A 31-bit seed from the episode's identity alone (independent of worker and order)."""
    key = f"{seed}|{suite}|{task}|{axis}|{level}|{episode}|{salt}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:4], "little") & 0x7FFFFFFF


def seed_everything(s: int) -> None:
    import random

    import torch

    random.seed(s)
    np.random.seed(s)
    torch.manual_seed(s)


# ---- swap-binding math (A2) ----------------------------------------------------------------------------------
def swap_cosine(ee_orig: np.ndarray, ee_swap: np.ndarray, p_target: np.ndarray, p_swap: np.ndarray,
                eps: float = 1e-6) -> tuple[float, float, float]:
    """Cosine between the end-effector residual trajectory and the displacement towards the swapped object.

    ee_orig, ee_swap: (T, 3) end-effector positions of the unswapped and the swapped rollout (same init state,
    same seed; the shorter one sets T). The residual trajectory is r_t = ee_swap_t - ee_orig_t; its summary is
    the mean residual r = mean_t r_t. The displacement is d = p_swap - p_target (from the language-bound
    target towards the object whose address it received). Returns (cos(r, d), |r|, |d|). A rollout that does
    not move at all under the swap (|r| < eps) has no deflection towards anything: its cosine is 0.
    Worked example: the swapped arm ends 10 cm further along +x, the swap object lies 20 cm along +x of the
    target -> cosine 1; along -x -> -1; a deflection along y only -> 0.
    """
    a, b = np.asarray(ee_orig, dtype=np.float64), np.asarray(ee_swap, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or b.ndim != 2 or b.shape[1] != 3:
        raise ValueError(f"ee trajectories must be (T, 3), got {a.shape} and {b.shape}")
    n = min(len(a), len(b))
    if n == 0:
        raise ValueError("ee trajectories are empty")
    r = (b[:n] - a[:n]).mean(axis=0)
    d = np.asarray(p_swap, dtype=np.float64)[:3] - np.asarray(p_target, dtype=np.float64)[:3]
    rn, dn = float(np.linalg.norm(r)), float(np.linalg.norm(d))
    if dn < eps:
        raise ValueError("the swapped object sits on the target (|d| ~ 0): the swap direction is undefined")
    if rn < eps:
        return 0.0, rn, dn
    return float(r @ d / (rn * dn)), rn, dn


# ---- diagnostics math (App. I) -------------------------------------------------------------------------------
def alpha_kl(p: np.ndarray, q: np.ndarray, eps: float = 1e-8) -> float:
    """KL(p || q) averaged over role queries; p, q: (R, S) rows that sum to 1 over slots."""
    p = np.clip(np.asarray(p, dtype=np.float64), eps, None)
    q = np.clip(np.asarray(q, dtype=np.float64), eps, None)
    p, q = p / p.sum(-1, keepdims=True), q / q.sum(-1, keepdims=True)
    return float((p * (np.log(p) - np.log(q))).sum(-1).mean())


def slot_type_mass(alpha: np.ndarray, valid: np.ndarray, target: int, reference: int) -> np.ndarray:
    """alpha (R, S) -> (R, len(SLOT_TYPES)) mass on robot, target, reference, distractor, padding slots."""
    alpha = np.asarray(alpha, dtype=np.float64)
    S = alpha.shape[-1]
    kind = np.full(S, SLOT_TYPES.index("padding"))
    kind[np.asarray(valid, dtype=bool)] = SLOT_TYPES.index("distractor")
    kind[0] = SLOT_TYPES.index("robot")
    if reference >= 1:
        kind[reference] = SLOT_TYPES.index("reference")
    if target >= 1:
        kind[target] = SLOT_TYPES.index("target")
    out = np.zeros((alpha.shape[0], len(SLOT_TYPES)))
    for k in range(len(SLOT_TYPES)):
        out[:, k] = alpha[:, kind == k].sum(-1)
    return out
