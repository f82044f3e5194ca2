"""Vocabulary layout and token types (App. B-C: reserved ranges, six special markers).

The paper places every path in Chameleon's 65,536-id vocabulary: VQ codes at ids
3-8194, state tokens in <reserved15500-16000>, past actions in
<reserved10000-15004>, and six special markers in <reserved16500-16505>, so
`embed_tokens` is never resized. The kit keeps one layout with the same ranges in
the same order for every preset; in `lite` and `debug` the ranges are packed
tightly and the vocabulary is just big enough.

Layout (ids increase downward)::

    0            PAD
    1            BOS
    2            EOS
    3 .. 3+K-1   VQ codes (K = vq_codebook; paper 3-8194)
    ...          text tokens (lite word tokenizer; paper: Chameleon BPE ids)
    ...          STATE bins (n_bins, shared by the 7 dimensions)
    ...          ACTION bins (n_bins, shared by the 7 dimensions)
    ...          <slot> S_BOS S_EOS F_BOS F_EOS ACT_Q
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from .config import Config


class TokenType(IntEnum):
    """The token-type tensor tau of App. C."""

    TEXT = 0
    VQ = 1
    SLOT = 2
    STATE = 3
    ACTION = 4
    SPECIAL = 5


@dataclass(frozen=True)
class VocabLayout:
    pad: int
    bos: int
    eos: int
    vq_start: int  # first VQ id
    n_codes: int  # codebook entries
    text_start: int
    n_text: int
    state_start: int
    action_start: int
    n_bins: int
    slot: int  # <slot> placeholder (paper <reserved16500>)
    s_bos: int
    s_eos: int
    f_bos: int
    f_eos: int
    act_q: int
    size: int  # embedding rows

    @property
    def vq_range(self) -> range:
        return range(self.vq_start, self.vq_start + self.n_codes)

    @property
    def text_range(self) -> range:
        return range(self.text_start, self.text_start + self.n_text)

    @property
    def state_range(self) -> range:
        return range(self.state_start, self.state_start + self.n_bins)

    @property
    def action_range(self) -> range:
        return range(self.action_start, self.action_start + self.n_bins)

    @property
    def specials(self) -> dict[str, int]:
        return {"slot": self.slot, "s_bos": self.s_bos, "s_eos": self.s_eos, "f_bos": self.f_bos,
                "f_eos": self.f_eos, "act_q": self.act_q}


def vocab_layout(cfg: Config) -> VocabLayout:
    """The id ranges for `cfg`. For `paper` (vocab 65536) the ranges sit where App. B puts them."""
    if cfg.vocab_size == 65536:  # paper: Chameleon's vocabulary with reserved ranges
        # Chameleon's <reservedN> tokens are offset in its tokenizer; the kit maps <reservedN>
        # to id 4 + 8192 + N within its own layout and keeps the ranges' sizes and order.
        base = 3 + 8192
        return VocabLayout(pad=0, bos=1, eos=2, vq_start=3, n_codes=8192, text_start=base + 17000,
                           n_text=65536 - (base + 17000), state_start=base + 15500, action_start=base + 10000,
                           n_bins=cfg.n_bins, slot=base + 16500, s_bos=base + 16501, s_eos=base + 16502,
                           f_bos=base + 16503, f_eos=base + 16504, act_q=base + 16505, size=65536)
    vq_start = 3
    text_start = vq_start + cfg.vq_codebook
    state_start = text_start + cfg.text_vocab
    action_start = state_start + cfg.n_bins
    sp = action_start + cfg.n_bins
    size = sp + 6
    if cfg.vocab_size and cfg.vocab_size < size:
        raise ValueError(f"config field 'vocab_size': {cfg.vocab_size} cannot hold the layout ({size} ids needed)")
    return VocabLayout(pad=0, bos=1, eos=2, vq_start=vq_start, n_codes=cfg.vq_codebook, text_start=text_start,
                       n_text=cfg.text_vocab, state_start=state_start, action_start=action_start, n_bins=cfg.n_bins,
                       slot=sp, s_bos=sp + 1, s_eos=sp + 2, f_bos=sp + 3, f_eos=sp + 4, act_q=sp + 5,
                       size=cfg.vocab_size or size)
