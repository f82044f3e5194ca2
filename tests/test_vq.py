"""Tests of the lite image tokenizer (path I-A) and its frozen pooled features (path I-B)."""

import json

import numpy as np
import pytest
import torch

from oawam_lite.config import get_config
from oawam_lite.vq import LiteVQ, code_perplexity, load_vq, preprocess, train_vq


def _frames(n=60, size=64, seed=0):
    rng = np.random.default_rng(seed)
    f = np.zeros((n, size, size, 3), np.uint8) + np.array([120, 100, 80], np.uint8)
    for i in range(n):
        for _ in range(3):
            x, y = rng.integers(0, size - 16, 2)
            f[i, y:y + 16, x:x + 16] = rng.integers(0, 255, 3)
    return f


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch.set_num_threads(1)
    cfg = get_config("debug")
    path = tmp_path_factory.mktemp("vq") / "vq_debug.safetensors"
    frames = _frames()
    metrics = train_vq(cfg, out=path, frames=frames, episodes=np.arange(len(frames)) // 6, steps=40, log_every=0)
    return cfg, path, metrics, frames


def test_train_saves_checkpoint_and_heldout_metrics(trained):
    cfg, path, metrics, _ = trained
    assert path.exists() and path.with_suffix(".json").exists()
    saved = json.loads(path.with_suffix(".json").read_text())
    assert saved["recon_mse"] == pytest.approx(metrics["recon_mse"])
    assert 0 < metrics["recon_mse"] < 0.2
    assert 1.0 <= metrics["perplexity"] <= cfg.vq_codebook
    assert metrics["heldout_frames"] == 6 and metrics["train_frames"] == 54  # one whole episode of ten held out
    assert "stand-in" in metrics["backend"]


def test_load_roundtrip_frozen_and_shapes(trained):
    cfg, path, _, frames = trained
    vq = load_vq(cfg, path)
    assert not any(p.requires_grad for p in vq.parameters()) and not vq.training
    x = preprocess(frames[:3], cfg.image_size)
    assert x.shape == (3, 3, cfg.image_size, cfg.image_size) and 0 <= x.min() and x.max() <= 1
    codes = vq.encode(x)
    assert codes.shape == (3, cfg.n_codes) and codes.min() >= 0 and codes.max() < cfg.vq_codebook
    assert torch.equal(codes, load_vq(cfg, path).encode(x))  # deterministic after reload
    assert vq.decode(codes).shape == x.shape
    assert vq.features(x).shape == (3, cfg.feat_dim, cfg.vq_grid, cfg.vq_grid)
    assert "stand-in" in vq.backend


def test_pooled_features_projection_and_empty_mask(trained):
    cfg, path, _, frames = trained
    vq = load_vq(cfg, path)
    x = preprocess(frames[:2], cfg.image_size)
    masks = torch.zeros(2, 3, cfg.image_size, cfg.image_size)
    masks[:, 0, :8, :8] = 1
    masks[:, 1] = 1
    f = vq.pooled_features(x, masks)
    assert f.shape == (2, 3, cfg.feat_proj_dim)
    assert torch.all(f[:, 2] == 0) and f[:, 0].abs().sum() > 0  # empty mask -> zero feature
    # the projection is a fixed seeded buffer, identical across fresh models, not a parameter
    assert torch.equal(LiteVQ(cfg).proj, vq.proj) and "proj" not in dict(vq.named_parameters())
    # pooling over the whole image equals the projected mean of the upsampled features
    full = torch.nn.functional.interpolate(vq.features(x), size=x.shape[-2:], mode="bilinear").mean((-1, -2))
    assert torch.allclose(f[:, 1], full @ vq.proj.t(), atol=1e-5)
    codes, f2 = vq.tokenize(x, masks)  # one encoder pass for both paths gives the same results
    assert torch.equal(codes, vq.encode(x)) and torch.allclose(f2, f)


def test_bad_input_and_missing_checkpoint(tmp_path, trained):
    cfg, path, _, _ = trained
    with pytest.raises(ValueError, match="square RGB"):
        preprocess(np.zeros((2, 64, 48, 3), np.uint8), 32)
    with pytest.raises(ValueError, match="expected images"):
        LiteVQ(cfg).encode(torch.zeros(1, 3, 48, 48))
    with pytest.raises(FileNotFoundError, match="oawam vq"):
        load_vq(cfg, tmp_path / "none.safetensors")
    with pytest.raises(ValueError, match="does not match"):
        load_vq(get_config("debug", vq_codebook=64), path)


def test_paper_backend_fails_offline_naming_weights():
    with pytest.raises(RuntimeError, match="chameleon-7b"):
        load_vq(get_config("debug", vision_backend="paper"))


def test_code_perplexity():
    assert code_perplexity(torch.arange(8).repeat(4), 16) == pytest.approx(8.0)
    assert code_perplexity(torch.zeros(10, dtype=torch.long), 16) == pytest.approx(1.0)
