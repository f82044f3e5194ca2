"""Tiny fake batches that follow the batch contract of docs/interfaces.md (sequence built by oawam_lite.sequence)."""

from __future__ import annotations

import torch

from oawam_lite.config import Config
from oawam_lite.sequence import build_sequence, sequence_layout
from oawam_lite.trunk import rot6d_to_matrix
from oawam_lite.vocab import vocab_layout


def random_pose(shape: tuple, g: torch.Generator) -> torch.Tensor:
    """(..., 9): xyz in [-1, 1] and a 6-d rotation (first two columns of a random rotation)."""
    xyz = torch.rand(*shape, 3, generator=g) * 2 - 1
    R = rot6d_to_matrix(torch.randn(*shape, 6, generator=g))
    return torch.cat((xyz, R[..., :, 0], R[..., :, 1]), -1)


def make_batch(cfg: Config, B: int = 2, seed: int = 0, n_objects: list[int] | None = None) -> dict:
    """A batch of B samples; sample b has n_objects[b] valid object slots (default: varied, >= 3)."""
    g = torch.Generator().manual_seed(seed)
    vl = vocab_layout(cfg)
    T, S, K, H = cfg.history, cfg.n_slots, cfg.n_codes, cfg.chunk
    n_objects = n_objects or [max(3, cfg.n_max - b) for b in range(B)]
    valid = torch.zeros(B, S, dtype=torch.bool)
    valid[:, 0] = True
    for b, n in enumerate(n_objects):
        valid[b, 1:1 + n] = True
    text = vl.text_start + torch.randint(0, vl.n_text, (B, cfg.text_max_len), generator=g)
    text[:, cfg.text_max_len - 3:] = vl.pad
    seq = build_sequence(cfg, text, torch.rand(B, cfg.state_dim, generator=g) * 2 - 1,
                         torch.randint(0, vl.n_codes, (B, T, K), generator=g),
                         torch.rand(B, T - 1, cfg.action_dim, generator=g) * 2 - 1,
                         slot_valid=valid if cfg.use_slots else None)
    vf = valid.float()
    role = torch.where(valid, torch.ones(B, S, dtype=torch.long), torch.full((B, S), 2))
    role[:, 0] = 0
    obj = valid.clone()
    obj[:, 0] = False
    distract = obj.clone()
    distract[:, 1:3] = False  # slots 1, 2 are target and reference
    action_mask = torch.ones(B, H, dtype=torch.bool)
    action_mask[0, H - 3:] = False
    batch = dict(seq)
    batch.update(
        slot_raw=torch.randn(B, T, S, cfg.raw_dim, generator=g) * vf[:, None, :, None],
        slot_addr_in=torch.randn(B, S, cfg.addr_in_dim, generator=g) * vf[..., None],
        slot_valid=valid, slot_role=role, slot_pose=random_pose((B, T, S), g),
        frame_index=torch.arange(T)[None].expand(B, T) * 5 + torch.arange(B)[:, None],
        world_cnt=torch.randn(B, T, S, cfg.cnt_dim, generator=g), world_pose=random_pose((B, T, S), g),
        world_mask=obj[:, None].expand(B, T, S).clone(),
        vq_target=torch.randint(0, vl.n_codes, (B, T, K), generator=g),  # codebook indices
        vq_mask=torch.ones(B, T, dtype=torch.bool),
        actions=torch.randn(B, H, cfg.action_dim, generator=g).clamp(-1, 1), action_mask=action_mask,
        role_target=torch.tensor([[1, 2]] * B), distractor_mask=distract,
    )
    return batch


def permute_slots(cfg: Config, batch: dict, perm: torch.Tensor) -> dict:
    """Apply one slot permutation perm (S,) (new slot s = old slot perm[s]) to every sample, consistently
    to the slot tensors, the attention mask rows/columns and the role labels."""
    lay = sequence_layout(cfg)
    out = dict(batch)
    for k in ("slot_addr_in", "slot_valid", "slot_role", "distractor_mask", "slot_addr"):
        if k in batch:
            out[k] = batch[k][:, perm]
    for k in ("slot_raw", "slot_pose", "world_cnt", "world_pose", "world_mask"):
        out[k] = batch[k][:, :, perm]
    idx = torch.arange(lay.length)
    idx[lay.slot_pos.flatten()] = lay.slot_pos[:, perm].flatten()
    out["attn_mask"] = batch["attn_mask"][:, idx][:, :, idx]
    inv = torch.argsort(perm)
    out["role_target"] = inv[batch["role_target"]]
    return out
