"""Six token paths to one sequence (paper §3.2, App. B "Six-path tokenization", App. C "Sequence template").

The template of App. C, for T history frames::

    [BOS; text; state; [F_BOS; VQ; S_BOS; slots; S_EOS; past actions; F_EOS] x T; ACT_Q]

- text (path T2): `cfg.text_max_len` ids from the text tokenizer, right-padded with PAD;
- state (path S): 7 proprioception tokens, 256 uniform bins each on [-1, 1];
- VQ (path I-A): the K = vq_grid**2 codes of the frame;
- slots (path I-B): S = N_max + 1 `<slot>` placeholders whose embeddings the model writes in with
  `masked_scatter` (:func:`scatter_slots`); padded slots keep their rows and are masked;
- past actions (path A-d): the 7 discretized actions executed after frame t, only for t < T-1
  (the action after the last frame is the one being predicted);
- ACT_Q: the learnable action query read by the action head.
The Qwen3-VL noun phrases (path T1) never enter the sequence.

The holistic baseline (`cfg.use_slots=False`) drops S_BOS, slots and S_EOS.

Also here: the token-type tensor (App. C), position ids in which all slots of a frame share one
RoPE position (App. C "Frame-internal positional sharing"), the boolean attention mask with the
four rules of App. C "Attention mask schema", and the 256-bin discretization of App. B.

Dimension letters: B batch, T history frames, S slots, K VQ codes per frame, L sequence length,
D trunk width.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .config import Config
from .vocab import TokenType, VocabLayout, vocab_layout

# ---- the attention "side" of each token (used only by the mask builder) ------------------------
PREFIX = 0  # BOS, text, state: causal among themselves, seen by everything after
WORLD = 1  # F_BOS, VQ, S_BOS, slots, S_EOS of a frame group: bidirectional within the group
ACTION = 2  # past actions and F_EOS of a frame group: see the whole group; the world side never sees them
QUERY = 3  # ACT_Q: sees all


# ---- path S and path A-d: uniform 256-bin discretization --------------------------------------
def discretize(x: torch.Tensor, n_bins: int = 256) -> torch.Tensor:
    """Uniform bins on [-1, 1] (App. B): value -> bin index in [0, n_bins). Values outside are clipped.

    NaN raises, since a NaN would silently land in bin 0.
    """
    x = torch.as_tensor(x, dtype=torch.float32)
    if torch.isnan(x).any():
        raise ValueError("discretize: input contains NaN")
    idx = torch.floor((x.clamp(-1.0, 1.0) + 1.0) * 0.5 * n_bins).long()
    return idx.clamp_(0, n_bins - 1)


def undiscretize(idx: torch.Tensor, n_bins: int = 256) -> torch.Tensor:
    """Bin index -> bin centre in [-1, 1]; |undiscretize(discretize(x)) - x| <= 1 / n_bins for x in [-1, 1]."""
    idx = torch.as_tensor(idx).long()
    if (idx < 0).any() or (idx >= n_bins).any():
        raise ValueError(f"undiscretize: bin index outside [0, {n_bins})")
    return -1.0 + (idx.float() + 0.5) * (2.0 / n_bins)


# ---- the template -------------------------------------------------------------------------------
@dataclass(frozen=True)
class SequenceLayout:
    """Where each path sits in the sequence of one preset. The layout is the same for every sample:
    text is padded to a fixed length and padded slots keep their rows, so only masks differ."""

    token_type: torch.Tensor  # (L,) long, TokenType
    group: torch.Tensor  # (L,) long: -1 prefix, t in [0, T) frame group, T for ACT_Q
    side: torch.Tensor  # (L,) long: PREFIX, WORLD, ACTION or QUERY
    slot_index: torch.Tensor  # (L,) long: slot k at slot rows, -1 elsewhere
    text_pos: torch.Tensor  # (Lt,) positions of the text tokens
    state_pos: torch.Tensor  # (7,)
    vq_pos: torch.Tensor  # (T, K)
    slot_pos: torch.Tensor  # (T, S), empty (T, 0) when use_slots is False
    action_pos: torch.Tensor  # (T-1, 7) past-action tokens of frames 0..T-2
    frame_start: torch.Tensor  # (T,) position of each F_BOS (the shared RoPE position of its slots)
    act_q_pos: int
    length: int  # L

    def counts(self) -> dict[str, int]:
        """Tokens per type, e.g. {'TEXT': 38, 'VQ': 1024, ...}."""
        return {t.name: int((self.token_type == t).sum()) for t in TokenType}


def sequence_layout(cfg: Config) -> SequenceLayout:
    """Lay out the App. C template for `cfg` (T = cfg.history, S = cfg.n_slots, K = cfg.n_codes)."""
    T, K, S, Lt = cfg.history, cfg.n_codes, cfg.n_slots, cfg.text_max_len
    n_state, n_act = cfg.state_dim, cfg.action_dim
    types: list[int] = []
    groups: list[int] = []
    sides: list[int] = []
    slot_idx: list[int] = []

    def push(n: int, ttype: TokenType, group: int, side: int, slot: int | None = None) -> list[int]:
        start = len(types)
        types.extend([int(ttype)] * n)
        groups.extend([group] * n)
        sides.extend([side] * n)
        slot_idx.extend(list(range(n)) if slot is not None else [-1] * n)
        return list(range(start, start + n))

    push(1, TokenType.SPECIAL, -1, PREFIX)  # BOS
    text_pos = push(Lt, TokenType.TEXT, -1, PREFIX)
    state_pos = push(n_state, TokenType.STATE, -1, PREFIX)
    vq_pos, slot_pos, action_pos, frame_start = [], [], [], []
    for t in range(T):
        frame_start += push(1, TokenType.SPECIAL, t, WORLD)  # F_BOS
        vq_pos.append(push(K, TokenType.VQ, t, WORLD))
        if cfg.use_slots:
            push(1, TokenType.SPECIAL, t, WORLD)  # S_BOS
            slot_pos.append(push(S, TokenType.SLOT, t, WORLD, slot=0))
            push(1, TokenType.SPECIAL, t, WORLD)  # S_EOS
        else:
            slot_pos.append([])
        if t < T - 1:
            action_pos.append(push(n_act, TokenType.ACTION, t, ACTION))
        push(1, TokenType.SPECIAL, t, ACTION)  # F_EOS
    (act_q,) = push(1, TokenType.SPECIAL, T, QUERY)
    long = torch.long
    return SequenceLayout(
        token_type=torch.tensor(types, dtype=long), group=torch.tensor(groups, dtype=long),
        side=torch.tensor(sides, dtype=long), slot_index=torch.tensor(slot_idx, dtype=long),
        text_pos=torch.tensor(text_pos, dtype=long), state_pos=torch.tensor(state_pos, dtype=long),
        vq_pos=torch.tensor(vq_pos, dtype=long).reshape(T, K),
        slot_pos=torch.tensor(slot_pos, dtype=long).reshape(T, S if cfg.use_slots else 0),
        action_pos=torch.tensor(action_pos, dtype=long).reshape(max(T - 1, 0), n_act),
        frame_start=torch.tensor(frame_start, dtype=long), act_q_pos=act_q, length=len(types))


def sequence_length(cfg: Config) -> int:
    """L for `cfg`: 1 + Lt + 7 + T*(1 + K + [S + 2] + 1) + 7*(T-1) + 1 (paper: T=4, S=17, K=256 -> 1176)."""
    return sequence_layout(cfg).length


# ---- position ids -------------------------------------------------------------------------------
def position_ids(layout: SequenceLayout) -> torch.Tensor:
    """(L,) sequential positions, except that every slot of frame t takes the position of its
    frame group's start (F_BOS), so permuting slots within a frame leaves RoPE unchanged."""
    pos = torch.arange(layout.length)
    if layout.slot_pos.numel():
        pos[layout.slot_pos] = layout.frame_start[:, None].expand_as(layout.slot_pos)
    return pos


# ---- attention mask -----------------------------------------------------------------------------
def make_attn_mask(group: torch.Tensor, side: torch.Tensor, key_valid: torch.Tensor | None = None) -> torch.Tensor:
    """Boolean attention mask, True = row (query) i may attend column (key) j.

    Inputs are per-token arrays: `group` (L,) (-1 prefix, t frame group, T for ACT_Q), `side` (L,)
    (PREFIX=0, WORLD=1, ACTION=2, QUERY=3) and `key_valid` (B, L) (False for padded slots and padded
    text: never attended to). Returns (B, L, L) (or (L, L) when key_valid is None). The rules of
    App. C, in order:

    (i)   block-causal across frame groups: a token of group t sees every token of groups < t (and
          the prefix), none of groups > t; the prefix (BOS, text, state) is causal;
    (ii)  within a frame group the world side (F_BOS, VQ, S_BOS, slots, S_EOS) is bidirectional, so
          all slots of a frame see each other;
    (iii) slot/VQ -> action one way within a frame group: the action side (past actions, F_EOS)
          sees the whole group, the world side never sees the action side;
    (iv)  ACT_Q sees all;
    then padded columns are removed, and every row keeps its own diagonal entry (so no row of the
    float mask is all -inf).

    Worked example: prefix of two tokens (p), then two frame groups, each of a VQ code (v), two
    slots (s, the second one padded: x) and one past action (a), then ACT_Q (q). Rows are queries.

    >>> g = torch.tensor([-1, -1, 0, 0, 0, 0, 1, 1, 1, 1, 2])
    >>> sd = torch.tensor([0, 0, 1, 1, 1, 2, 1, 1, 1, 2, 3])
    >>> ok = torch.tensor([[1, 1, 1, 1, 0, 1, 1, 1, 0, 1, 1]]).bool()
    >>> print(mask_to_str(make_attn_mask(g, sd, ok)[0], "ppvsxavsxaq"))
        p p v s x a v s x a q
      p 1 . . . . . . . . . .
      p 1 1 . . . . . . . . .
      v 1 1 1 1 . . . . . . .
      s 1 1 1 1 . . . . . . .
      x 1 1 1 1 1 . . . . . .
      a 1 1 1 1 . 1 . . . . .
      v 1 1 1 1 . 1 1 1 . . .
      s 1 1 1 1 . 1 1 1 . . .
      x 1 1 1 1 . 1 1 1 1 . .
      a 1 1 1 1 . 1 1 1 . 1 .
      q 1 1 1 1 . 1 1 1 . 1 1

    Read it as: the slot of frame 0 (row 4) sees the VQ code of its frame and the later slot of its
    frame (ii) but not the frame's action (iii); frame 1 sees all of frame 0 (i); no one sees the
    padded slot x except itself; ACT_Q sees everything valid (iv).
    """
    L = group.shape[0]
    gi, gj = group[:, None], group[None, :]  # (L, 1), (1, L)
    si, sj = side[:, None], side[None, :]
    idx = torch.arange(L)
    causal = idx[None, :] <= idx[:, None]
    m = gj < gi  # (i) earlier groups (the prefix has group -1: seen by every frame)
    m = m | ((gi == -1) & (gj == -1) & causal)  # (i) the prefix is causal
    same = (gi == gj) & (gi >= 0)
    m = m | (same & (sj == WORLD))  # (ii) world side of the own group, bidirectional
    m = m | (same & (si == ACTION) & (sj == ACTION))  # (iii) only the action side sees actions
    m = m | (si == QUERY)  # (iv) ACT_Q sees all
    eye = torch.eye(L, dtype=torch.bool)
    if key_valid is None:
        return m | eye
    key_valid = key_valid.bool()
    return (m[None] & key_valid[:, None, :]) | eye[None]  # (B, L, L)


def mask_to_str(mask: torch.Tensor, labels: str) -> str:
    """A small (L, L) boolean mask as text: '1' allowed, '.' blocked; `labels` names rows and columns."""
    rows = ["    " + " ".join(labels)]
    for i, lab in enumerate(labels):
        rows.append(f"  {lab} " + " ".join("1" if bool(v) else "." for v in mask[i]))
    return "\n".join(rows)


def float_mask(mask: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Boolean mask -> additive mask for `scaled_dot_product_attention` (0 allowed, finfo.min blocked)."""
    return torch.zeros(mask.shape, dtype=dtype).masked_fill_(~mask, torch.finfo(dtype).min)


# ---- the whole sequence -------------------------------------------------------------------------
def _check_shape(name: str, x: torch.Tensor, shape: tuple) -> None:
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"build_sequence: '{name}' has shape {tuple(x.shape)}, expected {tuple(shape)}")


def build_sequence(cfg: Config, text_ids: torch.Tensor, state: torch.Tensor, vq_codes: torch.Tensor,
                   past_actions: torch.Tensor, slot_valid: torch.Tensor | None = None,
                   layout: SequenceLayout | None = None) -> dict[str, torch.Tensor]:
    """The four sequence tensors of the batch contract (`docs/interfaces.md`).

    text_ids      (B, Lt) long: ids already in `vocab_layout(cfg).text_range`, PAD (0) for padding
    state         (B, 7) float in [-1, 1]: normalized proprioception (discretized here, path S)
    vq_codes      (B, T, K) long: codebook indices in [0, vq_codebook) (offset into the VQ range here)
    past_actions  (B, T-1, 7) float in [-1, 1]: normalized actions executed after frames 0..T-2
    slot_valid    (B, S) bool: False for padding slots (ignored when use_slots is False)
    Returns input_ids (B, L), token_type (B, L), position_ids (B, L), attn_mask (B, L, L).
    """
    lay = layout or sequence_layout(cfg)
    vl: VocabLayout = vocab_layout(cfg)
    B = text_ids.shape[0]
    T, K, S = cfg.history, cfg.n_codes, cfg.n_slots
    _check_shape("text_ids", text_ids, (B, cfg.text_max_len))
    _check_shape("state", state, (B, cfg.state_dim))
    _check_shape("vq_codes", vq_codes, (B, T, K))
    _check_shape("past_actions", past_actions, (B, T - 1, cfg.action_dim))
    text_ids = text_ids.long()
    bad_text = (text_ids != vl.pad) & ((text_ids < vl.text_start) | (text_ids >= vl.text_start + vl.n_text))
    if bad_text.any():
        raise ValueError(f"build_sequence: 'text_ids' outside the text range [{vl.text_start}, "
                         f"{vl.text_start + vl.n_text}) and not PAD")
    if (vq_codes < 0).any() or (vq_codes >= vl.n_codes).any():
        raise ValueError(f"build_sequence: 'vq_codes' outside [0, {vl.n_codes})")
    ids = torch.full((B, lay.length), vl.pad, dtype=torch.long)
    tt = lay.token_type
    ids[:, tt == TokenType.SLOT] = vl.slot
    special = torch.nonzero(tt == TokenType.SPECIAL).flatten().tolist()
    # specials in template order: BOS, then per frame F_BOS [S_BOS S_EOS] F_EOS, then ACT_Q
    per_frame = [vl.f_bos, vl.s_bos, vl.s_eos, vl.f_eos] if cfg.use_slots else [vl.f_bos, vl.f_eos]
    special_ids = [vl.bos] + per_frame * T + [vl.act_q]
    ids[:, special] = torch.tensor(special_ids, dtype=torch.long)
    ids[:, lay.text_pos] = text_ids
    ids[:, lay.state_pos] = vl.state_start + discretize(state, vl.n_bins)
    ids[:, lay.vq_pos.flatten()] = vl.vq_start + vq_codes.long().reshape(B, T * K)
    if T > 1:
        if not cfg.past_action_tokens:  # the past-action study: the tokens stay, their content is the zero action
            past_actions = torch.zeros_like(past_actions)
        ids[:, lay.action_pos.flatten()] = vl.action_start + discretize(past_actions, vl.n_bins).reshape(B, -1)
    key_valid = torch.ones(B, lay.length, dtype=torch.bool)
    key_valid[:, lay.text_pos] = text_ids != vl.pad
    if cfg.use_slots:
        if slot_valid is None:
            raise ValueError("build_sequence: 'slot_valid' is required when cfg.use_slots is True")
        _check_shape("slot_valid", slot_valid, (B, S))
        if not slot_valid[:, 0].all():
            raise ValueError("build_sequence: 'slot_valid[:, 0]' (the robot slot) must always be True")
        key_valid[:, lay.slot_pos.flatten()] = slot_valid.bool()[:, None, :].expand(B, T, S).reshape(B, T * S)
    return {
        "input_ids": ids,
        "token_type": tt[None].expand(B, -1).clone(),
        "position_ids": position_ids(lay)[None].expand(B, -1).clone(),
        "attn_mask": make_attn_mask(lay.group, lay.side, key_valid),
    }


def scatter_slots(embeds: torch.Tensor, input_ids: torch.Tensor, slot_emb: torch.Tensor, slot_id: int) -> torch.Tensor:
    """LLaVA-style injection (App. C): write slot embeddings into the `<slot>` placeholder rows.

    embeds (B, L, D) from embed_tokens, input_ids (B, L), slot_emb (B, T, S, D) in (frame, slot) order.
    Returns a new (B, L, D) tensor; raises if the number of placeholders does not match T*S.
    """
    is_slot = input_ids == slot_id  # (B, L)
    B, T, S, D = slot_emb.shape
    n = int(is_slot.sum())
    if n != B * T * S:
        raise ValueError(f"scatter_slots: {n} <slot> placeholders but slot_emb holds {B}x{T}x{S} = {B * T * S}")
    return embeds.masked_scatter(is_slot[..., None], slot_emb.to(embeds.dtype).reshape(B * T * S, D))


# ---- notebook 02 exercises ----------------------------------------------------------------------
def _register_exercises() -> None:
    from .exercises import exercise

    @exercise("02.seq_len", "Paper preset (T=4, 17 slots, 256 codes, 38 text tokens): how long is the sequence L?")
    def _seq_len() -> int:
        from .config import get_config

        return sequence_length(get_config("paper"))

    @exercise("02.slot_position", "Preset 'debug': which RoPE position do the slots of frame group 1 share?")
    def _slot_position() -> int:
        from .config import get_config

        lay = sequence_layout(get_config("debug"))
        return int(position_ids(lay)[lay.slot_pos[1, 0]])

    @exercise("02.bin_of_zero", "With 256 uniform bins on [-1, 1], which bin index does the value 0.0 fall in?")
    def _bin_of_zero() -> int:
        return int(discretize(torch.tensor(0.0), 256))


_register_exercises()
