"""Training diagnostics that need no simulator: open-loop action error against a predict-the-mean baseline.

`open_loop(checkpoint, split)` samples the policy's action chunk (the same Euler decoding as closed loop) on
pivots of the cache's held-out ('val') or training demonstrations and compares it with the demonstrated
chunk, in the normalized action units the model is trained in ([-1, 1] per dimension). The baseline predicts,
for every pivot, the per-dimension mean chunk of the training split: a policy whose error is not well under
the baseline's has not learned to make its chunk depend on the scene.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch


def open_loop(checkpoint: Path | str, split: str = "val", n: int = 256, seed: int = 0, cache: Path | None = None,
              batch: int = 32) -> dict:
    """{mse_policy, mse_mean, ratio, n, split, per_dim_policy (7,), per_dim_mean (7,)} on valid chunk steps."""
    from .checkpoint import load_model
    from .dataset import SampleDataset, collate

    model, meta = load_model(checkpoint)
    model.eval()
    cfg = model.cfg
    ds = SampleDataset(cfg, split, cache=cache)
    train = ds if split == "train" else SampleDataset(cfg, "train", cache=cache)
    if len(ds) == 0:
        raise ValueError(f"open_loop: the cache's '{split}' split is empty")
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(ds), size=min(n, len(ds)), replace=False)
    # the predict-the-mean baseline: mean normalized chunk over (a sample of) the training pivots
    tidx = np.random.default_rng(seed + 1).choice(len(train), size=min(2048, len(train)), replace=False)
    mean_chunk = np.mean([train[i]["actions"] for i in tidx], axis=0)  # (H, 7)
    g = torch.Generator().manual_seed(seed)
    se_pol, se_mean, count = np.zeros(7), np.zeros(7), 0.0
    with torch.no_grad():
        for s in range(0, len(idx), batch):
            samples = [ds[int(i)] for i in idx[s:s + batch]]
            b = collate(samples, cfg)
            pred = model.sample_actions(b, cfg.euler_steps, g).numpy()  # A^0 ~ N(0, cfg.flow_noise^2 I)
            tgt, m = b["actions"].numpy(), b["action_mask"].numpy().astype(float)[..., None]
            se_pol += (((pred - tgt) ** 2) * m).sum((0, 1))
            se_mean += (((mean_chunk[None] - tgt) ** 2) * m).sum((0, 1))
            count += float(m.sum())
    pol, base = se_pol / count, se_mean / count
    return dict(checkpoint=str(checkpoint), split=split, n=int(len(idx)), mse_policy=float(pol.mean()),
                mse_mean=float(base.mean()), ratio=float(pol.mean() / base.mean()),
                per_dim_policy=pol.round(4).tolist(), per_dim_mean=base.round(4).tolist())
