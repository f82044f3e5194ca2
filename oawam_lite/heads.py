"""The three heads read from the trunk's final hiddens (paper §3.4, Eq. 4-5; App. D).

- World head h_psi (Eq. 4): per-slot content branch LN -> Linear -> GELU -> Linear (to cnt_dim) and
  pose branch LN -> Linear -> GELU -> Linear (to 9); paper widths 4096->1024->256 and 4096->256->9.
- Flow-matching action head h_xi (Eq. 5, Eq. 7): c = W_c H[ACT_Q]; an 8-block residual MLP on
  [c | flattened noisy chunk | 128-d sinusoidal tau] predicts the velocity. Training: tau ~ U(0,1),
  A_tau = tau A + (1 - tau) eps, target A - eps. Sampling: forward Euler from noise (4 steps).
- Role attention (App. D, "optional per-step soft slot assignment"): R role queries over the last
  frame's slot hiddens give alpha (B, R, S) (used by L_role, L_compose and the target-attention
  diagnostic) and role readouts. With cfg.head_pool == 'role' the readouts, mixed by learned
  per-role gates, are added to H[ACT_Q] before W_c; 'mean' adds the mean over valid slots instead
  (A2's mean-pool head). The kit's choice: the paper does not say how readouts enter the head.
- Auxiliary VQ head: the trunk's own lm_head on the VQ rows (no new parameters; off at inference).
Also here, for teaching the flow: a 2-D toy distribution and a sliced Wasserstein distance.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import Config


def sinusoidal(x: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """(...,) float -> (..., dim) [sin | cos] embedding (used for tau here and frame indices in the slots)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=x.device, dtype=torch.float32) / half)
    ang = x.float()[..., None] * freqs  # (..., half)
    emb = torch.cat((ang.sin(), ang.cos()), dim=-1)
    return F.pad(emb, (0, dim - 2 * half))


def mlp2(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    """LN -> Linear -> GELU -> Linear."""
    return nn.Sequential(nn.LayerNorm(d_in), nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


# ---- world head ---------------------------------------------------------------------------------
class WorldHead(nn.Module):
    """Per-slot next-frame content (cnt_dim) and pose (9) predictions."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.content = mlp2(cfg.hidden, cfg.world_cnt_hidden, cfg.cnt_dim)
        self.pose = mlp2(cfg.hidden, cfg.world_pose_hidden, cfg.pose_dim)

    def forward(self, h_slots: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """h_slots (B, T, S, D) -> content (B, T, S, cnt_dim), pose (B, T, S, 9)."""
        return self.content(h_slots), self.pose(h_slots)


# ---- flow-matching action head --------------------------------------------------------------
def interpolate(actions: torch.Tensor, eps: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """Eq. 5: A_tau = tau A + (1 - tau) eps; tau (B,) broadcast over the chunk."""
    t = tau.view(-1, *([1] * (actions.dim() - 1)))
    return t * actions + (1 - t) * eps


class ResBlock(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.net = mlp2(width, width, width)

    def forward(self, x):
        return x + self.net(x)


class FlowActionHead(nn.Module):
    """h_xi: velocity v(A_tau, tau, c) on the whole (H, action_dim) chunk.

    `horizon`, `action_dim` and `in_dim` default to the preset (H, 7, D); the 2-D toy of notebook 04
    uses horizon=1, action_dim=2.
    """

    def __init__(self, cfg: Config, horizon: int | None = None, action_dim: int | None = None,
                 in_dim: int | None = None):
        super().__init__()
        self.horizon, self.action_dim = horizon or cfg.chunk, action_dim or cfg.action_dim
        self.tau_dim, self.default_steps = cfg.tau_dim, cfg.euler_steps
        n = self.horizon * self.action_dim
        self.W_c = nn.Linear(in_dim or cfg.hidden, cfg.act_cond_dim)
        self.inp = nn.Linear(cfg.act_cond_dim + n + cfg.tau_dim, cfg.flow_width)
        self.blocks = nn.Sequential(*[ResBlock(cfg.flow_width) for _ in range(cfg.flow_blocks)])
        self.out = nn.Sequential(nn.LayerNorm(cfg.flow_width), nn.Linear(cfg.flow_width, n))

    def condition(self, h: torch.Tensor) -> torch.Tensor:
        """c = W_c H[ACT_Q]: (B, D) -> (B, act_cond_dim)."""
        return self.W_c(h)

    def velocity(self, c: torch.Tensor, a_tau: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """c (B, C), a_tau (B, H, A), tau (B,) -> v (B, H, A)."""
        B = c.shape[0]
        z = torch.cat((c, a_tau.reshape(B, -1), sinusoidal(tau * 1000.0, self.tau_dim).to(c.dtype)), -1)
        return self.out(self.blocks(self.inp(z))).view(B, self.horizon, self.action_dim)

    def training_pair(self, c: torch.Tensor, actions: torch.Tensor, tau: torch.Tensor | None = None,
                      eps: torch.Tensor | None = None, generator: torch.Generator | None = None) -> dict:
        """One conditional flow-matching draw: returns v (prediction), target (A - eps), tau, eps."""
        B = actions.shape[0]
        if tau is None:
            tau = torch.rand(B, device=c.device, generator=generator)
        if eps is None:
            eps = torch.randn(actions.shape, device=c.device, generator=generator)
        v = self.velocity(c, interpolate(actions, eps, tau), tau)
        return {"v": v, "target": actions - eps, "tau": tau, "eps": eps}

    def sample(self, c: torch.Tensor, steps: int | None = None, generator: torch.Generator | None = None,
               noise: torch.Tensor | None = None, scale: float = 1.0) -> torch.Tensor:
        """Eq. 7: forward Euler from A^0 ~ N(0, scale^2 I) (the paper's scale 1; 0 starts at A^0 = 0, the lite
        preset's `flow_noise`) to A^1 in `steps` steps (default cfg.euler_steps); `noise` gives A^0 itself."""
        steps = steps or self.default_steps
        B = c.shape[0]
        a = noise if noise is not None else float(scale) * torch.randn(
            B, self.horizon, self.action_dim, device=c.device, generator=generator, dtype=c.dtype)
        for i in range(steps):
            tau = torch.full((B,), i / steps, device=c.device, dtype=c.dtype)
            a = a + self.velocity(c, a, tau) / steps
        return a


# ---- role attention ------------------------------------------------------------------------
class RoleAttention(nn.Module):
    """R learned role queries over the last frame's slot hiddens; padded slots get no mass."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.norm = nn.LayerNorm(cfg.hidden)
        self.key = nn.Linear(cfg.hidden, cfg.role_dim_attn)
        self.queries = nn.Parameter(torch.randn(cfg.n_roles, cfg.role_dim_attn) / math.sqrt(cfg.role_dim_attn))
        self.gate = nn.Parameter(torch.full((cfg.n_roles,), 1.0 / cfg.n_roles))

    def forward(self, h_slots: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """h_slots (B, S, D), valid (B, S) -> alpha (B, R, S), pooled readout (B, D)."""
        k = self.key(self.norm(h_slots))  # (B, S, dk)
        logits = torch.einsum("rd,bsd->brs", self.queries, k) / math.sqrt(k.shape[-1])
        alpha = logits.masked_fill(~valid[:, None, :], float("-inf")).softmax(-1)  # (B, R, S)
        readout = alpha @ h_slots  # (B, R, D)
        return alpha, (self.gate[None, :, None] * readout).sum(1)


def mean_pool(h_slots: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """A2's mean-pool head: (B, S, D), (B, S) -> (B, D) mean over valid slots."""
    w = valid.to(h_slots.dtype)[..., None]
    return (h_slots * w).sum(1) / w.sum(1).clamp_min(1.0)


# ---- auxiliary VQ head ---------------------------------------------------------------------
def vq_logits(lm_head: nn.Linear, h_vq: torch.Tensor) -> torch.Tensor:
    """The trunk's lm_head on the VQ rows: h_vq (B, T, K, D) -> logits (B, T, K, V). The hidden at VQ
    position i of frame group j predicts code i of frame j + 1 (group j cannot see group j + 1)."""
    return lm_head(h_vq)


def vq_token_weights(vocab_size: int, vq_range: range, vq_weight: float, device=None) -> torch.Tensor:
    """(V,) CE weight per target id: `vq_weight` on the VQ id range, 1.0 elsewhere (App. D)."""
    w = torch.ones(vocab_size, device=device)
    w[vq_range.start:vq_range.stop] = vq_weight
    return w


# ---- a 2-D toy for teaching the flow (notebook 04, tests) ------------------------------------
def toy_2d(n: int, generator: torch.Generator | None = None, modes: int = 8, radius: float = 2.0,
           std: float = 0.15) -> torch.Tensor:
    """n points (n, 2) from a ring of `modes` Gaussians."""
    k = torch.randint(0, modes, (n,), generator=generator)
    ang = 2 * math.pi * k.float() / modes
    centre = radius * torch.stack((ang.cos(), ang.sin()), -1)
    return centre + std * torch.randn(n, 2, generator=generator)


def sliced_wasserstein(x: torch.Tensor, y: torch.Tensor, n_proj: int = 128, seed: int = 0) -> float:
    """Sliced 2-Wasserstein distance between two equal-size point sets (n, d)."""
    if x.shape != y.shape:
        raise ValueError(f"sliced_wasserstein: shapes differ {tuple(x.shape)} vs {tuple(y.shape)}")
    g = torch.Generator().manual_seed(seed)
    th = F.normalize(torch.randn(x.shape[1], n_proj, generator=g), dim=0)
    px, _ = (x.float() @ th).sort(0)
    py, _ = (y.float() @ th).sort(0)
    return float(((px - py) ** 2).mean().sqrt())
