"""OA-WAM = slot encoder + object-addressable trunk + world / action / VQ heads (paper §3.2-3.5, App. C-D).

Data flow of one forward (Alg. 1-2 of App. A):

    slot_addr_in (B, S, 512) --f_addr--> addr (B, S, 32)        (cached per episode: batch 'slot_addr')
    slot_raw (B, T, S, 540) --f_cnt--> cnt (B, T, S, 256)
    s = [addr | cnt | time(frame_index) | role]  (B, T, S, 320) --f_phi--> e (B, T, S, D)   (Eq. 2)
    E = masked_scatter(embed_tokens(input_ids), e)   at the <slot> rows, in (frame, slot) order
    H = Trunk(E, position_ids, attn_mask; OA key mask + address reset at slot rows)        (Eq. 3)
    world head on H[slot rows] (Eq. 4); action head on H[ACT_Q] (+ role readout) (Eq. 5);
    aux VQ head = lm_head on H[VQ rows] (next frame's codes)

The holistic baseline is the same class with cfg.use_slots=False: no slot stream, no world head, no
role attention; text, VQ, state and past actions only. The model never imports the simulator or
the training loop. Submodule names `slots`, `trunk`, `lm_head`, `world_head`, `action_head`,
`role_attn` are what the training loop selects trainable groups by.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from . import losses as L
from .config import Config
from .distributed import rank_share
from .heads import (
    FlowActionHead,
    RoleAttention,
    WorldHead,
    interpolate,
    mean_pool,
    mlp2,
    sinusoidal,
    vq_logits,
    vq_token_weights,
)
from .sequence import scatter_slots
from .trunk import Trunk, chameleon_state_dict, relative_se3
from .vocab import TokenType, vocab_layout


class SlotEncoder(nn.Module):
    """f_addr, f_cnt, the time and role encodings and the slot adapter f_phi (Eq. 2, App. C)."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.f_addr = nn.Sequential(nn.Linear(cfg.addr_in_dim, cfg.addr_hidden), nn.GELU(),
                                    nn.Linear(cfg.addr_hidden, cfg.addr_dim))
        self.f_cnt = nn.Sequential(nn.Linear(cfg.raw_dim, cfg.cnt_hidden), nn.GELU(), nn.Linear(cfg.cnt_hidden, cfg.cnt_dim))
        self.role = nn.Embedding(3, cfg.role_dim)  # robot, object, padding
        self.adapter = mlp2(cfg.slot_dim, cfg.hidden, cfg.hidden)  # f_phi: LN -> Linear -> GELU -> Linear

    def forward(self, raw: torch.Tensor, addr: torch.Tensor, frame_index: torch.Tensor, role: torch.Tensor) -> torch.Tensor:
        """raw (B, T, S, raw_dim), addr (B, S, addr_dim), frame_index (B, T), role (B, S) -> e (B, T, S, D)."""
        B, T, S, _ = raw.shape
        cnt = self.f_cnt(raw)  # (B, T, S, cnt_dim)
        if self.cfg.frame_time == "window":  # T-1 minus the frame's steps before the newest one (newest: T-1)
            frame_index = frame_index - frame_index[:, -1:] + (T - 1)
        time = sinusoidal(frame_index, self.cfg.time_dim).to(raw.dtype)[:, :, None].expand(B, T, S, -1)
        s = torch.cat((addr[:, None].expand(B, T, S, -1), cnt, time, self.role(role)[:, None].expand(B, T, S, -1)), -1)
        return self.adapter(s)  # (B, T, S, D)


def _need(batch: dict, keys: tuple[str, ...]) -> None:
    missing = [k for k in keys if k not in batch]
    if missing:
        raise KeyError(f"OAWAM: batch lacks key(s) {missing} (see the batch contract in docs/interfaces.md)")


class OAWAM(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.vocab = vocab_layout(cfg)
        V = self.vocab.size
        self.slots = SlotEncoder(cfg) if cfg.use_slots else None
        self.trunk = Trunk(cfg, V)
        self.lm_head = nn.Linear(cfg.hidden, V, bias=False)
        self.world_head = WorldHead(cfg) if cfg.use_slots else None
        self.action_head = FlowActionHead(cfg)
        self.role_attn = RoleAttention(cfg) if cfg.use_slots and cfg.role_attention else None
        # The learnable action query [ACT_Q] (paper §3.2): added to the token's frozen embedding row, which no
        # Stage-0 loss reaches; trained in Stage II with the heads. Zero at init = the plain embedding row.
        self.act_query = nn.Parameter(torch.zeros(cfg.hidden))
        self.register_buffer("vq_weights", vq_token_weights(V, self.vocab.vq_range, cfg.vq_token_weight), persistent=False)

    # ---- pieces -------------------------------------------------------------------------------
    def compute_addresses(self, batch: dict) -> torch.Tensor:
        """addr (B, S, addr_dim): batch['slot_addr'] if given (swap binding, cached), else f_addr(slot_addr_in)."""
        if "slot_addr" in batch:
            return batch["slot_addr"]
        _need(batch, ("slot_addr_in",))
        return self.slots.f_addr(batch["slot_addr_in"])

    def load_chameleon(self, state_dict: dict[str, torch.Tensor]) -> list[str]:
        """Load a `transformers` Chameleon state dict into trunk + lm_head; returns the trunk keys left
        at their init (only the kit's own `geo_bias.*`); anything else missing or unexpected raises."""
        trunk_sd, head_sd = chameleon_state_dict(state_dict)
        res = self.trunk.load_state_dict(trunk_sd, strict=False)
        missing = [k for k in res.missing_keys if not k.startswith("geo_bias.")]
        if missing or res.unexpected_keys:
            raise ValueError(f"load_chameleon: missing {missing[:5]}, unexpected {res.unexpected_keys[:5]}")
        if head_sd:
            self.lm_head.load_state_dict(head_sd)
        return res.missing_keys

    def encode(self, batch: dict, mask_width: int | None = None) -> dict[str, torch.Tensor]:
        """Run embeddings, slots and the trunk; read the heads' inputs. No losses."""
        cfg = self.cfg
        _need(batch, ("input_ids", "token_type", "position_ids", "attn_mask"))
        ids, tt = batch["input_ids"], batch["token_type"]
        B, Lq = ids.shape
        x = self.trunk.embed_tokens(ids)  # (B, L, D)
        x = x + (ids == self.vocab.act_q)[..., None].to(x.dtype) * self.act_query.to(x.dtype)
        slot_mask = tt == TokenType.SLOT  # (B, L)
        out: dict[str, torch.Tensor] = {}
        addr_rows = geometry = None
        if cfg.use_slots:
            _need(batch, ("slot_raw", "slot_valid", "slot_role", "frame_index"))
            T, S = batch["slot_raw"].shape[1:3]
            if int(slot_mask.sum()) != B * T * S:
                raise ValueError(f"OAWAM: {int(slot_mask.sum())} slot rows in 'token_type', expected B*T*S = {B * T * S}")
            addr = self.compute_addresses(batch)  # (B, S, a)
            e = self.slots(batch["slot_raw"], addr, batch["frame_index"], batch["slot_role"])  # (B, T, S, D)
            x = scatter_slots(x, ids, e, self.vocab.slot)
            a_ts = addr[:, None].expand(B, T, S, -1).reshape(B * T * S, -1)
            addr_rows = addr.new_zeros(B, Lq, cfg.addr_dim).masked_scatter(slot_mask[..., None], a_ts)
            if cfg.se3_bias:
                _need(batch, ("slot_pose",))
                with torch.autocast(x.device.type, enabled=False):  # rotations in fp32 even under bf16 autocast
                    geometry = relative_se3(batch["slot_pose"].float())  # (B, T, S, S, 6)
            out["addr"] = addr
        elif slot_mask.any():
            raise ValueError("OAWAM: cfg.use_slots is False (holistic) but 'token_type' has SLOT rows")
        h = self.trunk(x, batch["position_ids"], batch["attn_mask"], slot_mask if cfg.use_slots else None,
                       addr_rows, geometry, mask_width)  # (B, L, D)
        out["hidden"] = h
        act_rows = ids == self.vocab.act_q
        if not bool((act_rows.sum(1) == 1).all()):
            raise ValueError("OAWAM: every sample needs exactly one ACT_Q token in 'input_ids'")
        h_act = h[act_rows]  # (B, D)
        out["act_q"] = h_act
        cond_in = h_act
        if cfg.use_slots:
            h_slots = h[slot_mask].view(B, T, S, -1)  # (B, T, S, D)
            out["h_slots"] = h_slots
            out["world_cnt"], out["world_pose"] = self.world_head(h_slots)
            last, valid = h_slots[:, -1], batch["slot_valid"].bool()  # the last frame's slots (B, S, D)
            if self.role_attn is not None:
                out["alpha"], readout = self.role_attn(last, valid)  # (B, R, S), (B, D)
                if cfg.head_pool == "role":
                    cond_in = cond_in + readout
            if cfg.head_pool == "mean":
                cond_in = cond_in + mean_pool(last, valid)
        out["cond"] = self.action_head.condition(cond_in)  # (B, act_cond_dim)
        return out

    # ---- training forward ---------------------------------------------------------------------
    def forward(self, batch: dict, step: int = 0, total_steps: int = 1, mask_width: int | None = None):
        """-> (outputs, losses): losses holds each term (act, world, vq, compose, role; 0 when not computed)
        and `total` = sum of weight x term with the weights of `losses.loss_weights(cfg, step, total_steps)`."""
        cfg = self.cfg
        w = L.loss_weights(cfg, step, total_steps)
        mw = L.mask_width(cfg, step, total_steps) if mask_width is None else mask_width
        out = self.encode(batch, mw)
        terms: dict[str, torch.Tensor] = {}
        fm = None
        if "actions" in batch:
            _need(batch, ("action_mask",))
            # K = cfg.flow_draws (tau, eps) draws per sample on the same trunk forward: the same L_act (Eq. 5)
            # in expectation, estimated with less variance for the cost of K action-head passes (K = 1: Eq. 5).
            K, B = cfg.flow_draws, out["cond"].shape[0]
            fmk = self.action_head.training_pair(out["cond"].repeat_interleave(K, 0),
                                                 batch["actions"].repeat_interleave(K, 0))
            terms["act"] = L.act_loss(fmk["v"], fmk["target"], batch["action_mask"].repeat_interleave(K, 0))
            fm = {k: v.view(B, K, *v.shape[1:])[:, 0] for k, v in fmk.items()}  # draw 0 feeds L_compose
            out["v"] = fm["v"]
        if cfg.use_slots and w["world"] > 0:
            _need(batch, ("world_cnt", "world_pose", "world_mask"))
            terms["world"] = L.world_loss(out["world_cnt"], out["world_pose"], batch["world_cnt"],
                                          batch["world_pose"], batch["world_mask"].bool(), cfg.lambda_pose)
        if w["vq"] > 0:
            _need(batch, ("vq_target", "vq_mask"))
            B, T, K = batch["vq_target"].shape
            h_vq = out["hidden"][batch["token_type"] == TokenType.VQ].view(B, T, K, -1)
            codes = batch["vq_target"].long()
            if (codes < 0).any() or (codes >= self.vocab.n_codes).any():
                raise ValueError(f"OAWAM: 'vq_target' must hold codebook indices in [0, {self.vocab.n_codes})")
            logits = vq_logits(self.lm_head, h_vq)  # (B, T, K, V): next-frame prediction over the whole vocabulary
            terms["vq"] = L.vq_loss(logits, self.vocab.vq_start + codes, batch["vq_mask"].bool(), self.vq_weights)
        if "alpha" in out and w["role"] > 0 and "role_target" in batch:
            terms["role"] = L.role_loss(out["alpha"], batch["role_target"])
        if w["compose"] > 0 and fm is not None:
            _need(batch, ("distractor_mask",))
            B = batch["input_ids"].shape[0]
            # the augmented second forward on the first k samples of the batch (all of it when k = B); under
            # torchrun compose_samples counts all ranks together, like batch_size: this rank's share
            k = min(B, rank_share(cfg.compose_samples)) if cfg.compose_samples > 0 else B
            sub = {n: (v[:k] if isinstance(v, torch.Tensor) and v.ndim > 0 and v.shape[0] == B else v)
                   for n, v in batch.items()}
            aug, perm = L.distractor_augment(sub)
            out2 = self.encode(aug, mw)
            v2 = self.action_head.velocity(out2["cond"], interpolate(sub["actions"], fm["eps"][:k], fm["tau"][:k]),
                                           fm["tau"][:k])
            a2 = L.align_to_original(out2["alpha"], perm) if "alpha" in out2 else None
            a1 = out["alpha"][:k] if "alpha" in out else None
            terms["compose"] = L.compose_loss(a1, a2, fm["v"][:k], v2)
        zero = out["hidden"].new_zeros(())
        total = zero
        for k, v in terms.items():
            if w[k] > 0:
                total = total + w[k] * v
        losses = {k: terms.get(k, zero) for k in w}
        losses["total"] = total
        return out, losses

    @torch.no_grad()
    def sample_actions(self, batch: dict, steps: int | None = None, generator: torch.Generator | None = None) -> torch.Tensor:
        """(B, H, 7) normalized action chunk by forward Euler (cfg.euler_steps unless `steps`) from A^0 ~
        N(0, cfg.flow_noise^2 I)."""
        c = self.encode(batch)["cond"]
        return self.action_head.sample(c, steps or self.cfg.euler_steps, generator, scale=self.cfg.flow_noise)
