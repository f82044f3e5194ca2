"""OAWAM end to end on a tiny fake batch: contract, equivariance, gradient routes, holistic baseline."""

import dataclasses

import pytest
import torch
from helpers_model import make_batch, permute_slots

from oawam_lite.config import get_config, variant
from oawam_lite.losses import loss_weights
from oawam_lite.model import OAWAM
from oawam_lite.vocab import TokenType


def _model(name="V0", **kw):
    cfg = dataclasses.replace(variant(get_config("debug"), name), **kw)
    torch.manual_seed(0)
    return cfg, OAWAM(cfg)


def test_forward_follows_the_contract():
    cfg, m = _model()
    b = make_batch(cfg, B=3)
    out, losses = m(b, step=60, total_steps=100)
    B, T, S = 3, cfg.history, cfg.n_slots
    assert out["hidden"].shape == (B, b["input_ids"].shape[1], cfg.hidden)
    assert out["act_q"].shape == (B, cfg.hidden)
    assert out["world_cnt"].shape == (B, T, S, cfg.cnt_dim) and out["world_pose"].shape == (B, T, S, 9)
    assert out["alpha"].shape == (B, cfg.n_roles, S) and out["addr"].shape == (B, S, cfg.addr_dim)
    assert set(losses) == {"act", "world", "vq", "compose", "role", "total"}
    w = loss_weights(cfg, 60, 100)
    assert w["compose"] > 0 and w["role"] == 0
    assert losses["compose"] > 0  # the insertion changes the scene: the invariance loss is not trivially zero
    expect = sum(w[k] * losses[k] for k in w)
    assert torch.allclose(losses["total"], expect)
    losses["total"].backward()
    assert m.action_head.W_c.weight.grad.abs().sum() > 0 and m.world_head.content[1].weight.grad.abs().sum() > 0
    a = m.sample_actions(b)
    assert a.shape == (B, cfg.chunk, 7) and torch.isfinite(a).all()


@pytest.mark.parametrize("name", ["V0", "V1"])
def test_permuting_object_slots_permutes_slot_outputs_and_leaves_the_action_unchanged(name):
    cfg, m = _model(name)
    m.eval()
    b = make_batch(cfg, B=2, n_objects=[5, 4])
    perm = torch.tensor([0, 3, 1, 5, 2, 4])  # robot slot 0 stays
    bp = permute_slots(cfg, b, perm)
    with torch.no_grad():
        o, op = m.encode(b), m.encode(bp)
    assert torch.allclose(op["h_slots"], o["h_slots"][:, :, perm], atol=1e-5)
    assert torch.allclose(op["world_cnt"], o["world_cnt"][:, :, perm], atol=1e-5)
    assert torch.allclose(op["alpha"], o["alpha"][:, :, perm], atol=1e-5)
    assert torch.allclose(op["act_q"], o["act_q"], atol=1e-5)
    a = m.sample_actions(b, generator=torch.Generator().manual_seed(1))
    ap = m.sample_actions(bp, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(a, ap, atol=1e-5)


def test_addresses_get_gradient_only_through_the_input_embedding():
    cfg, m = _model()
    b = make_batch(cfg, B=2)
    _, losses = m(b, step=0, total_steps=10)
    losses["total"].backward()
    assert m.slots.f_addr[0].weight.grad.abs().sum() > 0  # f_addr learns, via f_phi at the input layer
    addr = m.compute_addresses(b).detach().requires_grad_(True)
    b = dict(b, slot_addr=addr)
    g_in = torch.autograd.grad(m.encode(b)["h_slots"].sum(), addr)[0]
    assert g_in.abs().sum() > 0
    with torch.no_grad():
        m.slots.adapter[0].weight.zero_()  # f_phi's LayerNorm gain = 0: the input embedding no longer sees addr
        m.slots.adapter[0].bias.normal_()
    out = m.encode(b)
    g_cut = torch.autograd.grad(out["h_slots"].sum(), addr, allow_unused=True)[0]
    assert g_cut is None or g_cut.abs().max() == 0  # the reset writes addr at every layer but passes no gradient
    with torch.no_grad():
        other = m.encode(dict(b, slot_addr=addr + 1.0))["h_slots"]
    assert not torch.allclose(other, out["h_slots"])  # ...while its values do route through the trunk


def _slot_keys(m, b):
    """Each layer's keys (B, nh, L, hd) of one encode, read by forward hooks on the attention modules."""
    keys = []
    hooks = [layer.self_attn.register_forward_hook(lambda mod, inp, out: keys.append(out[1]))
             for layer in m.trunk.layers]
    try:
        with torch.no_grad():
            m.encode(b)
    finally:
        for h in hooks:
            h.remove()
    return keys


@pytest.mark.parametrize("name", ["V0", "V3"])
def test_slot_keys_read_the_address_at_layer0_in_v3_and_at_every_layer_in_v0(name):
    """Through the slot encoder: new slot content (slot_raw -> f_cnt -> f_phi, every coordinate of the slot
    embedding), same addresses. V3 (mask on, hook off) keeps layer-0 slot keys address-only (App. I); V0 every layer."""
    cfg, m = _model(name)
    m.eval()
    b = make_batch(cfg, B=2)
    b = dict(b, slot_addr=m.compute_addresses(b).detach())
    b2 = dict(b, slot_raw=b["slot_raw"] + torch.randn_like(b["slot_raw"]))
    slot = b["token_type"] == TokenType.SLOT
    moved = [float((ka.transpose(1, 2)[slot] - kc.transpose(1, 2)[slot]).abs().max())
             for ka, kc in zip(_slot_keys(m, b), _slot_keys(m, b2), strict=True)]
    if name == "V0":
        assert max(moved) <= 1e-5, moved
    else:
        assert moved[0] <= 1e-5 and moved[1] > 1e-4, moved


def test_slot_addr_override_is_used():
    cfg, m = _model()
    m.eval()
    b = make_batch(cfg, B=2)
    addr = m.compute_addresses(b)
    swapped = addr.clone()
    swapped[:, [1, 2]] = addr[:, [2, 1]]  # swap binding of target and reference
    with torch.no_grad():
        o = m.encode(dict(b, slot_addr=swapped))
    assert torch.equal(o["addr"], swapped)
    with torch.no_grad():
        o0 = m.encode(b)
    assert not torch.allclose(o["h_slots"][:, :, 1], o0["h_slots"][:, :, 1], atol=1e-4)
    assert not torch.allclose(o["act_q"], o0["act_q"], atol=1e-6)  # a swapped binding reaches the action query


def test_holistic_baseline_has_no_slot_stream():
    cfg, m = _model("holistic")
    assert m.slots is None and m.world_head is None and m.role_attn is None
    b = make_batch(cfg, B=2)
    assert not (b["token_type"] == TokenType.SLOT).any()
    out, losses = m(b, step=10, total_steps=100)
    assert "alpha" not in out and losses["world"] == 0 and losses["compose"] == 0
    assert losses["total"] > 0
    assert m.sample_actions(b).shape == (2, cfg.chunk, 7)
    cfg0, _ = _model()
    with pytest.raises(ValueError, match="holistic"):
        m.encode(make_batch(cfg0, B=2))


def test_mean_pool_variant_and_stage0_anneal_run():
    cfg, m = _model("mean-pool")
    b = make_batch(cfg, B=2)
    _, losses = m(b, step=1, total_steps=4)
    assert torch.isfinite(losses["total"])
    cfg0, m0 = _model(stage=0)
    _, l0 = m0(make_batch(cfg0, B=2), step=0, total_steps=4)
    assert l0["vq"] > 0 and l0["world"] > 0
    assert torch.allclose(l0["total"], 0.04 * l0["vq"] + 1.0 * l0["world"])


def test_missing_key_is_named_and_a_few_steps_reduce_the_loss():
    cfg, m = _model()
    b = make_batch(cfg, B=2)
    with pytest.raises(KeyError, match="slot_raw"):
        m({k: v for k, v in b.items() if k != "slot_raw"})
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    torch.manual_seed(0)
    first = None
    for i in range(15):
        _, losses = m(b, step=i, total_steps=100)
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
        first = first if first is not None else losses["total"].item()
    assert losses["total"].item() < 0.7 * first


def test_window_frame_time_reads_only_the_spacing_of_the_frames():
    """frame_time='window': pi^t encodes a frame's place in the history window, so the same frames at other
    episode steps give the same action query; the default ('episode') encodes the episode step itself."""
    for mode, same in (("window", True), ("episode", False)):
        cfg, m = _model(frame_time=mode)
        m.eval()
        b = make_batch(cfg, B=2)
        b["frame_index"] = torch.tensor([[5, 6, 7, 8], [0, 0, 1, 2]])[:, -cfg.history:]
        shifted = dict(b, frame_index=b["frame_index"] + 40)
        with torch.no_grad():
            o, os_ = m.encode(b), m.encode(shifted)
        assert torch.allclose(o["act_q"], os_["act_q"], atol=1e-6) == same, mode


def test_without_past_action_tokens_the_sequence_ignores_past_actions():
    from oawam_lite.sequence import build_sequence

    for on in (True, False):
        cfg = dataclasses.replace(get_config("debug"), past_action_tokens=on)
        b = make_batch(cfg, B=1)
        g = torch.Generator().manual_seed(3)
        args = (torch.full((1, cfg.text_max_len), 0), torch.zeros(1, cfg.state_dim),
                torch.zeros(1, cfg.history, cfg.n_codes, dtype=torch.long))
        a1 = torch.rand(1, cfg.history - 1, cfg.action_dim, generator=g) * 2 - 1
        ids1 = build_sequence(cfg, *args, a1, slot_valid=b["slot_valid"])["input_ids"]
        ids2 = build_sequence(cfg, *args, -a1, slot_valid=b["slot_valid"])["input_ids"]
        assert torch.equal(ids1, ids2) == (not on), on
