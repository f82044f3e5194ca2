"""The object-addressable trunk: a Chameleon-style decoder with OA attention (paper §3.3, Eq. 3; App. C).

A self-written decoder (RMSNorm, SwiGLU, RoPE theta 1e4, per-head q/k LayerNorm) whose parameter
names match `transformers`' `ChameleonModel` (`embed_tokens`, `layers.i.self_attn.{q,k,v,o}_proj`,
`...q_norm`, `...k_norm`, `layers.i.mlp.{gate,up,down}_proj`, `layers.i.{input,post_attention}_layernorm`,
`norm`), so a real Chameleon state dict loads (:func:`chameleon_state_dict`). On top of it, at slot rows:

- OA key mask (Eq. 3): the key path reads the residual row with every coordinate >= `width` zeroed
  *before* the attention RMSNorm (masking after the norm would leak content through the RMS scale);
  queries and values read the full row. `width` is cfg.addr_dim, or larger during the Stage-0 anneal.
- Address slice at the input: the slot rows of the input embedding always get their first addr_dim
  coordinates overwritten by the cached, detached address, in every slot variant, so that with the key
  mask on the first layer's slot keys read the address alone. Paper App. I on V3: "the address subvector
  is allowed to drift through the residual stream after layer 0", the OA constraint "is enforced only at
  the first layer". This write is part of the slot input (identical in V0-V3), not a switch.
- Address reset (App. C "Address-stream reset hook", cfg.reset_hook): the output of every block gets
  the same overwrite, so deeper layers' keys read the address too; off in V2 and V3.
- Optional SE(3) relative-geometry bias (App. C): a small MLP per layer maps the 6-d relative transform
  of two slots of the same frame (translation + axis-angle) to one logit bias per head.
Switches: cfg.key_mask, cfg.reset_hook, cfg.se3_bias (V0-V3 of A1 via `config.variant`).
Attention runs through `F.scaled_dot_product_attention` with a float additive mask.
Letters: B batch, L sequence, D hidden, nh heads, hd head width, T frames, S slots.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import Config


class RMSNorm(nn.Module):
    """Chameleon/Llama RMSNorm (statistics in float32)."""

    def __init__(self, dim: int, eps: float = 1e-5):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.variance_epsilon = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.float()
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.variance_epsilon)
        return self.weight * h.to(x.dtype)


class HeadLayerNorm(nn.Module):
    """Chameleon's per-head q/k LayerNorm: statistics over head_dim, one gamma/beta per (head, dim)."""

    def __init__(self, n_heads: int, head_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(n_heads, head_dim))
        self.bias = nn.Parameter(torch.zeros(n_heads, head_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x (B, L, nh, hd)
        return F.layer_norm(x, x.shape[-1:], None, None, eps=1e-5) * self.weight + self.bias


def rope(position_ids: torch.Tensor, inv_freq: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin (B, 1, L, hd) for positions (B, L), as `transformers`' default RoPE."""
    freqs = position_ids[..., None].float() * inv_freq.float()  # (B, L, hd/2)
    emb = torch.cat((freqs, freqs), dim=-1)
    return emb.cos().to(dtype)[:, None], emb.sin().to(dtype)[:, None]


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((-x2, x1), dim=-1)


class Attention(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        D, self.nh, self.hd = cfg.hidden, cfg.n_heads, cfg.head_dim
        self.q_proj = nn.Linear(D, D, bias=False)
        self.k_proj = nn.Linear(D, D, bias=False)
        self.v_proj = nn.Linear(D, D, bias=False)
        self.o_proj = nn.Linear(D, D, bias=False)
        self.q_norm = HeadLayerNorm(self.nh, self.hd)
        self.k_norm = HeadLayerNorm(self.nh, self.hd)

    def forward(self, h, hk, cos, sin, mask):
        """h: normed row (B, L, D) for Q and V; hk: normed key input (B, L, D); mask (B, 1|nh, L, L) float."""
        B, L, _ = h.shape
        q = self.q_norm(self.q_proj(h).view(B, L, self.nh, self.hd)).transpose(1, 2)  # (B, nh, L, hd)
        k = self.k_norm(self.k_proj(hk).view(B, L, self.nh, self.hd)).transpose(1, 2)
        v = self.v_proj(h).view(B, L, self.nh, self.hd).transpose(1, 2)
        q, k = q * cos + rotate_half(q) * sin, k * cos + rotate_half(k) * sin
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, nh, L, hd)
        return self.o_proj(y.transpose(1, 2).reshape(B, L, -1)), k


class MLP(nn.Module):
    """SwiGLU: down(silu(gate(x)) * up(x))."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.gate_proj = nn.Linear(cfg.hidden, cfg.ffn, bias=False)
        self.up_proj = nn.Linear(cfg.hidden, cfg.ffn, bias=False)
        self.down_proj = nn.Linear(cfg.ffn, cfg.hidden, bias=False)

    def forward(self, x):
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class Block(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.self_attn = Attention(cfg)
        self.mlp = MLP(cfg)
        self.input_layernorm = RMSNorm(cfg.hidden, cfg.rms_eps)
        self.post_attention_layernorm = RMSNorm(cfg.hidden, cfg.rms_eps)

    def forward(self, x, key_keep, cos, sin, mask):
        """key_keep (B, L, D) 0/1 or None: 0 = coordinate zeroed on the key path (Eq. 3)."""
        h = self.input_layernorm(x)
        hk = h if key_keep is None else self.input_layernorm(x * key_keep)  # mask BEFORE the norm
        a, k = self.self_attn(h, hk, cos, sin, mask)
        x = x + a
        return x + self.mlp(self.post_attention_layernorm(x)), k


# ---- optional SE(3) relative-geometry bias (App. C) ---------------------------------------------
def rot6d_to_matrix(r6: torch.Tensor) -> torch.Tensor:
    """6-d rotation (two columns, Zhou et al.) -> (..., 3, 3) by Gram-Schmidt."""
    a, b = r6[..., :3], r6[..., 3:6]
    x = F.normalize(a, dim=-1)
    y = F.normalize(b - (x * b).sum(-1, keepdim=True) * x, dim=-1)
    return torch.stack((x, y, torch.cross(x, y, dim=-1)), dim=-1)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> axis * angle (..., 3); exact away from angle pi, small-angle safe."""
    w = torch.stack((R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]), -1)
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1 + 1e-6, 1 - 1e-6)
    ang = torch.acos(cos)[..., None]
    return w * (ang / (2 * torch.sin(ang)))  # sin(ang) >= ~1.4e-3 after the clamp


def relative_se3(pose: torch.Tensor) -> torch.Tensor:
    """pose (B, T, S, 9) [xyz | 6-d rot] -> G (B, T, S, S, 6): slot j in slot i's frame, [t | axis-angle]."""
    R = rot6d_to_matrix(pose[..., 3:9])  # (B, T, S, 3, 3)
    Ri, Rj = R[..., :, None, :, :], R[..., None, :, :, :]  # (B, T, S, 1, 3, 3), (B, T, 1, S, 3, 3)
    dt = pose[..., None, :, :3] - pose[..., :, None, :3]  # (B, T, S, S, 3): t_j - t_i
    t_rel = (Ri.transpose(-1, -2) @ dt[..., None])[..., 0]
    return torch.cat((t_rel, matrix_to_axis_angle(Ri.transpose(-1, -2) @ Rj)), -1)


class GeoBias(nn.Module):
    """phi_h: 6 -> 48 -> n_heads (about 2K parameters per layer at the paper's 32 heads)."""

    def __init__(self, n_heads: int, hidden: int = 48):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(6, hidden), nn.GELU(), nn.Linear(hidden, n_heads))

    def forward(self, G: torch.Tensor, flat_idx: torch.Tensor, L: int) -> torch.Tensor:
        """G (B, T, S, S, 6), flat_idx (B, T*S*S) = row*L + col -> dense bias (B, nh, L, L)."""
        B = G.shape[0]
        b = self.net(G).reshape(B, -1, self.net[-1].out_features).transpose(1, 2)  # (B, nh, T*S*S)
        z = b.new_zeros(B, b.shape[1], L * L)
        return z.scatter(2, flat_idx[:, None].expand(-1, b.shape[1], -1), b).view(B, -1, L, L)


# ---- the trunk ---------------------------------------------------------------------------------
class Trunk(nn.Module):
    """Chameleon-style decoder with OA key mask, address reset and the optional SE(3) bias."""

    def __init__(self, cfg: Config, vocab_size: int):
        super().__init__()
        self.cfg = cfg
        self.embed_tokens = nn.Embedding(vocab_size, cfg.hidden)
        self.layers = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.norm = RMSNorm(cfg.hidden, cfg.rms_eps)
        self.geo_bias = nn.ModuleList(GeoBias(cfg.n_heads) for _ in range(cfg.n_layers)) if cfg.se3_bias else None
        inv = 1.0 / (cfg.rope_theta ** (torch.arange(0, cfg.head_dim, 2, dtype=torch.float) / cfg.head_dim))
        self.register_buffer("inv_freq", inv, persistent=False)

    def forward(self, inputs_embeds: torch.Tensor, position_ids: torch.Tensor, attn_mask: torch.Tensor,
                slot_mask: torch.Tensor | None = None, addr_rows: torch.Tensor | None = None,
                geometry: torch.Tensor | None = None, mask_width: int | None = None,
                return_internals: bool = False):
        """inputs_embeds (B, L, D); position_ids (B, L); attn_mask (B, L, L) bool (True = may attend);
        slot_mask (B, L) bool slot rows; addr_rows (B, L, addr_dim) cached addresses at slot rows (any
        value elsewhere; detached here); geometry (B, T, S, S, 6) relative SE(3) of slot pairs per frame.
        Returns hidden (B, L, D) after the final norm; with return_internals also a dict of per-layer
        `keys` (B, nh, L, hd) and residual `states` (B, L, D) after each block (and its reset).
        Whenever slot rows are given, their input address slice is set to addr_rows (every variant);
        cfg.reset_hook adds the same write after every block."""
        cfg, x = self.cfg, inputs_embeds
        B, L, D = x.shape
        a = cfg.addr_dim
        if attn_mask.shape != (B, L, L) or attn_mask.dtype != torch.bool:
            raise ValueError(f"trunk: 'attn_mask' must be bool (B, L, L) = {(B, L, L)}, got "
                             f"{attn_mask.dtype} {tuple(attn_mask.shape)}")
        # the fill is the most negative value of the dtype attention computes in: under bf16 autocast (GPU, or CPU with
        # cfg.cpu_bf16) float32's min rounds to -inf there, and a fully masked row (padding) then comes out as zeros
        # instead of the uniform average over its keys that the fp32 path gives
        dev = x.device.type
        fill_dtype = torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else x.dtype
        mask = torch.zeros(B, 1, L, L, dtype=x.dtype, device=x.device).masked_fill_(~attn_mask[:, None],
                                                                                     torch.finfo(fill_dtype).min)
        cos, sin = rope(position_ids, self.inv_freq, x.dtype)
        key_keep = reset = None
        if slot_mask is not None and slot_mask.any():
            coord = torch.arange(D, device=x.device)
            if cfg.key_mask:
                w = a if mask_width is None else int(mask_width)
                if not a <= w <= D:
                    raise ValueError(f"trunk: mask_width must be in [{a}, {D}], got {mask_width}")
                if w < D:  # (B, L, D): keep everything except coordinates >= w of slot rows
                    key_keep = (~(slot_mask[..., None] & (coord >= w))).to(x.dtype)
            if addr_rows is None:
                raise ValueError("trunk: slot rows need 'addr_rows' (the cached addresses): the input's address "
                                 "slice is the address in every variant")
            addr_slice = slot_mask[..., None] & (coord < a)  # (B, L, D)
            addr_full = F.pad(addr_rows.detach().to(x.dtype), (0, D - a))  # gradient stop on addresses
            x = torch.where(addr_slice, addr_full, x)  # the input's address slice: always the frozen address
            if cfg.reset_hook:
                reset = addr_slice  # ... and the per-layer write-back after every block (off in V2, V3)
        flat_idx = None
        if self.geo_bias is not None and geometry is not None and slot_mask is not None:
            T, S = geometry.shape[1], geometry.shape[2]
            pos = slot_mask.nonzero()[:, 1].view(B, T, S)  # (B, T, S) slot rows in (frame, slot) order
            flat_idx = (pos[..., :, None] * L + pos[..., None, :]).reshape(B, -1)  # (B, T*S*S)
        keys, states = [], []
        for i, layer in enumerate(self.layers):
            m = mask if flat_idx is None else mask + self.geo_bias[i](geometry.to(x.dtype), flat_idx, L)
            x, k = layer(x, key_keep, cos, sin, m)
            if reset is not None:
                x = torch.where(reset, addr_full, x)  # the reset hook, after every block
            if return_internals:
                keys.append(k)
                states.append(x)
        x = self.norm(x)
        return (x, {"keys": keys, "states": states}) if return_internals else x


def chameleon_state_dict(sd: dict[str, torch.Tensor]) -> tuple[dict, dict]:
    """Split a `ChameleonForConditionalGeneration` (or `ChameleonModel`) state dict into the trunk's
    and the lm_head's parts; the VQ-GAN (`vqmodel.*`) and rotary buffers are dropped."""
    trunk, head = {}, {}
    for k, v in sd.items():
        k2 = k[len("model."):] if k.startswith("model.") else k
        if k2.startswith("vqmodel.") or "rotary_emb" in k2:
            continue
        (head if k2.startswith("lm_head.") else trunk)[k2.removeprefix("lm_head.")] = v
    return trunk, head
