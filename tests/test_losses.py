"""Loss terms and schedules (paper Eq. 4-6, App. F-G)."""

import dataclasses

import pytest
import torch
import torch.nn.functional as F
from helpers_model import make_batch

from oawam_lite.config import get_config, variant
from oawam_lite.heads import vq_token_weights
from oawam_lite.losses import (
    act_loss,
    align_to_original,
    compose_loss,
    distractor_augment,
    kl_to_detached,
    loss_weights,
    mask_width,
    role_loss,
    vq_loss,
    world_loss,
)
from oawam_lite.vocab import TokenType, vocab_layout


def test_stage_schedules():
    cfg = get_config("debug")
    w0 = loss_weights(dataclasses.replace(cfg, stage=0), 0, 100)
    assert w0["act"] == 0 and w0["vq"] == cfg.lambda_vq and w0["world"] == 1.0 and w0["compose"] == 0
    w1 = loss_weights(dataclasses.replace(cfg, stage=1), 50, 100)
    assert w1 == {"act": 0.0, "world": 1.0, "vq": 0.0, "compose": 0.0, "role": 0.0}
    s2 = dataclasses.replace(cfg, stage=2)
    assert loss_weights(s2, 0, 100)["compose"] == 0.0
    assert loss_weights(s2, 15, 100)["compose"] == pytest.approx(0.05)
    assert loss_weights(s2, 30, 100)["compose"] == pytest.approx(0.1) == loss_weights(s2, 99, 100)["compose"]
    assert loss_weights(s2, 49, 100)["role"] == 0.05 and loss_weights(s2, 50, 100)["role"] == 0.0
    w = loss_weights(s2, 40, 100)
    assert (w["act"], w["world"], w["vq"]) == (1.0, 0.5, 0.04)
    assert loss_weights(variant(s2, "no-world"), 40, 100)["world"] == 0.0
    assert loss_weights(variant(s2, "no-compose"), 40, 100)["compose"] == 0.0
    hol = loss_weights(variant(s2, "holistic"), 40, 100)
    assert hol["world"] == hol["compose"] == hol["role"] == 0.0 and hol["act"] == 1.0
    with pytest.raises(ValueError, match="total_steps"):
        loss_weights(s2, 0, 0)


def test_mask_width_anneal():
    cfg = dataclasses.replace(get_config("lite"), stage=0, oa_anneal_frac=0.1)
    widths = [mask_width(cfg, s, 1000) for s in range(0, 200, 10)]
    assert widths[0] == cfg.hidden and widths[-1] == cfg.addr_dim
    assert all(a >= b for a, b in zip(widths, widths[1:], strict=False))
    assert mask_width(cfg, 50, 1000) == round((cfg.hidden + cfg.addr_dim) / 2)
    assert mask_width(dataclasses.replace(cfg, stage=2), 0, 1000) == cfg.addr_dim


def test_act_and_world_losses_respect_masks():
    v, tgt = torch.randn(2, 4, 7), torch.randn(2, 4, 7)
    m = torch.tensor([[1, 1, 0, 0], [1, 1, 1, 1]]).bool()
    ref = ((v - tgt) ** 2).sum(-1)[m].mean()
    assert torch.allclose(act_loss(v, tgt, m), ref)
    v2 = v.clone()
    v2[0, 2:] += 100  # padded steps do not count
    assert torch.allclose(act_loss(v2, tgt, m), ref)
    cnt, pose = torch.randn(2, 3, 5, 8), torch.randn(2, 3, 5, 9)
    ct, pt = torch.randn_like(cnt), torch.randn_like(pose)
    wm = torch.ones(2, 3, 5, dtype=torch.bool)
    wm[..., 0] = False  # robot slot excluded
    wm[..., 4] = False  # padding excluded
    base = world_loss(cnt, pose, ct, pt, wm, lambda_pose=2.0)
    cnt2 = cnt.clone()
    cnt2[..., 0, :] += 50
    cnt2[..., 4, :] -= 50
    assert torch.allclose(world_loss(cnt2, pose, ct, pt, wm, 2.0), base)
    per = ((cnt - ct) ** 2).sum(-1) + 2.0 * ((pose - pt) ** 2).sum(-1)
    assert torch.allclose(base, per[wm].mean())


def test_vq_loss_weights_targets_without_renormalising():
    cfg = get_config("debug")
    vl = vocab_layout(cfg)
    w = vq_token_weights(vl.size, vl.vq_range, 0.04)
    logits = torch.randn(2, 3, 4, vl.size)
    tgt = vl.vq_start + torch.randint(0, vl.n_codes, (2, 3, 4))
    mask = torch.ones(2, 3, dtype=torch.bool)
    plain = F.cross_entropy(logits.reshape(-1, vl.size), tgt.reshape(-1))
    assert torch.allclose(vq_loss(logits, tgt, mask, w), 0.04 * plain, rtol=1e-5)
    tgt2 = tgt.clone()
    tgt2[0, 0, 0] = vl.text_start  # a non-VQ target weighs 1.0
    ce = F.cross_entropy(logits.reshape(-1, vl.size), tgt2.reshape(-1), reduction="none")
    wt = torch.full_like(ce, 0.04)
    wt[0] = 1.0
    assert torch.allclose(vq_loss(logits, tgt2, mask, w), (ce * wt).mean(), rtol=1e-5)
    mask[1] = False  # frames without a next frame do not count
    ce1 = ce.view(2, 3, 4)[0]
    assert torch.allclose(vq_loss(logits, tgt2, mask, w), (ce1 * wt.view(2, 3, 4)[0]).mean(), rtol=1e-5)
    with pytest.raises(ValueError, match="vq_target"):
        vq_loss(logits, tgt - 1000, mask, w)


def test_role_and_kl_losses():
    alpha = torch.tensor([[[0.7, 0.2, 0.1], [0.1, 0.5, 0.4], [0.3, 0.3, 0.4]]])  # (1, R=3, S=3)
    assert torch.allclose(role_loss(alpha, torch.tensor([[0, 1]])), -(torch.log(torch.tensor(0.7)) + torch.log(torch.tensor(0.5))) / 2)
    assert torch.allclose(role_loss(alpha, torch.tensor([[0, -1]])), -torch.log(torch.tensor(0.7)))
    assert role_loss(alpha, torch.tensor([[-1, -1]])) == 0
    p = torch.tensor([[0.5, 0.5, 0.0]])
    assert kl_to_detached(p, p) == 0
    assert kl_to_detached(p, torch.tensor([[0.4, 0.4, 0.2]])) > 0
    a = torch.randn(2, 4, 7)
    assert compose_loss(alpha, alpha, a, a) == 0


def test_distractor_augment_permutes_distractors_and_inserts_one():
    cfg = get_config("debug")
    b = make_batch(cfg, B=2, n_objects=[5, 3])  # sample 1 has padding slots 4, 5
    aug, perm = distractor_augment(b, torch.Generator().manual_seed(0))
    S = cfg.n_slots
    for i in range(2):
        fixed = ~b["distractor_mask"][i]
        assert torch.equal(perm[i][fixed], torch.arange(S)[fixed])  # robot, target, reference, padding stay
        assert sorted(perm[i].tolist()) == list(range(S))
    assert torch.equal(aug["slot_raw"][0], b["slot_raw"][0][:, perm[0]])
    # insertion into sample 1's first padding slot (4), from sample 0's distractors (3, 4, 5)
    assert aug["slot_valid"][1, 4] and not b["slot_valid"][1, 4]
    donor = [s for s in (3, 4, 5) if torch.equal(aug["slot_raw"][1, :, 4], b["slot_raw"][0, :, s])]
    assert len(donor) == 1
    pos = (b["token_type"][1] == TokenType.SLOT).nonzero().flatten().view(cfg.history, S)
    for t in range(cfg.history):
        r, j = pos[t, 0], pos[t, 4]
        am = aug["attn_mask"][1]  # the inserted slot is seen, and sees, exactly like the robot slot of its frame
        assert torch.equal(am[:, j], am[:, r]) and torch.equal(am[j, :], am[r, :])
        assert not b["attn_mask"][1, r, j] and am[r, j]
    alpha = torch.rand(2, 4, S).softmax(-1)
    aligned = align_to_original(alpha, perm)
    assert torch.equal(aligned[0][:, perm[0]], alpha[0])
