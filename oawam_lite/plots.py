"""Figures the notebooks and the report share: the architecture (Fig. 2) and paper-vs-kit bars."""

from __future__ import annotations

import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

from .config import Config

_COLORS = {"text": "#9ecae1", "vq": "#fdd0a2", "slot": "#fc9272", "state": "#c7e9c0", "action": "#dadaeb",
           "special": "#d9d9d9", "trunk": "#f0f0f0", "head": "#fee391"}


def _box(ax, x, y, w, h, label, color, fs=8):
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.02", fc=color, ec="black", lw=0.8))
    ax.text(x + w / 2, y + h / 2, label, ha="center", va="center", fontsize=fs, wrap=True)


def _arrow(ax, x0, y0, x1, y1):
    ax.add_patch(FancyArrowPatch((x0, y0), (x1, y1), arrowstyle="-|>", mutation_scale=10, lw=0.8))


def draw_architecture(cfg: Config, ax=None):
    """Draw OA-WAM's data flow for `cfg`: six token paths -> slot-aware trunk -> three heads.

    Widths in the labels come from the preset, so the same drawing shows `lite` or `paper`.
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(12, 6))
    ax.set_xlim(0, 12)
    ax.set_ylim(0, 7)
    ax.axis("off")
    paths = [
        ("T2 text tokens\n(embed_tokens)", "text"),
        (f"I-A VQ codes\n{cfg.vq_grid}x{cfg.vq_grid} of {cfg.vq_codebook}", "vq"),
        (f"I-B object slots\n{cfg.n_slots} x {cfg.slot_dim}-d", "slot"),
        (f"S state\n{cfg.state_dim} x {cfg.n_bins} bins", "state"),
        (f"A-d past actions\n{cfg.action_dim} x {cfg.n_bins} bins", "action"),
    ]
    for i, (lab, kind) in enumerate(paths):
        _box(ax, 0.2, 6.0 - i * 1.2, 2.3, 0.9, lab, _COLORS[kind])
        _arrow(ax, 2.55, 6.45 - i * 1.2, 3.5, 3.6)
    slot_lab = (f"slot vector s = [addr {cfg.addr_dim} | cnt {cfg.cnt_dim} | time {cfg.time_dim} | role {cfg.role_dim}]"
                f"\nadapter LN-Linear-GELU-Linear -> {cfg.hidden}")
    ax.text(0.2, 0.15, slot_lab, fontsize=7, color="#a50f15")
    _box(ax, 3.5, 1.3, 3.6, 4.6,
         f"slot-aware Chameleon-style trunk\n{cfg.n_layers} layers x {cfg.hidden} wide, {cfg.n_heads} heads\n\n"
         f"at slot rows:\nK reads only the first {cfg.addr_dim} coords\n(addr); Q, V read the full row\n\n"
         f"after every block:\naddr slice reset to the cached address\n\nblock-causal across frames,\n"
         f"slots bidirectional in a frame", _COLORS["trunk"], fs=8)
    heads = [
        (f"world head\ncontent -> {cfg.cnt_dim}, pose -> {cfg.pose_dim}\n(slot rows; L_world)", 4.7),
        (f"flow-matching action head\n[ACT_Q] -> {cfg.chunk} x {cfg.action_dim} chunk\n{cfg.euler_steps}-step Euler", 3.2),
        ("aux VQ head (lm_head)\nnext-frame codes, weighted CE\n(off at inference)", 1.7),
    ]
    for lab, y in heads:
        _box(ax, 8.2, y, 3.4, 1.1, lab, _COLORS["head"])
        _arrow(ax, 7.15, 3.6, 8.15, y + 0.55)
    ax.set_title(f"OA-WAM data flow ({cfg.name} preset)", fontsize=11)
    return ax


def paper_vs_kit_bars(labels, paper_values, kit_values, kit_err=None, title="", ylabel="success (%)", ax=None):
    """Grouped bars: the paper's numbers (hatched, labelled) beside the kit's measured numbers."""
    import numpy as np

    if ax is None:
        _, ax = plt.subplots(figsize=(max(4, 1.2 * len(labels)), 3.5))
    x = np.arange(len(labels))
    ax.bar(x - 0.2, paper_values, 0.4, label="paper (reported)", color="#bdbdbd", hatch="//", edgecolor="black")
    ax.bar(x + 0.2, kit_values, 0.4, yerr=kit_err, label="kit (measured)", color="#3182bd", capsize=3)
    ax.set_xticks(x, labels, rotation=20, ha="right")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    return ax
