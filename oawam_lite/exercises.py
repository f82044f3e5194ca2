"""Exercise checkers for the notebooks: `check(name, answer)` says whether an answer is right.

Expected answers are *computed* (from the presets, the paper's CSV tables, or the
library's own functions), never typed in, so a checker cannot drift from the code.
"""

from __future__ import annotations

import math
from typing import Any, Callable

from .config import get_config

_EXPECTED: dict[str, tuple[str, Callable[[], Any], float]] = {}


def exercise(name: str, question: str, tol: float = 0.0):
    """Register the function that computes the expected answer of exercise `name`."""

    def deco(fn: Callable[[], Any]) -> Callable[[], Any]:
        _EXPECTED[name] = (question, fn, tol)
        return fn

    return deco


def question(name: str) -> str:
    if name not in _EXPECTED:
        raise ValueError(f"unknown exercise '{name}'; known: {sorted(_EXPECTED)}")
    return _EXPECTED[name][0]


def check(name: str, answer: Any) -> bool:
    """Print whether `answer` to exercise `name` is right and return it as a bool."""
    if name not in _EXPECTED:
        raise ValueError(f"unknown exercise '{name}'; known: {sorted(_EXPECTED)}")
    q, fn, tol = _EXPECTED[name]
    expected = fn()
    if isinstance(expected, float) or isinstance(answer, float):
        try:
            ok = math.isclose(float(answer), float(expected), abs_tol=tol, rel_tol=0.0)
        except (TypeError, ValueError):
            ok = False
    elif isinstance(expected, str):
        ok = str(answer).strip().lower() == expected.lower()
    else:
        ok = answer == expected
    print(f"[{name}] {'correct' if ok else 'not yet'}: {q}" + ("" if ok else f" (your answer: {answer!r})"))
    return ok


# ---- notebook 00: the paper in one notebook -------------------------------------------------
@exercise("00.slot_dim", "How wide is one slot vector s_k^t in the paper preset (Eq. 2)?")
def _slot_dim() -> int:
    return get_config("paper").slot_dim


@exercise("00.n_slots", "How many slots does one frame of the paper preset carry (robot included)?")
def _n_slots() -> int:
    return get_config("paper").n_slots


@exercise("00.geo_avg", "From the paper's Table 2, compute OA-WAM's Geo Avg (mean of camera, robot, layout).", tol=0.06)
def _geo_avg() -> float:
    from .paper import oawam_row

    r = oawam_row("libero_plus")
    return float((r["camera"] + r["robot"] + r["layout"]) / 3)


@exercise("00.worst_axis", "On which LIBERO-Plus axis is OA-WAM furthest behind the best other method?")
def _worst_axis() -> str:
    from .paper import paper_table

    df = paper_table("libero_plus")
    axes = ["camera", "robot", "layout", "light", "background", "language", "noise"]
    ours = df[df["method"].str.startswith("OA-WAM")].iloc[0]
    others = df[~df["method"].str.startswith("OA-WAM")]
    return min(axes, key=lambda a: ours[a] - others[a].max())


@exercise("00.frames_tokens", "Paper preset: tokens in one frame group that carries past actions "
          "(F_BOS + VQ + S_BOS + slots + S_EOS + actions + F_EOS)?")
def _frame_tokens() -> int:
    c = get_config("paper")
    return 1 + c.n_codes + 1 + c.n_slots + 1 + c.action_dim + 1
