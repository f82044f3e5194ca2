"""Tests of the tables: Wilson intervals, Geo Avg, pattern sentences, missing-CSV messages, from tiny CSVs."""

import math

import numpy as np
import pandas as pd
import pytest

from oawam_lite.evaluate import DIAG_COLUMNS, ROLLOUT_COLUMNS, ROLLOUT_EXTRA, SWAP_COLUMNS, append_rows, attn_columns
from oawam_lite.tables import (
    AXES,
    Rate,
    load_results,
    mean_of_rates,
    mean_rate_ci,
    pattern_sentence,
    wilson,
    write_tables,
)

COLS = ROLLOUT_COLUMNS + ROLLOUT_EXTRA


def _rollouts(variant, axis, k, n, suite="libero_object", level=0, seed=0, lost_every=0):
    """n episode rows of which the first k succeed."""
    return [dict(checkpoint=f"ck/{variant}", variant=variant, suite=suite, task=e % 3, axis=axis, level=level,
                 seed=seed, episode=e, success=e < k, steps=100 if e < k else 280, preset="debug", init_state=e,
                 target_lost=bool(lost_every) and e % lost_every == 0, target_attn=0.5, wall_s=1.0,
                 weights_sha256="0" * 64)
            for e in range(n)]


def test_wilson_known_values_and_invariants():
    lo, hi = wilson(7, 10)
    assert lo == pytest.approx(0.3968, abs=1e-4) and hi == pytest.approx(0.8922, abs=1e-4)  # textbook values
    for k, n in [(0, 5), (3, 7), (10, 10), (1, 100)]:
        lo, hi = wilson(k, n)
        assert 0.0 <= lo <= k / n <= hi <= 1.0
        lo2, hi2 = wilson(n - k, n)  # symmetric under success <-> failure
        assert lo == pytest.approx(1 - hi2) and hi == pytest.approx(1 - lo2)
    assert wilson(0, 10)[0] == 0.0 and wilson(0, 10)[1] > 0.2  # zero successes still has width
    assert wilson(5, 10)[1] - wilson(5, 10)[0] > wilson(50, 100)[1] - wilson(50, 100)[0]  # more episodes: narrower
    assert all(math.isnan(x) for x in wilson(0, 0))
    with pytest.raises(ValueError, match="k <= n"):
        wilson(3, 2)


def test_mean_of_rates_geo_avg():
    r = mean_of_rates([Rate(6, 20), Rate(10, 20), Rate(14, 20)])
    assert r.pct == pytest.approx(50.0)
    assert r.lo < 0.5 < r.hi
    m, lo, hi = mean_rate_ci([6, 10, 14], [20, 20, 20])
    # the mean of three rates is tighter than any one of them alone
    assert hi - lo < wilson(10, 20)[1] - wilson(10, 20)[0]
    assert mean_of_rates([Rate(1, 2), Rate(0, 0)]).n == 0  # a missing axis makes the average 'not run'
    assert str(Rate(0, 0)) == "not run"


def test_pattern_sentence_three_verdicts():
    assert "shows it" in pattern_sentence("c", "A", Rate(19, 20), "B", Rate(1, 20))
    assert "overlap" in pattern_sentence("c", "A", Rate(6, 10), "B", Rate(5, 10))
    assert "does not show" in pattern_sentence("c", "A", Rate(1, 10), "B", Rate(5, 10))
    assert "does not show" in pattern_sentence("c", "A", (0.3, 0.2, 0.4, 9), "B", (0.1, 0.0, 0.2, 9),
                                               higher_is_better=False)
    assert "not run" in pattern_sentence("c", "A", Rate(0, 0), "B", Rate(5, 10))


@pytest.fixture()
def results(tmp_path):
    res = tmp_path / "results"
    rows = _rollouts("V0", "none", 8, 10) + _rollouts("holistic", "none", 9, 10)
    rows += _rollouts("V0", "camera", 6, 20) + _rollouts("V0", "robot", 10, 20) + _rollouts("V0", "layout", 14, 20)
    rows += _rollouts("V0", "noise", 2, 10, lost_every=2) + _rollouts("V1", "camera", 3, 10, level=1)
    append_rows(res / "eval_a.csv", rows, COLS)
    sw = [dict(checkpoint="ck/V0", variant=v, preset="debug", suite="libero_object", task=0, seed=0, episode=e,
               init_state=e, target_slot=1, swap_slot=2, target_name="a", swap_name="b", intervention="address",
               horizon=48, cosine=c + 0.02 * e, residual_norm=0.02, disp_norm=0.2)
          for v, c in (("V0", 0.6), ("V1", 0.1)) for e in range(4)]
    append_rows(res / "swap_binding.csv", sw, SWAP_COLUMNS)
    dg_cols = DIAG_COLUMNS + attn_columns(4)
    dg = [dict({c: 0.1 for c in attn_columns(4)}, checkpoint="ck/V0", variant="V0", preset="debug",
               suite="libero_object", task=0, axis="none", level=0, seed=0, episode=e, queries=3, target_attn=0.4,
               perm_kl=0.02, action_l2=0.01, insertion_drift=0.03) for e in range(3)]
    append_rows(res / "diagnostics.csv", dg, dg_cols)
    return res


def test_write_tables_from_synthetic_csvs(results, tmp_path):
    out = tmp_path / "report"
    items = write_tables(results, out)
    titles = [t for t, _ in items]
    assert any(t.startswith("Table 1") for t in titles) and any(t.startswith("A2") for t in titles)
    for _, rel in items:
        assert (out / rel).exists(), rel
    t1 = (out / "tables/table1_libero.md").read_text()
    assert f"80.0 [{100 * wilson(8, 10)[0]:.1f}, {100 * wilson(8, 10)[1]:.1f}] n=10" in t1
    assert "reported in oa-wam.tex, not measured here" in t1 and "98.9" in t1  # the paper's number, labelled
    assert "is far below" in t1  # 80% vs the paper's 99.0 on libero_object, upper bound < 99%
    t2 = (out / "tables/table2_perturbations.md").read_text()
    geo = mean_of_rates([Rate(6, 20), Rate(10, 20), Rate(14, 20)])
    assert str(geo) in t2 and str(geo).startswith("50.0 [")
    assert "84.3" in t2  # paper's Geo Avg shown beside
    a2 = (out / "tables/a2_swap_binding.md").read_text()
    assert "0.63 +- " in a2 and "n=4" in a2  # mean of 0.60, 0.62, 0.64, 0.66
    assert "OA-WAM (mean pool head)" in a2  # paper's rows
    assert "cannot be checked here, mean-pool was not run" in a2
    a3 = (out / "tables/a3_world_head.md").read_text()
    assert "No kit numbers yet" in a3 and "no-world" in a3  # missing variant: said, not invented
    dgt = (out / "tables/diagnostics.md").read_text()
    # V0 noise rows: 8/10 failures, lost target every 2nd episode -> 5 lost (failures among them: 4 of e=2..9
    # even) ; perturbed rows only: 70 episodes
    ro = load_results(results)["rollouts"][0]
    d = ro[(ro["variant"] == "V0") & (ro["axis"] != "none")]
    perc = 100 * float(((~d["success"]) & d["target_lost"]).mean())
    assert f"{perc:.1f} / " in dgt
    assert (out / "plots/radar_axes.png").stat().st_size > 1000
    assert (out / "plots/camera_sweep.png").exists() and (out / "plots/role_attention.png").exists()


def test_missing_csvs_say_so(tmp_path):
    out = tmp_path / "report"
    items = write_tables(tmp_path / "no_results_here", out)
    for name in ("table1_libero.md", "table2_perturbations.md", "a1_oa_factorial.md", "a2_swap_binding.md",
                 "a4_compose_loss.md", "diagnostics.md", "latency.md"):
        text = (out / "tables" / name).read_text()
        assert "No kit numbers yet" in text, name
        assert "kit, measured" not in text, name  # no kit row was made up
    assert any("not drawn" in t for t, _ in items)
    assert not list((out / "plots").glob("*.png"))


def test_rerun_rows_are_counted_once(tmp_path):
    res = tmp_path / "r"
    rows = _rollouts("V0", "none", 3, 5)
    append_rows(res / "e.csv", rows, COLS)
    append_rows(res / "e.csv", rows, COLS)  # the same episodes again (a rerun appends)
    assert len(pd.read_csv(res / "e.csv")) == 10  # nothing lost on append
    assert len(load_results(res)["rollouts"][0]) == 5


def test_append_rows_refuses_other_header(tmp_path):
    p = tmp_path / "x.csv"
    append_rows(p, _rollouts("V0", "none", 1, 2), COLS)
    with pytest.raises(ValueError, match="x.csv"):
        append_rows(p, [{"a": 1}], ("a",))
    with pytest.raises(ValueError, match="lacks the column"):
        append_rows(p, [{"checkpoint": "c"}], COLS)
    assert len(pd.read_csv(p)) == 2


def test_axes_are_the_papers_seven():
    from oawam_lite.paper import paper_table

    cols = paper_table("libero_plus").columns
    assert all(a in cols for a in AXES) and len(AXES) == 7
    assert np.isclose(paper_table("libero_plus").set_index("method").loc["OA-WAM", ["camera", "robot", "layout"]]
                      .mean(), 84.3, atol=0.06)
