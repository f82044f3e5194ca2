"""Figures the notebooks and the report share: the architecture (Fig. 2), paper-vs-kit bars, and the plots of
the result CSVs that `tables.write_tables` draws (radar over the seven axes, success vs camera level, success
per task of the four-suite policies, role-query attention over slot types, top-down end-effector paths under a swap).

No function here chooses matplotlib's backend. The result plots draw on a `matplotlib.figure.Figure` with its
own Agg canvas (`FigureCanvasAgg`) and write a PNG: they work headless and never touch pyplot's state, so a
notebook's inline backend is left as it is. `draw_architecture` and `paper_vs_kit_bars` draw on the axes they
are given, or on new pyplot axes (backend chosen by the environment / MPLBACKEND; inline in a notebook).
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

from .config import Config
from .paper import paper_table
from .results import SLOT_TYPES, variants
from .sim.perturb import AXES
from .stats import axis_rate, rate_of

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
        import matplotlib.pyplot as plt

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
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(max(4, 1.2 * len(labels)), 3.5))
    x = np.arange(len(labels))
    ax.bar(x - 0.2, paper_values, 0.4, label="paper (reported)", color="#bdbdbd", hatch="//", edgecolor="black")
    ax.bar(x + 0.2, kit_values, 0.4, yerr=kit_err, label="kit (measured)", color="#3182bd", capsize=3)
    ax.set_xticks(x, labels, rotation=20, ha="right")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    return ax


def _figure(figsize: tuple[float, float]) -> Figure:
    """A figure outside pyplot with its own Agg canvas: drawn and saved headless, whatever the backend."""
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


# ---- the result plots of `tables.write_tables` -----------------------------------------------------------------------
def plot_radar(ro: pd.DataFrame, path: Path) -> Path | None:
    """Seven-axis radar: each kit variant with perturbation rollouts, and the paper's OA-WAM (dashed)."""
    pert = ro[ro["axis"].isin(AXES)] if len(ro) else ro
    if not len(pert):
        return None
    ang = np.linspace(0, 2 * np.pi, len(AXES), endpoint=False)
    fig = _figure(figsize=(5.5, 5.5))
    ax = fig.add_subplot(111, polar=True)
    po = paper_table("libero_plus")
    po = po[po["method"].str.startswith("OA-WAM")].iloc[0]
    vals = [po[a] for a in AXES]
    ax.plot(np.r_[ang, ang[:1]], vals + vals[:1], "k--", lw=1, label="paper OA-WAM (reported)")
    for v in variants(pert):
        vals = [axis_rate(ro, v, a).pct if axis_rate(ro, v, a).n else np.nan for a in AXES]
        ax.plot(np.r_[ang, ang[:1]], vals + vals[:1], "o-", lw=1.5, label=f"kit {v} (measured)")
    ax.set_xticks(ang, AXES)
    ax.set_ylim(0, 100)
    ax.set_title("Success (%) on the seven perturbation axes", fontsize=10)
    ax.legend(fontsize=7, loc="lower left", bbox_to_anchor=(-0.15, -0.15))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def plot_camera_sweep(ro: pd.DataFrame, path: Path) -> Path | None:
    """Success vs camera-shift level for V0 and V1 (Wilson error bars)."""
    cam = ro[(ro["axis"] == "camera") & ro["variant"].isin(["V0", "V1"])] if len(ro) else ro
    if not len(cam):
        return None
    fig = _figure(figsize=(5, 3.5))
    ax = fig.subplots()
    for v in ("V0", "V1"):
        d = cam[cam["variant"] == v]
        if not len(d):
            continue
        lv = sorted(set(d["level"]))
        rs = [rate_of(d[d["level"] == x]) for x in lv]
        p = np.array([r.pct for r in rs])
        err = np.array([[r.pct - 100 * r.lo for r in rs], [100 * r.hi - r.pct for r in rs]])
        ax.errorbar(lv, p, yerr=err, marker="o", capsize=3, label=f"kit {v} (n={min(r.n for r in rs)}+ per level)")
    if "level_deg" in cam.columns:
        ax.set_xlabel("camera shift (deg)")
    else:
        ax.set_xlabel("camera level (sim.perturb.LEVELS['camera'], larger = larger shift)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-5, 105)
    ax.set_title("Success vs camera shift (95% Wilson intervals)", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def plot_per_task(ro: pd.DataFrame, path: Path, suites: tuple[str, ...] = ("libero_spatial", "libero_object",
                                                                         "libero_goal", "libero_10")) -> Path | None:
    """In-distribution success per task, one panel per suite, one bar per variant with its 95% Wilson interval,
    each variant's rate and episode counts in the legend (the four-suite rows of Table 1: which tasks make a
    suite's rate). A variant with no rows in a suite gets no bars there."""
    ind = ro[ro["axis"] == "none"] if len(ro) else ro
    ind = ind[ind["suite"].isin(suites)] if len(ind) else ind
    if not len(ind):
        return None
    run = [s for s in suites if (ind["suite"] == s).any()]
    vs = variants(ind)
    fig = _figure(figsize=(10, 2.4 * len(run) + 0.4))
    axes = np.atleast_1d(fig.subplots(len(run), 1, sharex=True))
    w = 0.8 / max(len(vs), 1)
    for ax, s in zip(axes, run, strict=True):
        d = ind[ind["suite"] == s]
        tasks = sorted(set(int(t) for t in d["task"]))
        for j, v in enumerate(vs):
            dv = d[d["variant"].astype(str) == v]
            if not len(dv):
                continue
            rs = [rate_of(dv[dv["task"].astype(int) == t]) for t in tasks]
            x = np.array(tasks) + (j - (len(vs) - 1) / 2) * w
            ok = np.array([r.n > 0 for r in rs])
            p = np.array([r.pct if r.n else np.nan for r in rs])
            err = np.array([[r.pct - 100 * r.lo if r.n else 0 for r in rs], [100 * r.hi - r.pct if r.n else 0 for r in rs]])
            tot = rate_of(dv)
            per = sorted({r.n for r in rs})
            each = f"{per[0]} per task" if len(per) == 1 else f"{per[0]}-{per[-1]} per task"
            ax.bar(x[ok], p[ok], width=w, yerr=err[:, ok], capsize=2, color=f"C{j}",  # one colour per variant
                   label=f"kit {v} (measured): {tot.pct:.1f}%, n={tot.n} ({each})")
        ax.set_xticks(tasks, [str(t) for t in tasks], fontsize=8)
        ax.set_ylim(0, 125)
        ax.set_yticks([0, 20, 40, 60, 80, 100])
        ax.set_ylabel("success (%)", fontsize=8)
        ax.set_title(s, fontsize=9, loc="left")
        ax.legend(fontsize=7, loc="upper center", ncol=len(vs), frameon=False)
    axes[-1].set_xlabel("task id")
    fig.suptitle("In-distribution success per task (95% Wilson intervals; measured)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def plot_role_attention(dg: pd.DataFrame, path: Path) -> Path | None:
    """Heat maps of the mean alpha mass of each role query over slot types, one panel per variant."""
    if not len(dg):
        return None
    cols = [c for c in dg.columns if c.startswith("attn_r")]
    if not cols:
        return None
    n_roles = 1 + max(int(c.split("_")[1][1:]) for c in cols)
    vs = [v for v in variants(dg) if dg[dg["variant"] == v][cols].notna().all(axis=1).any()]
    if not vs:
        return None
    fig = _figure(figsize=(3.6 * len(vs), 3.0))
    axes = fig.subplots(1, len(vs), squeeze=False)
    for ax, v in zip(axes[0], vs, strict=True):
        d = dg[dg["variant"] == v]
        m = np.array([[d[f"attn_r{r}_{s}"].mean() for s in SLOT_TYPES] for r in range(n_roles)])
        im = ax.imshow(m, vmin=0, vmax=1, cmap="viridis")
        for r in range(n_roles):
            for s in range(len(SLOT_TYPES)):
                ax.text(s, r, f"{m[r, s]:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if m[r, s] < 0.6 else "black")
        ax.set_xticks(range(len(SLOT_TYPES)), SLOT_TYPES, rotation=30, fontsize=7)
        ax.set_yticks(range(n_roles), [f"r{r + 1}" for r in range(n_roles)], fontsize=7)
        ax.set_title(f"kit {v}: role-query attention (n={len(d)})", fontsize=8)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return path


def plot_swap_trajectories(tr: pd.DataFrame, path: Path) -> Path | None:
    """Top-down (x, y) end-effector paths with and without the address swap, for V0 and V1 (first episode)."""
    if not len(tr):
        return None
    vs = [v for v in ("V0", "V1", "mean-pool", "holistic") if (tr["variant"] == v).any()][:2] or variants(tr)[:2]
    fig = _figure(figsize=(4.2 * len(vs), 4))
    axes = fig.subplots(1, len(vs), squeeze=False)
    for ax, v in zip(axes[0], vs, strict=True):
        d = tr[tr["variant"] == v]
        first = d.sort_values(["task", "seed", "episode"]).iloc[0]
        e = d[(d["task"] == first["task"]) & (d["seed"] == first["seed"]) & (d["episode"] == first["episode"])]
        for cond, style in (("orig", "b-"), ("swap", "r-")):
            c = e[e["condition"] == cond].sort_values("t")
            ax.plot(c["x"], c["y"], style, lw=1.5, label={"orig": "unswapped", "swap": "address swapped"}[cond])
            if len(c):
                ax.plot(c["x"].iloc[0], c["y"].iloc[0], "ko", ms=4)
        for cond, mk, lab in (("target", "*", "target"), ("swap_object", "P", "swapped object")):
            c = e[e["condition"] == cond]
            if len(c):
                ax.plot(c["x"], c["y"], mk, ms=12, mec="black", label=lab)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"kit {v}: task {first['task']}, episode {first['episode']}", fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle("Top-down end-effector paths under an address swap", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


# ---- the learning curves of docs/training.md ---------------------------------------------------------------------
def plot_learning_curves(panels: dict[str, dict[str, list[tuple[float, pd.DataFrame]]]], path: Path) -> pd.DataFrame:
    """One panel per {x-axis label: {curve label: [(x, rollout rows of that point), ...]}}: success (%) of each
    point's rows with its 95% Wilson interval. Writes the PNG at `path`; returns the points drawn (panel, curve, x,
    k, n, pct, lo, hi) so that a reader (and a test) sees the numbers behind each marker."""
    rows = []
    ncols = min(2, len(panels))  # two panels a row, each with its legend below it: room for long curve labels
    nrows = -(-len(panels) // ncols)
    fig = _figure(figsize=(6.5 * ncols, 5.4 * nrows))
    grid = fig.subplots(nrows, ncols, squeeze=False, gridspec_kw=dict(hspace=0.75, wspace=0.25))
    axes = list(grid.flat)
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    for ax, (xlabel, curves) in zip(axes, panels.items(), strict=False):
        labels = []  # (x, pct, text, colour): placed after all curves, apart where two points share an x
        for label, points in curves.items():
            pts = sorted((float(x), rate_of(df)) for x, df in points)
            if not pts or any(r.n == 0 for _, r in pts):
                raise ValueError(f"plot_learning_curves: curve '{label}' of panel '{xlabel}' has a point without rows")
            xs = [x for x, _ in pts]
            p = np.array([r.pct for _, r in pts])
            err = np.array([[r.pct - 100 * r.lo for _, r in pts], [100 * r.hi - r.pct for _, r in pts]])
            ns = sorted({r.n for _, r in pts})
            line = ax.errorbar(xs, p, yerr=err, marker="o", capsize=3,
                               label=f"{label} (n={'/'.join(map(str, ns))} per point)")
            for x, r in pts:
                labels.append((x, r.pct, f"{r.k}/{r.n}", line[0].get_color()))
                rows.append(dict(panel=xlabel, curve=label, x=x, k=r.k, n=r.n, pct=round(r.pct, 1),
                                 lo=round(100 * r.lo, 1), hi=round(100 * r.hi, 1)))
        top = 100.0
        for x in sorted({lab[0] for lab in labels}):  # labels of one x: at least 5 points of % apart, in order
            at_x = sorted((lab for lab in labels if lab[0] == x), key=lambda lab: lab[1])
            ys = [lab[1] for lab in at_x]
            for i in range(1, len(ys)):
                ys[i] = max(ys[i], ys[i - 1] + 5)
            top = max(top, ys[-1] + 4)
            for (_, _, text, colour), y in zip(at_x, ys, strict=True):
                ax.annotate(text, (x, y), textcoords="offset points", xytext=(6, -3), fontsize=7, color=colour,
                            annotation_clip=False)
        wrapped = textwrap.fill(xlabel, 70)
        ax.set_xlabel(wrapped)
        ax.set_ylabel("closed-loop success (%)")
        ax.set_ylim(0, top)  # above 100 only where stacked labels need the room
        ax.margins(x=0.1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7.5, loc="upper center", bbox_to_anchor=(0.5, -0.1 - 0.05 * (wrapped.count("\n") + 1)),
                  frameon=False)  # below the x label, however many lines it wraps to
    fig.suptitle("Closed-loop learning curves of the lite policies (95% Wilson intervals)", fontsize=11, y=0.93)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return pd.DataFrame(rows)
