"""Lite image tokenizer (path I-A, App. B "Path I-A") and the frozen dense features of path I-B.

The paper encodes each 256x256 frame with Chameleon's frozen VQ-GAN (16x16 codes, 8192 entries) and
mask-pools DINOv3 ViT-L/16 features (1024-d, then a linear map to 256) per object. Neither set of weights
can be fetched offline, so the kit trains its own small VQ-VAE on its own rendered frames before Stage 0
and freezes it (docs/design.md §3):

- the encoder downsamples `cfg.image_size` to a `cfg.vq_grid` grid; its last feature map (width
  `cfg.feat_dim`) is the lite stand-in for DINOv3: it is mask-pooled per slot and passed through a FIXED
  seeded linear map to `cfg.feat_proj_dim` (the paper's 1024 -> 256 map), never trained;
- a vector quantizer with `cfg.vq_codebook` entries (EMA codebook updates, dead codes restarted) gives
  the K = vq_grid**2 discrete codes of the frame;
- the decoder is used only to train it and to show reconstructions.

`train_vq(cfg)` trains it on the kit's demo frames (agentview) and saves
`data/checkpoints/vq_<preset>.safetensors` with a JSON sidecar holding the held-out reconstruction MSE
and code perplexity; `load_vq(cfg)` loads it frozen. With `cfg.vision_backend == "paper"`, `load_vq`
runs the paper's loading code (Chameleon VQ-GAN + DINOv3 through `transformers` class names), which fails
offline with a message naming the missing weights. The kit never presents the stand-in as the paper's model:
every object here carries a `backend` string.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from .config import Config
from .paths import checkpoints_dir

LITE_BACKEND = "lite-vqvae (kit stand-in for Chameleon VQ-GAN codes and DINOv3 features)"
CODE_DIM = 16  # width of a codebook entry (small, so that EMA k-means keeps most codes in use)
PAPER_WEIGHTS = {"vq": "facebook/chameleon-7b (ChameleonVQVAE)",
                 "dino": "facebook/dinov3-vitl16-pretrain-lvd1689m (DINOv3ViTModel)"}


# ---- image preprocessing ------------------------------------------------------------------------
def preprocess(frames, size: int) -> torch.Tensor:
    """uint8 frames (N, C, C, 3) or (C, C, 3) -> float (N, 3, size, size) in [0, 1], bilinear resize (App. B)."""
    x = torch.as_tensor(np.asarray(frames))
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 3 or x.shape[1] != x.shape[2]:
        raise ValueError(f"vq.preprocess: expected square RGB frames (N, C, C, 3), got shape {tuple(x.shape)}")
    x = x.permute(0, 3, 1, 2).float()
    if x.max() > 1.5:  # uint8 range
        x = x / 255.0
    if x.shape[-1] != size:
        x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return x.clamp(0, 1)


# ---- parts --------------------------------------------------------------------------------------
def _n_down(cfg: Config) -> int:
    r = cfg.image_size // cfg.vq_grid
    n = int(round(math.log2(r)))
    if 2**n != r:
        raise ValueError(f"config field 'vq_grid': image_size/vq_grid = {r} must be a power of two")
    return n


class _ResBlock(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.net = nn.Sequential(nn.GroupNorm(8 if c % 8 == 0 else 1, c), nn.SiLU(), nn.Conv2d(c, c, 3, padding=1))

    def forward(self, x):
        return x + self.net(x)


class VectorQuantizer(nn.Module):
    """Nearest-codebook quantizer with EMA updates (van den Oord et al.) and dead-code restarts."""

    def __init__(self, n_codes: int, dim: int, decay: float = 0.99):
        super().__init__()
        self.decay = decay
        self.register_buffer("codebook", torch.randn(n_codes, dim) * 0.1)
        self.register_buffer("ema_count", torch.ones(n_codes))
        self.register_buffer("ema_sum", self.codebook.clone())

    def indices(self, z: torch.Tensor) -> torch.Tensor:
        """z (N, dim) -> (N,) nearest code."""
        d = z.pow(2).sum(1, keepdim=True) - 2 * z @ self.codebook.t() + self.codebook.pow(2).sum(1)[None]
        return d.argmin(1)

    def forward(self, z: torch.Tensor):
        """z (N, dim) -> (z_q with straight-through gradient, indices, commitment loss)."""
        idx = self.indices(z)
        zq = self.codebook[idx]
        if self.training:
            with torch.no_grad():
                onehot = F.one_hot(idx, self.codebook.shape[0]).type_as(z)  # (N, n_codes)
                self.ema_count.mul_(self.decay).add_(onehot.sum(0), alpha=1 - self.decay)
                self.ema_sum.mul_(self.decay).add_(onehot.t() @ z, alpha=1 - self.decay)
                n = self.ema_count.sum()
                count = (self.ema_count + 1e-5) / (n + self.codebook.shape[0] * 1e-5) * n
                self.codebook.copy_(self.ema_sum / count[:, None])
                dead = self.ema_count < 1e-3
                if dead.any():  # restart unused codes at random encoder outputs of this batch
                    pick = torch.randint(0, z.shape[0], (int(dead.sum()),), device=z.device)
                    self.codebook[dead] = z[pick] + 1e-3 * torch.randn_like(z[pick])
                    self.ema_sum[dead] = self.codebook[dead]
                    self.ema_count[dead] = 1.0
        commit = F.mse_loss(z, zq.detach())
        return z + (zq - z).detach(), idx, commit


# ---- the model ----------------------------------------------------------------------------------
class LiteVQ(nn.Module):
    """Small VQ-VAE: image (B, 3, P, P) -> features (B, feat_dim, G, G) -> codes (B, G*G) -> image."""

    backend = LITE_BACKEND

    def __init__(self, cfg: Config):
        super().__init__()
        self.image_size, self.grid, self.n_codes_per_frame = cfg.image_size, cfg.vq_grid, cfg.n_codes
        h, nd = cfg.vq_hidden, _n_down(cfg)
        enc: list[nn.Module] = [nn.Conv2d(3, h, 3, padding=1)]
        for _ in range(nd):
            enc += [nn.SiLU(), nn.Conv2d(h, h, 4, stride=2, padding=1)]
        enc += [_ResBlock(h), nn.SiLU(), nn.Conv2d(h, cfg.feat_dim, 1)]
        self.encoder = nn.Sequential(*enc)  # -> (B, feat_dim, G, G): the lite "DINOv3" feature map
        self.pre_quant = nn.Conv2d(cfg.feat_dim, CODE_DIM, 1)
        self.quant = VectorQuantizer(cfg.vq_codebook, CODE_DIM)
        dec: list[nn.Module] = [nn.Conv2d(CODE_DIM, h, 3, padding=1), _ResBlock(h)]
        for _ in range(nd):
            dec += [nn.SiLU(), nn.ConvTranspose2d(h, h, 4, stride=2, padding=1)]
        dec += [nn.SiLU(), nn.Conv2d(h, 3, 3, padding=1)]
        self.decoder = nn.Sequential(*dec)
        # FIXED seeded linear map feat_dim -> feat_proj_dim (paper: DINOv3 1024 -> 256); a buffer, never trained
        g = torch.Generator().manual_seed(cfg.seed + 1234)
        self.register_buffer("proj", torch.randn(cfg.feat_proj_dim, cfg.feat_dim, generator=g) / math.sqrt(cfg.feat_dim))

    def _check(self, img: torch.Tensor) -> None:
        if img.ndim != 4 or img.shape[1] != 3 or img.shape[-2:] != (self.image_size, self.image_size):
            raise ValueError(f"LiteVQ: expected images (B, 3, {self.image_size}, {self.image_size}), "
                             f"got {tuple(img.shape)} (use vq.preprocess)")

    def features(self, img: torch.Tensor) -> torch.Tensor:
        """(B, 3, P, P) in [0, 1] -> (B, feat_dim, G, G) frozen dense features."""
        self._check(img)
        return self.encoder(img * 2 - 1)

    def _quantize(self, feats: torch.Tensor):
        z = self.pre_quant(feats)  # (B, CODE_DIM, G, G)
        B, D, G, _ = z.shape
        zf = z.permute(0, 2, 3, 1).reshape(B * G * G, D)
        zq, idx, commit = self.quant(zf)
        return zq.reshape(B, G, G, D).permute(0, 3, 1, 2), idx.reshape(B, G * G), commit

    @torch.no_grad()
    def encode(self, img: torch.Tensor) -> torch.Tensor:
        """(B, 3, P, P) -> (B, K) codes in [0, vq_codebook), row-major over the G x G grid."""
        return self._quantize(self.features(img))[1]

    @torch.no_grad()
    def decode(self, codes: torch.Tensor) -> torch.Tensor:
        """(B, K) codes -> (B, 3, P, P) reconstruction in [0, 1]."""
        B = codes.shape[0]
        zq = self.quant.codebook[codes.long()].reshape(B, self.grid, self.grid, -1).permute(0, 3, 1, 2)
        return ((self.decoder(zq) + 1) / 2).clamp(0, 1)

    def forward(self, img: torch.Tensor):
        """Training pass: (recon (B, 3, P, P) in [-1, 1] scale, codes (B, K), dict of losses)."""
        zq, idx, commit = self._quantize(self.features(img))
        recon = self.decoder(zq)
        rec = F.mse_loss(recon, img * 2 - 1)
        return recon, idx, {"recon": rec, "commit": commit, "total": rec + 0.25 * commit}

    @torch.no_grad()
    def pooled_features(self, img: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
        """Mask-pooled, projected features (App. B path I-B).

        img (B, 3, P, P); masks (B, M, P, P) soft or hard in [0, 1] at image resolution.
        Returns f (B, M, feat_proj_dim); an empty mask gives a zero vector.
        """
        return self.tokenize(img, masks)[1]

    @torch.no_grad()
    def tokenize(self, img: torch.Tensor, masks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One encoder pass for both paths: (codes (B, K) of path I-A, pooled features (B, M, feat_proj_dim))."""
        fmap = self.features(img)  # (B, feat_dim, G, G)
        codes = self._quantize(fmap)[1]
        feats = F.interpolate(fmap, size=img.shape[-2:], mode="bilinear", align_corners=False)
        w = masks.float()  # (B, M, P, P)
        area = w.sum((-1, -2))  # (B, M)
        pooled = torch.einsum("bmhw,bchw->bmc", w, feats) / area.clamp_min(1e-6)[..., None]  # (B, M, feat_dim)
        pooled = pooled * (area > 0)[..., None]
        return codes, pooled @ self.proj.t()  # (B, K), (B, M, feat_proj_dim)


# ---- paper backend ------------------------------------------------------------------------------
def load_paper_vision(cfg: Config):
    """The paper's vision stack: Chameleon's VQ-GAN and DINOv3 ViT-L/16, loaded by `transformers` class name.

    Offline (no cached weights) it raises a RuntimeError naming the missing weights.
    """
    import transformers

    loaded, missing = {}, []
    for key, cls_name, repo in [("vq", "ChameleonVQVAE", "facebook/chameleon-7b"),
                                ("dino", "DINOv3ViTModel", "facebook/dinov3-vitl16-pretrain-lvd1689m")]:
        cls = getattr(transformers, cls_name)
        try:
            loaded[key] = cls.from_pretrained(repo, local_files_only=True).eval()
        except Exception as e:  # noqa: BLE001 - any loading failure means the weights are not here
            missing.append(f"{PAPER_WEIGHTS[key]}: {type(e).__name__}")
    if missing:
        raise RuntimeError("vision_backend='paper' needs weights that are not available offline: "
                           + "; ".join(missing) + ". Use vision_backend='lite' (the kit's VQ-VAE stand-in).")
    return loaded


# ---- training, saving, loading ------------------------------------------------------------------
def default_path(cfg: Config) -> Path:
    return checkpoints_dir() / f"vq_{cfg.name}.safetensors"


def demo_frames(cfg: Config, max_frames: int = 4000, stride: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Agentview frames of the preset's demos: (frames (N, C, C, 3) uint8, episode id (N,)).

    Reads `oawam_lite.data` (the demonstrations module); raises FileNotFoundError when no demos exist.
    """
    from .config import demo_source
    from .data import list_demos, read_demo  # the demonstrations module (another engineer's)
    from .paths import demos_dir

    src = demo_source(cfg)  # lite4 reads lite's demos
    frames, eps = [], []
    for suite in cfg.suites:
        d = demos_dir(src, suite)
        for path, i in (list_demos(d) if d.exists() else []):  # (file, demo index) pairs
            rgb = np.asarray(read_demo(path, i)["agentview_rgb"])[::stride]
            eps.append(np.full(len(rgb), len(frames)))
            frames.append(rgb)
    if not frames:
        raise FileNotFoundError(f"no demonstrations for preset '{cfg.name}' under "
                                f"{[str(demos_dir(src, s)) for s in cfg.suites]}; run `oawam demos --preset "
                                f"{src} --suite <suite>` first")
    f, e = np.concatenate(frames), np.concatenate(eps)
    if len(f) > max_frames:
        keep = np.random.default_rng(cfg.seed).choice(len(f), max_frames, replace=False)
        keep.sort()
        f, e = f[keep], e[keep]
    return f, e


def code_perplexity(codes: torch.Tensor, n_codes: int) -> float:
    """exp(entropy) of the code-usage histogram: 1 = one code used, n_codes = all used equally."""
    p = torch.bincount(codes.flatten().long(), minlength=n_codes).float()
    p = p / p.sum()
    return float(torch.exp(-(p[p > 0] * p[p > 0].log()).sum()))


@torch.no_grad()
def evaluate_vq(model: LiteVQ, images: torch.Tensor, batch: int = 64) -> dict:
    """Reconstruction MSE (images in [0, 1]) and code perplexity / usage on `images` (N, 3, P, P)."""
    model.eval()
    mse, codes = [], []
    for i in range(0, len(images), batch):
        x = images[i:i + batch]
        c = model.encode(x)
        mse.append(F.mse_loss(model.decode(c), x, reduction="none").mean((1, 2, 3)))
        codes.append(c)
    c = torch.cat(codes)
    n = model.quant.codebook.shape[0]
    return {"recon_mse": float(torch.cat(mse).mean()), "perplexity": code_perplexity(c, n),
            "codes_used": int(torch.unique(c).numel()), "codebook": n, "n_frames": len(images)}


def train_vq(cfg: Config, out: Path | None = None, frames: np.ndarray | None = None,
             episodes: np.ndarray | None = None, steps: int | None = None, batch: int = 32,
             lr: float = 2e-3, log_every: int = 100, threads: int | None = 1) -> dict:
    """Train the lite VQ-VAE on agentview frames and save it (safetensors + JSON metrics).

    frames (N, C, C, 3) uint8 default to the preset's demos (`demo_frames`); held-out frames are whole
    episodes (10%, seeded) when `episodes` is given, else a random 10% of frames. Returns the metrics dict
    (held-out reconstruction MSE and perplexity), also written to `<out>.json`. `threads` caps torch's CPU
    threads while training (small convolutions run faster on one thread of a shared machine).
    """
    if cfg.vision_backend != "lite":
        raise ValueError(f"config field 'vision_backend': train_vq trains the lite stand-in only, got "
                         f"{cfg.vision_backend!r} (the paper's VQ-GAN is frozen and pretrained)")
    old_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        return _train_vq(cfg, out, frames, episodes, steps, batch, lr, log_every)
    finally:
        torch.set_num_threads(old_threads)


def _train_vq(cfg, out, frames, episodes, steps, batch, lr, log_every) -> dict:
    torch.manual_seed(cfg.seed)
    if frames is None:
        frames, episodes = demo_frames(cfg)
    images = preprocess(frames, cfg.image_size)
    rng = np.random.default_rng(cfg.seed)
    if episodes is not None and len(np.unique(episodes)) >= 2:
        ep = np.unique(episodes)
        held = rng.choice(ep, max(1, len(ep) // 10), replace=False)
        is_val = np.isin(episodes, held)
    else:
        is_val = np.zeros(len(images), dtype=bool)
        is_val[rng.choice(len(images), max(1, len(images) // 10), replace=False)] = True
    train_x, val_x = images[~is_val], images[is_val]
    steps = steps if steps is not None else {"debug": 150, "lite": 400, "lite4": 400}.get(cfg.name, 3000)
    model = LiteVQ(cfg)
    # start the codebook at encoder outputs so that codes begin in use
    with torch.no_grad():
        z = model.pre_quant(model.features(train_x[:256])).permute(0, 2, 3, 1).reshape(-1, CODE_DIM)
        pick = torch.randint(0, len(z), (cfg.vq_codebook,))
        model.quant.codebook.copy_(z[pick])
        model.quant.ema_sum.copy_(z[pick])
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(steps, 1), eta_min=lr * 0.1)
    t0 = time.time()
    model.train()
    for step in range(steps):
        idx = torch.randint(0, len(train_x), (min(batch, len(train_x)),))
        _, _, losses = model(train_x[idx])
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        opt.step()
        sched.step()
        if log_every and (step % log_every == 0 or step == steps - 1):
            print(f"vq step {step:5d}  recon {losses['recon'].item():.4f}  commit {losses['commit'].item():.4f}")
    model.eval()
    metrics = evaluate_vq(model, val_x)
    metrics.update({"preset": cfg.name, "backend": LITE_BACKEND, "steps": steps, "train_frames": len(train_x),
                    "heldout_frames": len(val_x), "seconds": round(time.time() - t0, 1),
                    "image_size": cfg.image_size, "vq_grid": cfg.vq_grid, "feat_dim": cfg.feat_dim,
                    "feat_proj_dim": cfg.feat_proj_dim, "vq_hidden": cfg.vq_hidden, "seed": cfg.seed})
    path = Path(out) if out is not None else default_path(cfg)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path),
              metadata={"preset": cfg.name, "backend": LITE_BACKEND})
    path.with_suffix(".json").write_text(json.dumps(metrics, indent=2))
    print(f"vq ({cfg.name}): held-out recon MSE {metrics['recon_mse']:.4f}, perplexity {metrics['perplexity']:.1f} "
          f"of {metrics['codebook']} codes ({metrics['codes_used']} used) on {len(val_x)} frames -> {path}")
    return metrics


def load_vq(cfg: Config, path: Path | None = None) -> LiteVQ:
    """The frozen tokenizer of `cfg` (eval mode, no gradients). Missing checkpoint -> FileNotFoundError."""
    if cfg.vision_backend == "paper":
        return load_paper_vision(cfg)
    path = Path(path) if path is not None else default_path(cfg)
    if not path.exists():
        raise FileNotFoundError(f"no VQ checkpoint at {path}; train one with `oawam vq --preset {cfg.name}`")
    state = load_file(str(path))
    model = LiteVQ(cfg)
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise ValueError(f"VQ checkpoint {path} does not match preset '{cfg.name}' (image_size, vq_grid, "
                         f"vq_codebook, feat_dim, vq_hidden): {str(e).splitlines()[0]}") from e
    model.eval().requires_grad_(False)
    meta = path.with_suffix(".json")
    model.metrics = json.loads(meta.read_text()) if meta.exists() else {}
    return model


# ---- notebook 02 exercises ----------------------------------------------------------------------
def _register_exercises() -> None:
    from .exercises import exercise

    @exercise("02.vq_tokens", "How many VQ codes does one frame give in the paper preset (path I-A)?")
    def _vq_tokens() -> int:
        from .config import get_config

        return get_config("paper").n_codes


_register_exercises()
