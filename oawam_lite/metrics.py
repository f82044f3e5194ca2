"""The maths of the swap-binding (A2) and diagnostics (App. I) runs, on arrays and on one query batch.

- :func:`swap_cosine`: A2's cosine between the end-effector residual trajectory (swapped minus unswapped) and
  the displacement from the target towards the swapped object;
- :func:`alpha_kl`, :func:`slot_type_mass`: permutation KL between role-query attentions, and alpha's mass
  over slot types (:data:`results.SLOT_TYPES`);
- :func:`probe_batch`: permutation KL, action L2 and insertion drift of one query batch under App. F's two
  L_compose augmentations applied at test time.

The rollouts that feed them are `evaluate.swap_binding` / `evaluate.diagnostics`. torch is imported inside
:func:`probe_batch` only.
"""

from __future__ import annotations

import numpy as np

from .config import OSC_POS_SCALE  # m per unit action (robosuite OSC_POSE)
from .results import SLOT_TYPES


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


# ---- one query batch under the L_compose augmentations (App. I) ---------------------------------------


def probe_batch(model, batch: dict, donor: dict | None, unnormalize, seed: int) -> dict:
    """Diagnostics of one query batch (B = 1) with fixed flow noise (so only the intervention differs):

    perm_kl: KL(alpha || alpha under a random permutation of the distractor slots, put back in order);
    action_l2: | sum_h 0.05 m x (a_h - a'_h)[:3] |, the end-effector displacement the two un-normalized chunks
    disagree on (m); insertion_drift: RMS over the chunk of the normalized action change when one distractor
    slot of `donor` (another episode's batch) is inserted into the first padding slot.
    NaN where a probe is impossible (fewer than two distractors; no padding slot or no donor)."""
    import torch

    from .losses import align_to_original, distractor_augment

    out = dict(perm_kl=float("nan"), action_l2=float("nan"), insertion_drift=float("nan"))
    g = torch.Generator().manual_seed(seed)
    H, A = model.cfg.chunk, model.cfg.action_dim
    noise = float(model.cfg.flow_noise) * torch.randn(1, H, A, generator=g)  # the checkpoint's sampler (0: A^0 = 0)
    with torch.no_grad():
        enc = model.encode(batch)
        a0 = model.action_head.sample(enc["cond"], None, noise=noise)[0]
        alpha0 = enc.get("alpha")
        dm = batch["distractor_mask"][0].bool() if "distractor_mask" in batch else None
        if dm is not None and int(dm.sum()) >= 2:
            no_pad = dict(batch, slot_valid=batch["slot_valid"].clone())
            aug, perm = distractor_augment(no_pad, generator=g)  # B = 1: permutation only (no donor sample)
            if not bool((perm == torch.arange(perm.shape[1])).all()):
                enc2 = model.encode(aug)
                a1 = model.action_head.sample(enc2["cond"], None, noise=noise)[0]
                if alpha0 is not None:
                    out["perm_kl"] = alpha_kl(alpha0[0].numpy(), align_to_original(enc2["alpha"], perm)[0].numpy())
                d = (np.asarray(unnormalize(a0.numpy())) - np.asarray(unnormalize(a1.numpy())))[:, :3]
                out["action_l2"] = float(np.linalg.norm(OSC_POS_SCALE * d.sum(0)))
        if donor is not None and dm is not None and (~batch["slot_valid"][0].bool()).any() \
                and bool(donor["distractor_mask"][0].any()):
            pair = {}
            for k, v in batch.items():
                if isinstance(v, torch.Tensor) and k in donor and donor[k].shape == v.shape:
                    pair[k] = torch.cat([v, donor[k]], 0)
            pair["distractor_mask"] = torch.stack([torch.zeros_like(dm), donor["distractor_mask"][0].bool()])
            aug, _ = distractor_augment(pair, generator=g)
            ins = {k: v[:1] for k, v in aug.items() if isinstance(v, torch.Tensor)}
            enc3 = model.encode(ins)
            a2 = model.action_head.sample(enc3["cond"], None, noise=noise)[0]
            out["insertion_drift"] = float(((a0 - a2) ** 2).sum(-1).mean().sqrt())
    return out



# ---- exercise checkers for notebook 07 (expected answers computed here) ------------------------------------------
def _register_exercises() -> None:
    from .exercises import exercise

    @exercise("07.swap_cosine", "The arm's mean residual under the swap is (0.03, 0.04, 0) m; the swapped object "
              "lies at (0.1, 0, 0) m from the target. What is the swap-binding cosine?", tol=1e-3)
    def _c() -> float:
        return swap_cosine(np.zeros((1, 3)), np.array([[0.03, 0.04, 0.0]]), np.zeros(3), np.array([0.1, 0, 0]))[0]

    @exercise("07.kl_uniform", "KL(p || q) for one role query with p = (1, 0) and q = (0.5, 0.5) (natural log)?",
              tol=1e-3)
    def _k() -> float:
        return alpha_kl(np.array([[1.0, 0.0]]), np.array([[0.5, 0.5]]))


_register_exercises()
