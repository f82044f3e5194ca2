"""Tests of the App. C sequence: template, token types, shared slot positions, the four mask rules."""

import doctest

import pytest
import torch

import oawam_lite.sequence as seq
from oawam_lite.config import get_config, variant
from oawam_lite.sequence import (
    ACTION,
    QUERY,
    WORLD,
    build_sequence,
    discretize,
    make_attn_mask,
    position_ids,
    scatter_slots,
    sequence_layout,
    undiscretize,
)
from oawam_lite.vocab import TokenType, vocab_layout


def _inputs(cfg, B=2, n_valid=(3, 1), seed=0):
    g = torch.Generator().manual_seed(seed)
    vl = vocab_layout(cfg)
    T, K, S = cfg.history, cfg.n_codes, cfg.n_slots
    text = torch.randint(vl.text_start, vl.text_start + vl.n_text, (B, cfg.text_max_len), generator=g)
    text[:, 5:] = vl.pad  # five real words
    state = torch.rand(B, 7, generator=g) * 2 - 1
    codes = torch.randint(0, cfg.vq_codebook, (B, T, K), generator=g)
    acts = torch.rand(B, T - 1, 7, generator=g) * 2 - 1
    valid = torch.zeros(B, S, dtype=torch.bool)
    for b, n in enumerate(n_valid):
        valid[b, : n + 1] = True  # robot + n objects
    return text, state, codes, acts, valid


@pytest.fixture(scope="module")
def debug():
    cfg = get_config("debug")
    text, state, codes, acts, valid = _inputs(cfg)
    out = build_sequence(cfg, text, state, codes, acts, valid)
    return cfg, sequence_layout(cfg), out, valid


def test_docstring_worked_example():
    assert doctest.testmod(seq).failed == 0


def test_discretize_round_trip_within_one_bin():
    x = torch.linspace(-1, 1, 20001)
    idx = discretize(x, 256)
    assert idx.min() == 0 and idx.max() == 255
    err = (undiscretize(idx, 256) - x).abs().max().item()
    assert err <= 1 / 256 + 1e-6  # half a bin (bin width 2/256)
    assert torch.equal(discretize(undiscretize(torch.arange(256)), 256), torch.arange(256))
    assert discretize(torch.tensor([-5.0, 5.0])).tolist() == [0, 255]  # clipped
    with pytest.raises(ValueError, match="NaN"):
        discretize(torch.tensor([0.0, float("nan")]))
    with pytest.raises(ValueError, match="bin index"):
        undiscretize(torch.tensor([256]))


def test_paper_sequence_length_about_1200():
    cfg = get_config("paper")
    lay = sequence_layout(cfg)
    assert cfg.history == 4 and cfg.n_slots == 17 and cfg.n_codes == 256
    print(f"\npaper preset: T=4, 17 slots, 256 codes -> L = {lay.length} tokens; {lay.counts()}")
    assert 1100 <= lay.length <= 1300 and lay.length <= cfg.max_positions
    c = lay.counts()
    assert c["VQ"] == 4 * 256 and c["SLOT"] == 4 * 17 and c["ACTION"] == 3 * 7 and c["STATE"] == 7
    assert c["SPECIAL"] == 1 + 4 * 4 + 1  # BOS, (F_BOS S_BOS S_EOS F_EOS) x T, ACT_Q


def test_template_order_and_ids(debug):
    cfg, lay, out, _ = debug
    vl = vocab_layout(cfg)
    ids, tt = out["input_ids"][0], out["token_type"][0]
    assert ids[0] == vl.bos and ids[-1] == vl.act_q and lay.act_q_pos == lay.length - 1
    f0 = lay.frame_start[0].item()
    assert ids[f0] == vl.f_bos and ids[f0 + 1 + cfg.n_codes] == vl.s_bos
    assert ids[lay.slot_pos[0, -1] + 1] == vl.s_eos
    for ttype, rng in [(TokenType.VQ, vl.vq_range), (TokenType.STATE, vl.state_range),
                       (TokenType.ACTION, vl.action_range)]:
        sel = ids[tt == ttype]
        assert ((sel >= rng.start) & (sel < rng.stop)).all()
    assert (ids[tt == TokenType.SLOT] == vl.slot).all()
    # past actions only for t < T-1: the last frame group holds no action token
    last = lay.group == cfg.history - 1
    assert not (tt[last] == TokenType.ACTION).any()
    assert (tt[lay.group == 0] == TokenType.ACTION).sum() == 7


def _m(out, b=0):
    return out["attn_mask"][b]


def test_rule_i_block_causal_across_frames(debug):
    cfg, lay, out, valid = debug
    m = _m(out)
    g = lay.group
    for t in range(cfg.history):
        rows = torch.nonzero(g == t).flatten()
        future = torch.nonzero((g > t) & (g < cfg.history)).flatten()
        past = torch.nonzero((g < t) & out["attn_mask"][0].diagonal().bool()).flatten()
        assert not m[rows][:, future].any()  # no future group
        keyok = m[lay.act_q_pos]  # valid keys = what ACT_Q sees
        past_valid = past[keyok[past]]
        assert m[rows][:, past_valid].all()  # every valid token of earlier groups and the prefix


def test_rule_ii_slots_bidirectional_within_frame(debug):
    cfg, lay, out, valid = debug
    m = _m(out)
    n = int(valid[0].sum())
    for t in range(cfg.history):
        s = lay.slot_pos[t, :n]
        assert m[s][:, s].all()  # both directions among valid slots
        vq = lay.vq_pos[t]
        assert m[s][:, vq].all() and m[vq][:, s].all()  # world side is one bidirectional block
    # across frames slots are one way only
    assert m[lay.slot_pos[1, :n]][:, lay.slot_pos[0, :n]].all()
    assert not m[lay.slot_pos[0, :n]][:, lay.slot_pos[1, :n]].any()


def test_rule_iii_world_never_sees_own_frame_actions(debug):
    cfg, lay, out, valid = debug
    m = _m(out)
    n = int(valid[0].sum())
    for t in range(cfg.history - 1):
        acts = lay.action_pos[t]
        world = torch.cat([lay.vq_pos[t], lay.slot_pos[t, :n]])
        assert not m[world][:, acts].any()
        assert m[acts][:, world].all()
        feos = acts[-1] + 1
        assert not m[world][:, feos].any() and m[feos, world].all()
    assert (lay.side[lay.token_type == TokenType.ACTION] == ACTION).all()
    assert (lay.side[lay.token_type == TokenType.SLOT] == WORLD).all()


def test_rule_iv_act_q_sees_all_valid(debug):
    cfg, lay, out, valid = debug
    for b in range(2):
        m = _m(out, b)
        row = m[lay.act_q_pos]
        n = int(valid[b].sum())
        pad_slots = lay.slot_pos[:, n:].flatten()
        pad_text = lay.text_pos[5:]
        blocked = torch.zeros(lay.length, dtype=torch.bool)
        blocked[pad_slots] = True
        blocked[pad_text] = True
        assert torch.equal(row, ~blocked)
    assert lay.side[lay.act_q_pos] == QUERY


def test_padded_slots_and_text_never_attended_but_rows_see_themselves(debug):
    cfg, lay, out, valid = debug
    for b in range(2):
        m = _m(out, b)
        assert m.diagonal().all()
        n = int(valid[b].sum())
        for col in torch.cat([lay.slot_pos[:, n:].flatten(), lay.text_pos[5:]]).tolist():
            others = torch.ones(lay.length, dtype=torch.bool)
            others[col] = False
            assert not m[others, col].any()
    # sample 1 has fewer valid slots than sample 0: masks differ only there
    assert not torch.equal(out["attn_mask"][0], out["attn_mask"][1])


def test_positions_shared_by_slots_of_a_frame(debug):
    cfg, lay, out, _ = debug
    pos = out["position_ids"][0]
    for t in range(cfg.history):
        assert (pos[lay.slot_pos[t]] == lay.frame_start[t]).all()
    not_slot = lay.token_type != TokenType.SLOT
    assert torch.equal(pos[not_slot], torch.arange(lay.length)[not_slot])  # sequential elsewhere
    assert torch.equal(position_ids(lay), pos)


def test_mask_permutation_equivariant_over_object_slots(debug):
    cfg, lay, _, _ = debug
    text, state, codes, acts, valid = _inputs(cfg, B=1, n_valid=(3,))
    m = build_sequence(cfg, text, state, codes, acts, valid)["attn_mask"][0]
    perm = torch.tensor([0, 3, 1, 2] + list(range(4, cfg.n_slots)))  # permute valid object slots
    P = torch.arange(lay.length)
    for t in range(cfg.history):
        P[lay.slot_pos[t]] = lay.slot_pos[t][perm]
    assert torch.equal(m[P][:, P], m)


def test_holistic_layout_has_no_slot_block():
    cfg = variant(get_config("debug"), "holistic")
    lay = sequence_layout(cfg)
    c = lay.counts()
    assert c["SLOT"] == 0 and c["SPECIAL"] == 1 + 2 * cfg.history + 1
    text, state, codes, acts, _ = _inputs(cfg)
    out = build_sequence(cfg, text, state, codes, acts, None)
    vl = vocab_layout(cfg)
    assert not (out["input_ids"] == vl.s_bos).any() and out["attn_mask"].shape == (2, lay.length, lay.length)
    assert lay.length == sequence_length_without_slots(get_config("debug"))


def sequence_length_without_slots(cfg):
    return sequence_layout(cfg).length - cfg.history * (cfg.n_slots + 2)


def test_bad_input_errors():
    cfg = get_config("debug")
    text, state, codes, acts, valid = _inputs(cfg)
    with pytest.raises(ValueError, match="vq_codes"):
        build_sequence(cfg, text, state, codes[:, :, :-1], acts, valid)
    with pytest.raises(ValueError, match="vq_codes"):
        build_sequence(cfg, text, state, codes + cfg.vq_codebook, acts, valid)
    bad = valid.clone()
    bad[0, 0] = False
    with pytest.raises(ValueError, match="robot"):
        build_sequence(cfg, text, state, codes, acts, bad)
    with pytest.raises(ValueError, match="text_ids"):
        build_sequence(cfg, text * 0 + 1, state, codes, acts, valid)
    with pytest.raises(ValueError, match="NaN"):
        build_sequence(cfg, text, state * float("nan"), codes, acts, valid)


def test_scatter_slots_writes_frame_slot_order(debug):
    cfg, lay, out, _ = debug
    vl = vocab_layout(cfg)
    B, L, D = 2, lay.length, 3
    emb = torch.zeros(B, L, D)
    slots = torch.arange(B * cfg.history * cfg.n_slots * D, dtype=torch.float).reshape(B, cfg.history, cfg.n_slots, D)
    e = scatter_slots(emb, out["input_ids"], slots, vl.slot)
    assert torch.equal(e[1, lay.slot_pos[2, 3]], slots[1, 2, 3])
    assert (e[:, lay.token_type != TokenType.SLOT] == 0).all()
    with pytest.raises(ValueError, match="placeholders"):
        scatter_slots(emb, out["input_ids"], slots[:, :2], vl.slot)


def test_make_attn_mask_without_batch():
    g = torch.tensor([-1, 0, 0, 1])
    s = torch.tensor([0, 1, 2, 3])
    m = make_attn_mask(g, s)
    assert m.shape == (4, 4) and m[3].all() and not m[1, 2] and m[2, 1]
