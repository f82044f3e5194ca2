"""The statistics of the kit's tables: intervals for success rates and for means of per-episode values.

- a success rate k/n: 95% Wilson score interval (:func:`wilson`), carried by :class:`Rate`
  ('40.0 [16.8, 68.7] n=10'); pooled over result rows by :func:`rate_of` / :func:`axis_rate`;
- an unweighted mean of independent rates (Geo Avg, Avg, LIBERO avg): normal approximation with the
  Agresti-Caffo adjustment (:func:`mean_rate_ci`, :func:`mean_of_rates`);
- a mean of per-episode values (swap cosine, KL, L2): mean +- t s/sqrt(n) with Student's t quantile for
  n - 1 degrees of freedom (:func:`t_quantile`, :func:`mean_ci`, :func:`fmt_mean`);
- two policies on the same episodes: the exact McNemar test on the discordant pairs (:func:`mcnemar_exact`,
  :func:`paired`);
- the verdicts the tables print: :func:`pattern_sentence` (does the kit show the paper's 'a beats b'?) and
  :func:`paper_vs_interval` (where the paper's number lies relative to the kit's interval).

numpy and the standard library only; scipy is imported inside the t-distribution functions.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from .exercises import exercise

if TYPE_CHECKING:
    import pandas as pd

Z95 = 1.959963984540054


# ---- statistics -------------------------------------------------------------------------------------------
def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95% Wilson score interval of a success rate k/n, as fractions in [0, 1]; n = 0 gives (nan, nan).

    >>> [round(x, 3) for x in wilson(7, 10)]
    [0.397, 0.892]
    >>> wilson(0, 10)[0]
    0.0
    """
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"wilson: need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    return (0.0 if k == 0 else lo), (1.0 if k == n else hi)  # exact ends (no float round-off at 0/n and n/n)


def mean_rate_ci(ks: Sequence[int], ns: Sequence[int], z: float = Z95) -> tuple[float, float, float]:
    """(mean, lo, hi) of the unweighted mean of independent rates k_i/n_i (Geo Avg, Avg).

    The interval is the normal approximation with the Agresti-Caffo '+1 success, +1 failure' adjustment of
    each rate's variance, so a rate of 0/n or n/n still has a non-zero width; clipped to [0, 1].
    """
    if len(ks) == 0 or len(ks) != len(ns) or any(n <= 0 for n in ns):
        return float("nan"), float("nan"), float("nan")
    m = len(ks)
    mean = sum(k / n for k, n in zip(ks, ns, strict=True)) / m
    var = sum(((k + 1) / (n + 2)) * (1 - (k + 1) / (n + 2)) / (n + 2) for k, n in zip(ks, ns, strict=True)) / (m * m)
    half = z * math.sqrt(var)
    return mean, max(0.0, mean - half), min(1.0, mean + half)


def betainc_reg(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta function I_x(a, b), a, b > 0, x in [0, 1] (scipy.special.betainc)."""
    if a <= 0 or b <= 0:
        raise ValueError(f"betainc_reg: need a, b > 0, got a={a}, b={b}")
    from scipy.special import betainc

    return float(betainc(a, b, x))


def t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with `df` degrees of freedom (scipy.stats.t)."""
    if df <= 0:
        raise ValueError(f"t_cdf: need df > 0, got {df}")
    from scipy.stats import t as student_t

    return float(student_t.cdf(t, df))


def t_quantile(p: float, df: float) -> float:
    """The p-quantile of Student's t with `df` degrees of freedom (scipy.stats.t).

    >>> round(t_quantile(0.975, 1), 3), round(t_quantile(0.975, 4), 3), round(t_quantile(0.975, 30), 3)
    (12.706, 2.776, 2.042)
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"t_quantile: need 0 < p < 1, got {p}")
    if df <= 0:
        raise ValueError(f"t_quantile: need df > 0, got {df}")
    from scipy.stats import t as student_t

    return float(student_t.ppf(p, df))


def mean_ci(x: Sequence[float], level: float = 0.95) -> tuple[float, float, float, float, int]:
    """(mean, std, lo, hi, n) of per-episode values (NaN dropped); the interval is mean +- t s/sqrt(n) with
    Student's t quantile t_{(1 + level)/2, n - 1} (:func:`t_quantile`), not the normal 1.96, since n is small
    here (nan for n < 2)."""
    a = np.asarray([v for v in x if v == v], dtype=np.float64)  # drop NaN
    n = len(a)
    if n == 0:
        return float("nan"), float("nan"), float("nan"), float("nan"), 0
    mean = float(a.mean())
    sd = float(a.std(ddof=1)) if n > 1 else float("nan")
    half = t_quantile(0.5 + level / 2, n - 1) * sd / math.sqrt(n) if n > 1 else float("nan")
    return mean, sd, mean - half, mean + half, n


class Rate:
    """A success rate with its counts and 95% interval (percent), formatted as '40.0 [16.8, 68.7] n=10'."""

    def __init__(self, k: int, n: int, lo: float | None = None, hi: float | None = None, mean: float | None = None):
        self.k, self.n = int(k), int(n)
        self.p = (mean if mean is not None else (k / n if n else float("nan")))
        if lo is None or hi is None:
            lo, hi = wilson(self.k, self.n)
        self.lo, self.hi = lo, hi

    @property
    def pct(self) -> float:
        return 100 * self.p

    def __str__(self) -> str:
        if self.n == 0:
            return "not run"
        return f"{100 * self.p:.1f} [{100 * self.lo:.1f}, {100 * self.hi:.1f}] n={self.n}"


NOT_RUN = Rate(0, 0)


def rate_of(df: pd.DataFrame) -> Rate:
    """Pooled success rate of rollout rows (every episode counts once)."""
    return Rate(int(df["success"].sum()), len(df))


def mean_of_rates(rates: Sequence[Rate]) -> Rate:
    """Unweighted mean of rates (Geo Avg, Avg), with :func:`mean_rate_ci`; 'not run' if any is missing."""
    if not rates or any(r.n == 0 for r in rates):
        return NOT_RUN
    m, lo, hi = mean_rate_ci([r.k for r in rates], [r.n for r in rates])
    return Rate(sum(r.k for r in rates), sum(r.n for r in rates), lo, hi, mean=m)


def diff_ci(a: Rate, b: Rate) -> tuple[float, float, float]:
    """The difference of two independent success rates a - b with its 95% interval, all in percentage points:
    Newcombe's hybrid score interval (his method 10; his example 56/70 vs 48/80 gives 0.0524 to 0.3339), built
    from each rate's Wilson interval. It stays inside [-100, 100] and keeps its width at 0/n or n/n, where the
    normal approximation collapses; nan where either side was not run.

    >>> [round(x, 1) for x in diff_ci(Rate(56, 70), Rate(48, 80))]
    [20.0, 5.2, 33.4]
    """
    if a.n == 0 or b.n == 0:
        return float("nan"), float("nan"), float("nan")
    d = a.p - b.p
    lo = d - math.sqrt((a.p - a.lo) ** 2 + (b.hi - b.p) ** 2)
    hi = d + math.sqrt((a.hi - a.p) ** 2 + (b.p - b.lo) ** 2)
    return 100 * d, 100 * lo, 100 * hi


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts of a paired comparison: b episodes only the
    first policy solved, c only the second (a binomial test of b against Bin(b + c, 1/2)); 1.0 when b = c = 0.

    >>> round(mcnemar_exact(31, 19), 3)
    0.119
    """
    if b < 0 or c < 0:
        raise ValueError(f"mcnemar_exact: need non-negative counts, got {b}, {c}")
    n, k = b + c, min(b, c)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


PAIR_KEYS = ("suite", "task", "axis", "level", "init_state", "seed", "episode")


def paired(a: pd.DataFrame, b: pd.DataFrame, keys: Sequence[str] | None = None) -> dict:
    """Two sets of rollout rows compared on the episodes both ran (matched on `PAIR_KEYS`, or on `keys`): n,
    each one's successes, the discordant counts (only_a, only_b) and the exact McNemar p-value.

    `keys` pairs two inference settings of the same init states, whose rows differ in `axis` (e.g. `replan8`
    against `none`) and therefore in the episode seed: `keys=("suite", "task", "level", "init_state")`."""
    if keys is None:
        keys = [k for k in PAIR_KEYS if k in a.columns and k in b.columns]
    else:
        keys = list(keys)
        missing = [k for k in keys if k not in a.columns or k not in b.columns]
        if missing:
            raise ValueError(f"paired: keys {missing} are not columns of both row sets")
    for name, df in (("first", a), ("second", b)):
        if df.duplicated(keys).any():
            raise ValueError(f"paired: the {name} rows hold an episode twice (keys {keys})")
    m = a[keys + ["success"]].merge(b[keys + ["success"]], on=keys, suffixes=("_a", "_b"))
    if len(m) == 0 and len(a) and len(b):  # n = 0 reads like 'no difference' (p = 1); say why instead
        differ = [k for k in keys if set(a[k]).isdisjoint(set(b[k]))]
        warnings.warn(f"paired: no episode of the first rows matches one of the second on {keys}"
                      + (f" (no common value of {differ})" if differ else "")
                      + "; two inference settings of the same init states pair on "
                        "keys=('suite', 'task', 'level', 'init_state')", stacklevel=2)
    sa, sb = m["success_a"].astype(bool), m["success_b"].astype(bool)
    only_a, only_b = int((sa & ~sb).sum()), int((~sa & sb).sum())
    return dict(n=len(m), k_a=int(sa.sum()), k_b=int(sb.sum()), only_a=only_a, only_b=only_b,
                p=mcnemar_exact(only_a, only_b))


def fmt_mean(x: Sequence[float], digits: int = 2) -> str:
    """'0.42 +- 0.10 [0.36, 0.48] n=12' (mean +- std [95% t interval of the mean] episodes), or 'not run'."""
    mean, sd, lo, hi, n = mean_ci(x)
    if n == 0:
        return "not run"
    if n == 1:
        return f"{mean:.{digits}f} (n=1, no spread)"
    return f"{mean:.{digits}f} +- {sd:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}] n={n}"


# ---- the paper's pattern, in one sentence ----------------------------------------------------------------------
def pattern_sentence(claim: str, a_name: str, a: Rate | tuple, b_name: str, b: Rate | tuple,
                     higher_is_better: bool = True) -> str:
    """Does the kit show the paper's 'a beats b'? a, b: Rate, or (mean, lo, hi, n) of a per-episode mean.

    Returns one plain sentence: shows the pattern (intervals separate), points that way but the intervals
    overlap, does not show it, or cannot tell (one side not run).
    """
    def parts(x):
        if isinstance(x, Rate):
            return x.p, x.lo, x.hi, x.n
        return x

    (pa, la, ha, na), (pb, lb, hb, nb) = parts(a), parts(b)
    if na == 0 or nb == 0 or pa != pa or pb != pb:
        missing = a_name if na == 0 or pa != pa else b_name
        return f"{claim}: cannot be checked here, {missing} was not run for this measure."
    sign = 1 if higher_is_better else -1
    better = "above" if higher_is_better else "below"
    if sign * (pa - pb) > 0:
        separate = (la > hb) if higher_is_better else (ha < lb)
        if separate and la == la and hb == hb:
            return f"{claim}: the kit shows it ({a_name} {better} {b_name}, 95% intervals separate)."
        return (f"{claim}: the kit points the same way ({a_name} {better} {b_name}) but the 95% intervals "
                f"overlap, so these episode counts cannot tell the two apart.")
    return (f"{claim}: **the kit does not show this pattern** ({a_name} is not {better} {b_name}: "
            f"{_short(pa)} vs {_short(pb)}).")


def _short(v: float) -> str:
    return f"{v:.3g}"


def paper_vs_interval(paper_pct: float, r: Rate) -> str:
    """Where the paper's success (%) lies relative to the kit's 95% interval of `r`, as a verb phrase."""
    x = paper_pct / 100
    if r.lo <= x <= r.hi:
        return "lies inside the kit's interval"
    if x > r.hi:
        return "**lies above** the kit's interval (the kit falls short of it)"
    return "**lies below** the kit's interval (the kit does better than the paper reports)"



def axis_rate(ro: pd.DataFrame, v: str, axis: str) -> Rate:
    """Pooled success rate of variant `v`'s rollout rows on `axis` ('not run' if there are none)."""
    d = ro[(ro["variant"].astype(str) == v) & (ro["axis"] == axis)]
    return rate_of(d) if len(d) else NOT_RUN


# ---- exercise checkers for notebook 08 (expected answers computed by this module) -----------------------------------
@exercise("08.wilson_lo", "Lower end (as a fraction) of the 95% Wilson interval for 7 successes in 10 episodes?",
          tol=0.005)
def _ex_wilson_lo() -> float:
    return wilson(7, 10)[0]


@exercise("08.geo_avg", "Geo Avg (%) of a model with camera 6/20, robot 10/20 and layout 14/20 successes?", tol=0.05)
def _ex_geo_avg() -> float:
    return 100 * mean_of_rates([Rate(6, 20), Rate(10, 20), Rate(14, 20)]).p


@exercise("08.n_needed", "Fewest episodes n for which 0 successes gives a 95% Wilson upper bound below 10%?")
def _ex_n_needed() -> int:
    return next(n for n in range(1, 1000) if wilson(0, n)[1] < 0.10)
