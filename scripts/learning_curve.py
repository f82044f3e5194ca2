"""The learning curves of docs/training.md from the saved rollout rows: closed-loop success of the lite V0 against
Stage-II updates (the preset's chain, 20 demos per task; V0 and every other variant whose rows exist), the same
for the family retrained on today's demos (`data/checkpoints/regen/`: two panels, the action head's Euler started
from A^0 = 0 and from A^0 ~ N(0, s^2 I)), and against the demos per task (10, 20, 50; after one and after two
Stage-II cycles, 2000 and 4000 updates). Every point is the 100 episodes of LIBERO's init states 0-9 of the 10
libero_object tasks, read from the row file named below and checked against the checkpoint's weights sha256; a
point whose file is not there yet is left out and said so.

Run: `.venv/bin/python scripts/learning_curve.py [--out docs/plots/learning_curve.png]`.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from oawam_lite.config import get_config  # noqa: E402
from oawam_lite.plan import run_name  # noqa: E402
from oawam_lite.plots import plot_learning_curves  # noqa: E402

R = REPO / "data" / "results"
C = REPO / "data" / "checkpoints"
UPDATES = "Stage-II updates (20 demos per task)"
DEMOS = "demos per task"
REGEN = "Stage-II updates: the family retrained on today's demos (checkpoints/regen), Euler from A^0 ~ N(0, s^2 I)"
REGEN0 = "Stage-II updates: the family retrained on today's demos (checkpoints/regen), Euler from A^0 = 0"
# the preset's chain (20 demos per task) after one and two cycles: a point of both panels
PRESET_ROWS = {2000: R / "learning_curve/eval_V0_nopast_2000upd_libero_object.csv",
               4000: R / "studies/eval_V0_nopast_chain_4000upd_libero_object.csv"}


@functools.cache
def _meta(checkpoint: Path) -> dict | None:
    """The checkpoint's meta.json (read once per checkpoint: the point lists and `_rows` ask it up to four times), None
    where the checkpoint is not here. Plain JSON, so that drawing the plot does not import torch
    (`checkpoint.read_meta` does)."""
    meta = checkpoint / "meta.json"
    return json.loads(meta.read_text()) if meta.is_file() else None


def _own_noise(checkpoint: Path) -> float | None:
    """The checkpoint's own sampler scale (meta.json config.flow_noise; 1.0 where it predates the field), None
    where the checkpoint is not here."""
    meta = _meta(checkpoint)
    return None if meta is None else float(meta["config"].get("flow_noise", 1.0))


def _sampler_axis(checkpoint: Path, scale: float) -> str:
    """The `axis` of a checkpoint's rows from A^0 ~ N(0, scale^2 I): 'none' where that is the checkpoint's own
    sampler (meta.json config.flow_noise), else the study tag `oawam eval --noise-pct` writes (noise0, noise100)."""
    own = _own_noise(checkpoint)
    return "none" if own is not None and abs(own - scale) < 1e-9 else f"noise{round(100 * scale)}"


def _switched(checkpoint: Path) -> bool:
    """Whether `oawam set-inference` changed the checkpoint's sampler (an `inference_changes` entry for flow_noise)."""
    return any(c.get("field") == "flow_noise" for c in (_meta(checkpoint) or {}).get("inference_changes", []))


V0_PAPER = "V0, Euler from A^0 ~ N(0, I) (the paper's)"
# (panel, curve, x, row file, checkpoint folder whose weights the rows must carry[, row axis, default "none"])
POINTS = [
    (UPDATES, V0_PAPER, 2000, PRESET_ROWS[2000], C / "lite_V0_stage2"),
    (UPDATES, V0_PAPER, 4000, PRESET_ROWS[4000], C / "lite_V0_stage2_x2"),
    (UPDATES, V0_PAPER, 6000, R / "learning_curve/eval_V0_nopast_6000upd_libero_object.csv", C / "lite_V0_stage2_x3"),
    (UPDATES, V0_PAPER, 8000, R / "learning_curve/eval_V0_nopast_8000upd_libero_object.csv", C / "lite_V0_stage2_x4"),
    # the shipped _x5 integrates from A^0 = 0 since 2026-12-21 (`oawam set-inference`); its N(0, I) rows are a study now
    (UPDATES, V0_PAPER, 10000, R / "studies/eval_V0_x5_noise100_libero_object.csv", C / "lite_V0_stage2_x5", "noise100"),
]
# the same chain's checkpoints with the action head's Euler started from A^0 = 0 (`oawam eval --noise-pct 0`,
# an inference study: rows with axis noise0; docs/training.md, "A deterministic sampler")
NOISE0 = "V0, Euler from A^0 = 0 (the lite preset since 2026-12-21)"
for _upd, _cyc in ((2000, ""), (4000, "_x2"), (6000, "_x3"), (8000, "_x4")):
    POINTS.append((UPDATES, NOISE0, _upd, R / f"learning_curve/eval_V0_nopast_noise0_{_upd}upd_libero_object.csv",
                   C / f"lite_V0_stage2{_cyc}", "noise0"))
POINTS.append((UPDATES, NOISE0, 10000, R / "studies/eval_V0_nopast_x5_noise0_libero_object.csv",
               C / "lite_V0_stage2_x5", "noise0"))
NOISE50 = "V0, Euler from A^0 ~ N(0, 0.5^2 I) (eval --noise-pct 50)"
POINTS.append((UPDATES, NOISE50, 10000, R / "studies/eval_V0_nopast_x5_noise50_libero_object.csv",
               C / "lite_V0_stage2_x5", "noise50"))
# the other variants' chains (same recipe and data): cycle k's rows in learning_curve/, the fifth cycle's (the
# shipped checkpoint's) in the variant's evaluation file; points whose rows are not there yet are left out
_LITE = get_config("lite")
for _v in ("holistic", "V1", "V2", "V3", "no-world", "no-compose", "mean-pool"):
    for _k in range(1, _LITE.stage2_cycles + 1):
        _upd = _LITE.steps[2] * _k
        _file = R / (f"eval_{_v}_libero_object.csv" if _k == _LITE.stage2_cycles
                     else f"learning_curve/eval_{_v}_{_upd}upd_libero_object.csv")
        _axis = ["none"]
        _curve = _v
        if _v == "holistic":  # the first set's holistic was measured from N(0, I) before the preset took A^0 = 0
            _curve = "holistic, from N(0, I)"
            if _k == _LITE.stage2_cycles:
                _file, _axis = R / "studies/eval_holistic_x5_noise100_libero_object.csv", ["noise100"]
        POINTS.append((UPDATES, _curve, _upd, _file, C / f"lite_{run_name(_v, 2, _k)}", *_axis))
POINTS.append((UPDATES, "holistic, from A^0 = 0 (the preset)", 10000, R / "eval_holistic_libero_object.csv",
               C / "lite_holistic_stage2_x5"))
# the family retrained on the demos today's code makes (docs/training.md, "The regen family"): cycle k's rows in
# learning_curve/regen/, the fifth cycle's in the family's evaluation plan file (`oawam eval-plan full --results
# data/results/regen`), left out of the tables until it becomes the shipped family
for _v in ("V0", "holistic", "V1", "V2", "V3", "no-world", "no-compose", "mean-pool"):
    for _k in range(1, _LITE.stage2_cycles + 1):
        _upd = _LITE.steps[2] * _k
        _file = R / (f"regen/eval_{_v}_libero_object.csv" if _k == _LITE.stage2_cycles
                     else f"learning_curve/regen/eval_{_v}_{_upd}upd_libero_object.csv")
        _ck = C / "regen" / f"lite_{run_name(_v, 2, _k)}"
        if _own_noise(_ck) == 0.0:  # a cycle trained since the preset took A^0 = 0: its own rows are from A^0 = 0
            POINTS.append((REGEN0, f"{_v}, from A^0 = 0", _upd, _file, _ck, "none"))
        else:
            POINTS.append((REGEN, f"{_v}, from N(0, I)", _upd, _file, _ck, _sampler_axis(_ck, 1.0)))
        if _switched(_ck):  # switched to A^0 = 0 by `oawam set-inference` (2026-12-23: V0's and holistic's fifth
            # cycles): the rows it ran from N(0, I) before the switch are a study now
            POINTS.append((REGEN, f"{_v}, from N(0, I)", _upd,
                           R / f"studies/regen/eval_{_v}_x{_k}_noise100_libero_object.csv", _ck, "noise100"))
# the regen V0 with the two inference studies of the sampler (rows with axis noise0 / noise50)
for _axis, _curve, _panel in (("noise0", NOISE0, REGEN0), ("noise50", NOISE50, REGEN)):
    for _k in range(1, _LITE.stage2_cycles + 1):
        _upd = _LITE.steps[2] * _k
        POINTS.append((_panel, _curve, _upd, R / f"learning_curve/regen/eval_V0_{_axis}_{_upd}upd_libero_object.csv",
                       C / "regen" / f"lite_{run_name('V0', 2, _k)}", _axis))

def _sampler_points(curve: str, variant: str, checkpoints: Path, rows: Path) -> list[tuple]:
    """Regen-panel points of `variant`'s cycles in `checkpoints`, from each sampler (A^0 = 0 in the REGEN0 panel,
    N(0, I) in REGEN): the rows of cycle k in `rows`/eval_<variant>_noise<K>_<updates>upd_libero_object.csv, their
    axis 'none' where the sampler is the checkpoint's own (`_sampler_axis`)."""
    out = []
    for k in range(1, _LITE.stage2_cycles + 1):
        upd = _LITE.steps[2] * k
        ck = checkpoints / f"lite_{run_name(variant, 2, k)}"
        for scale, origin, panel in ((0.0, "A^0 = 0", REGEN0), (1.0, "N(0, I)", REGEN)):
            pct = round(100 * scale)
            out.append((panel, f"{curve}, from {origin}", upd,
                        rows / f"eval_{variant}_noise{pct}_{upd}upd_libero_object.csv", ck, _sampler_axis(ck, scale)))
    return out


# the regen variants' cycles, from each sampler (the cycles trained since the preset took A^0 = 0 record flow_noise 0)
for _v in ("holistic", "V1", "V2", "V3", "no-world", "no-compose", "mean-pool"):
    POINTS += _sampler_points(_v, _v, C / "regen", R / "learning_curve/regen")
# the V0 chain trained again with bf16 autocast (`--set cpu_bf16=true`, checkpoints/bf16; docs/training.md, "bf16
# autocast on the CPU"), on the regen demos: its points go beside the regen V0's
POINTS += _sampler_points("V0 trained in bf16", "V0", C / "bf16", R / "learning_curve/bf16")
for _upd, _cyc in ((2000, ""), (4000, "_x2")):
    POINTS += [
        (DEMOS, f"V0 after {_upd} updates", 10, R / f"learning_curve/eval_V0_demos10_{_upd}upd_libero_object.csv",
         C / f"study_demos10/lite_V0_stage2{_cyc}"),
        (DEMOS, f"V0 after {_upd} updates", 20, PRESET_ROWS[_upd], C / f"lite_V0_stage2{_cyc}"),
        (DEMOS, f"V0 after {_upd} updates", 50, R / f"learning_curve/eval_V0_demos50_{_upd}upd_libero_object.csv",
         C / f"demos50/lite_V0_stage2{_cyc}"),
    ]


def _rows(path: Path, checkpoint: Path, axis: str = "none") -> pd.DataFrame | None:
    if not path.is_file():
        return None
    df = pd.read_csv(path)
    df = df[(df["axis"] == axis) & (df["init_state"] < 10)]
    meta = _meta(checkpoint)
    if meta is not None:  # rows of other weights (a file holding several runs) are not this point's
        df = df[df["weights_sha256"] == meta["weights_sha256"]]
        if df.empty:  # e.g. an earlier recipe's rows of the same name: not this checkpoint's point
            return None
    if len(df) < 100 and not df.duplicated(["task", "init_state"]).any():  # an evaluation still running
        print(f"left out: {path.relative_to(REPO)} holds {len(df)} of the point's 100 episodes so far")
        return None
    if len(df) != 100 or df.duplicated(["task", "init_state"]).any():
        raise ValueError(f"{path}: expected the 100 episodes of init states 0-9 x 10 tasks, found {len(df)}")
    return df


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "docs" / "plots" / "learning_curve.png"))
    a = ap.parse_args()
    panels: dict = {}
    for panel, curve, x, path, ck, *axis in POINTS:
        if any(px == x for px, _ in panels.get(panel, {}).get(curve, [])):
            continue  # the same episodes under a second file name (a plan file and a study file): drawn once
        df = _rows(path, ck, *axis)
        if df is None:
            print(f"left out: {panel}, {curve} at x = {x} (no rows of {ck.name}'s weights in {path.relative_to(REPO)} yet)")
            continue
        panels.setdefault(panel, {}).setdefault(curve, []).append((x, df))
    pts = plot_learning_curves(panels, Path(a.out))
    print(pts.to_string(index=False))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
