"""Trunk invariants (paper §3.3, App. C): OA key mask, address reset, gradient stop, SE(3) bias, HF parity."""

import dataclasses
import math

import pytest
import torch
from helpers_model import make_batch, random_pose

from oawam_lite.config import get_config, variant
from oawam_lite.sequence import build_sequence
from oawam_lite.trunk import Trunk, matrix_to_axis_angle, relative_se3, rot6d_to_matrix
from oawam_lite.vocab import TokenType, vocab_layout


def _setup(name="V0", se3=False, seed=0):
    cfg = dataclasses.replace(variant(get_config("debug"), name), se3_bias=se3)
    torch.manual_seed(seed)
    trunk = Trunk(cfg, vocab_layout(cfg).size).eval()
    b = make_batch(cfg, B=2, seed=seed)
    x = torch.randn(*b["input_ids"].shape, cfg.hidden)
    slot = b["token_type"] == TokenType.SLOT
    addr = torch.randn(*slot.shape, cfg.addr_dim)
    return cfg, trunk, b, x, slot, addr


def _run(trunk, b, x, slot, addr, **kw):
    geo = relative_se3(b["slot_pose"]) if trunk.cfg.se3_bias else None
    return trunk(x, b["position_ids"], b["attn_mask"], slot, addr, geo, return_internals=True, **kw)


def _perturb_content(cfg, x, slot):
    x2 = x.clone()
    x2[..., cfg.addr_dim:][slot] += torch.randn_like(x2[..., cfg.addr_dim:][slot])
    return x2


@pytest.mark.parametrize("se3", [False, True])
def test_slot_keys_ignore_content_at_every_layer_v0(se3):
    cfg, trunk, b, x, slot, addr = _setup("V0", se3)
    with torch.no_grad():
        _, a = _run(trunk, b, x, slot, addr)
        _, c = _run(trunk, b, _perturb_content(cfg, x, slot), slot, addr)
    for la, lc in zip(a["keys"], c["keys"], strict=True):  # (B, nh, L, hd)
        ka, kc = la.transpose(1, 2)[slot], lc.transpose(1, 2)[slot]
        assert (ka - kc).abs().max() <= 1e-6
    # ... while the content did change the slot rows' residual stream and the values
    assert not torch.allclose(a["states"][-1][slot], c["states"][-1][slot], atol=1e-3)


def test_slot_keys_change_with_content_without_mask_v1_and_drift_without_hook_v3():
    cfg, trunk, b, x, slot, addr = _setup("V1")
    with torch.no_grad():
        _, a = _run(trunk, b, x, slot, addr)
        _, c = _run(trunk, b, _perturb_content(cfg, x, slot), slot, addr)
    assert (a["keys"][0].transpose(1, 2)[slot] - c["keys"][0].transpose(1, 2)[slot]).abs().max() > 1e-2
    cfg, trunk, b, x, slot, addr = _setup("V3")  # mask on, hook off: layer 0 is clean, later layers drift
    with torch.no_grad():
        _, a = _run(trunk, b, x, slot, addr)
        _, c = _run(trunk, b, _perturb_content(cfg, x, slot), slot, addr)
    assert (a["keys"][0].transpose(1, 2)[slot] - c["keys"][0].transpose(1, 2)[slot]).abs().max() <= 1e-6
    assert (a["keys"][1].transpose(1, 2)[slot] - c["keys"][1].transpose(1, 2)[slot]).abs().max() > 1e-3


def _perturb_rows(x, slot):
    """Every coordinate of the slot rows moves, as a content change does through f_phi (the slot embedding's
    first addr_dim coordinates are a function of the content too until the trunk writes the address there)."""
    x2 = x.clone()
    x2[slot] += torch.randn_like(x2[slot])
    return x2


@pytest.mark.parametrize("name", ["V0", "V1", "V2", "V3"])
def test_layer0_keys_follow_the_key_mask_and_deeper_keys_the_hook(name):
    """Slot-row content changes in every coordinate: with the mask on, layer-0 keys read only the input's address
    slice, which the trunk sets to the address in every variant (V3 keeps the first layer's OA, App. I); deeper
    layers' keys stay address-only only with the per-layer hook (V0); without the mask (V1, V2) they move at once."""
    cfg, trunk, b, x, slot, addr = _setup(name)
    with torch.no_grad():
        _, a = _run(trunk, b, x, slot, addr)
        _, c = _run(trunk, b, _perturb_rows(x, slot), slot, addr)
    moved = [float((ka.transpose(1, 2)[slot] - kc.transpose(1, 2)[slot]).abs().max())
             for ka, kc in zip(a["keys"], c["keys"], strict=True)]
    if not cfg.key_mask:
        assert moved[0] > 1e-2, moved
    elif cfg.reset_hook:  # V0: address-only keys at every layer
        assert max(moved) <= 1e-6, moved
    else:  # V3: clean at layer 0, the drifted address slice reaches layer 1's keys
        assert moved[0] <= 1e-6 and moved[1] > 1e-3, moved


def test_mask_width_anneal_full_width_is_no_mask():
    cfg, trunk, b, x, slot, addr = _setup("V0")
    x2 = _perturb_content(cfg, x, slot)
    with torch.no_grad():
        ka = _run(trunk, b, x, slot, addr, mask_width=cfg.hidden)[1]["keys"][0].transpose(1, 2)[slot]
        kc = _run(trunk, b, x2, slot, addr, mask_width=cfg.hidden)[1]["keys"][0].transpose(1, 2)[slot]
    assert (ka - kc).abs().max() > 1e-2
    with pytest.raises(ValueError, match="mask_width"):
        _run(trunk, b, x, slot, addr, mask_width=cfg.addr_dim - 1)


def test_address_reset_after_every_block():
    cfg, trunk, b, x, slot, addr = _setup("V0", se3=True)
    with torch.no_grad():
        _, a = _run(trunk, b, x, slot, addr)
    assert len(a["states"]) == cfg.n_layers
    for s in a["states"]:
        assert torch.equal(s[..., :cfg.addr_dim][slot], addr[slot])
        assert not torch.equal(s[..., :cfg.addr_dim][~slot], addr[~slot])  # non-slot rows untouched
    for name in ("V2", "V3"):  # no hook: the address slice drifts after the first block
        cfg, trunk, b, x, slot, addr = _setup(name)
        with torch.no_grad():
            _, a = _run(trunk, b, x, slot, addr)
        assert not torch.allclose(a["states"][0][..., :cfg.addr_dim][slot], addr[slot])


def test_no_gradient_reaches_the_address_through_the_trunk():
    cfg, trunk, b, x, slot, addr = _setup("V0", se3=True)
    addr = addr.clone().requires_grad_(True)
    x = x.clone().requires_grad_(True)
    h, _ = _run(trunk, b, x, slot, addr)
    h.pow(2).sum().backward()
    assert addr.grad is None or addr.grad.abs().max() == 0
    assert x.grad[..., :cfg.addr_dim][slot].abs().max() == 0  # the reset also cuts the input's address coords
    assert x.grad[..., cfg.addr_dim:][slot].abs().max() > 0  # content flows
    for name in ("V1", "V2", "V3"):  # the input's address slice is the cached address in every variant
        cfg, trunk, b, x, slot, addr = _setup(name)
        x = x.clone().requires_grad_(True)
        _run(trunk, b, x, slot, addr)[0].pow(2).sum().backward()
        assert x.grad[..., :cfg.addr_dim][slot].abs().max() == 0, name
        assert x.grad[..., cfg.addr_dim:][slot].abs().max() > 0, name


def test_slot_rows_need_the_addresses_in_every_variant():
    for name in ("V0", "V2"):
        cfg, trunk, b, x, slot, addr = _setup(name)
        with pytest.raises(ValueError, match="addr_rows"):
            trunk(x, b["position_ids"], b["attn_mask"], slot, None)


def test_relative_se3_geometry():
    g = torch.Generator().manual_seed(0)
    pose = random_pose((2, 3, 4), g)
    G = relative_se3(pose)  # (B, T, S, S, 6)
    assert G.shape == (2, 3, 4, 4, 6)
    assert G.diagonal(dim1=2, dim2=3).abs().max() < 1e-3  # a slot relative to itself is the identity
    # an explicit rotation of 0.7 rad about z
    th = 0.7
    Rz = torch.tensor([[math.cos(th), -math.sin(th), 0], [math.sin(th), math.cos(th), 0], [0, 0, 1.0]])
    assert torch.allclose(matrix_to_axis_angle(Rz), torch.tensor([0, 0, th]), atol=1e-4)
    R = rot6d_to_matrix(torch.randn(5, 6, generator=g))
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand(5, 3, 3), atol=1e-5)
    perm = torch.tensor([0, 2, 3, 1])
    assert torch.allclose(relative_se3(pose[:, :, perm]), G[:, :, perm][:, :, :, perm], atol=1e-5)


def test_geometry_bias_touches_only_same_frame_slot_pairs():
    cfg, trunk, b, x, slot, addr = _setup("V0", se3=True)
    G = relative_se3(b["slot_pose"])
    B, T, S = G.shape[:3]
    Lq = slot.shape[1]
    pos = slot.nonzero()[:, 1].view(B, T, S)
    flat = (pos[..., :, None] * Lq + pos[..., None, :]).reshape(B, -1)
    bias = trunk.geo_bias[0](G, flat, Lq)  # (B, nh, L, L)
    allowed = torch.zeros(B, Lq, Lq, dtype=torch.bool)
    for t in range(T):
        for bb in range(B):
            allowed[bb, pos[bb, t][:, None], pos[bb, t][None, :]] = True
    assert bias.abs()[:, :, ~allowed[0]].max() == 0
    assert bias.abs()[0][:, allowed[0]].min() > 0


def test_parity_with_transformers_chameleon():
    """OA off and slots absent: the kit's trunk + lm_head equal a tiny random HF Chameleon given the same weights."""
    from transformers import ChameleonConfig, ChameleonForConditionalGeneration

    cfg = dataclasses.replace(variant(get_config("debug"), "holistic"), se3_bias=False)
    V = vocab_layout(cfg).size
    hf_cfg = ChameleonConfig(vocab_size=V, hidden_size=cfg.hidden, intermediate_size=cfg.ffn,
                             num_hidden_layers=cfg.n_layers, num_attention_heads=cfg.n_heads,
                             num_key_value_heads=cfg.n_heads, max_position_embeddings=cfg.max_positions,
                             rms_norm_eps=cfg.rms_eps, vocabulary_map={"<image>": V - 1},
                             vq_config=dict(embed_dim=8, num_embeddings=16, base_channels=32, channel_multiplier=[1],
                                            num_res_blocks=1, latent_channels=8, resolution=16),
                             attn_implementation="sdpa")
    torch.manual_seed(0)
    hf = ChameleonForConditionalGeneration(hf_cfg).eval()
    with torch.no_grad():  # HF initialises q/k norms to ones/zeros: randomise them so the test sees them
        for n, p in hf.named_parameters():
            if "norm" in n:
                p.add_(0.1 * torch.randn_like(p))
    from oawam_lite.model import OAWAM

    m = OAWAM(cfg).eval()
    left = m.load_chameleon(hf.state_dict())
    assert left == []
    b = make_batch(cfg, B=2)
    ids = b["input_ids"]
    Lq = ids.shape[1]
    causal = torch.tril(torch.ones(Lq, Lq, dtype=torch.bool))[None].expand(2, Lq, Lq)
    pos = torch.arange(Lq)[None].expand(2, Lq)
    with torch.no_grad():
        ref = hf(input_ids=ids, position_ids=pos).logits
        ours = m.lm_head(m.trunk(m.trunk.embed_tokens(ids), pos, causal))
    assert torch.allclose(ours, ref, atol=1e-5, rtol=1e-4), (ours - ref).abs().max()


def test_bad_attn_mask_is_named():
    cfg, trunk, b, x, slot, addr = _setup("V0")
    with pytest.raises(ValueError, match="attn_mask"):
        trunk(x, b["position_ids"], b["attn_mask"].float(), slot, addr)


def test_sequence_and_model_agree_on_slot_rows():
    cfg = get_config("debug")
    vl = vocab_layout(cfg)
    valid = torch.ones(1, cfg.n_slots, dtype=torch.bool)
    seq = build_sequence(cfg, torch.full((1, cfg.text_max_len), vl.text_start), torch.zeros(1, 7),
                         torch.zeros(1, cfg.history, cfg.n_codes, dtype=torch.long),
                         torch.zeros(1, cfg.history - 1, 7), slot_valid=valid)
    assert torch.equal(seq["token_type"] == TokenType.SLOT, seq["input_ids"] == vl.slot)
