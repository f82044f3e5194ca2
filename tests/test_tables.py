"""Tests of the tables: Wilson intervals, Geo Avg, pattern sentences, missing-CSV messages, from tiny CSVs."""

import math

import numpy as np
import pandas as pd
import pytest

from oawam_lite.metrics import swap_cosine
from oawam_lite.results import (
    DIAG_COLUMNS,
    ROLLOUT_COLUMNS,
    ROLLOUT_EXTRA,
    SWAP_COLUMNS,
    append_rows,
    attn_columns,
    load_results,
)
from oawam_lite.sim.perturb import AXES
from oawam_lite.stats import (
    Z95,
    Rate,
    betainc_reg,
    mean_ci,
    mean_of_rates,
    mean_rate_ci,
    paper_vs_interval,
    pattern_sentence,
    t_cdf,
    t_quantile,
    wilson,
)
from oawam_lite.tables import (
    SWAP_MOVE_FLOOR_M,
    swap_moved,
    table1,
    table2,
    table_a1,
    table_a2,
    table_a3,
    table_a4,
    table_diagnostics,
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
               horizon=48, cosine=c + 0.02 * e, residual_norm=0.02, disp_norm=0.2, weights_sha256="ab")
          for v, c in (("V0", 0.6), ("V1", 0.1)) for e in range(4)]
    append_rows(res / "swap_binding.csv", sw, SWAP_COLUMNS)
    dg_cols = DIAG_COLUMNS + attn_columns(4)
    dg = [dict({c: 0.1 for c in attn_columns(4)}, checkpoint="ck/V0", variant="V0", preset="debug",
               suite="libero_object", task=0, axis="none", level=0, seed=0, episode=e, queries=3, target_attn=0.4,
               perm_kl=0.02, action_l2=0.01, insertion_drift=0.03, weights_sha256="ab") for e in range(3)]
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
    # 80% vs the paper's 99.0 on libero_object: the kit's upper bound is below 99%, so the paper's number lies
    # *above* the kit's interval (this line used to assert the old, inverted "is far below")
    assert "**lies above** the kit's interval" in t1 and "is far below" not in t1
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


def test_four_suite_rows_are_table_1s_own_row_and_no_other_tables(results, tmp_path):
    """The lite4 policy's rows (results/four_suites/) get their own Table 1 row with all four suites and the
    unweighted average, and are pooled into no other table's V0 (Table 2, A1 read the lite preset's rows)."""
    from oawam_lite.results import FOUR_SUITE_FOLDER

    items = write_tables(results, tmp_path / "a")
    before = (tmp_path / "a/tables/a1_oa_factorial.md").read_text()
    assert "has no rows yet" in (tmp_path / "a/tables/table1_libero.md").read_text()
    assert not (tmp_path / "a/plots/per_task_four_suites.png").exists()  # the lite rows are not the four-suite plot's
    assert any("success per task" in t and "not drawn" in t for t, _ in items)
    rows = []
    for i, suite in enumerate(("libero_spatial", "libero_object", "libero_goal", "libero_10")):
        rows += [dict(r, suite=suite, checkpoint="ck/lite4_V0", preset="lite4") for r in _rollouts("V0", "none", 2 + 2 * i, 10)]
    append_rows(results / FOUR_SUITE_FOLDER / "eval_V0_four.csv", rows, COLS)
    items = write_tables(results, tmp_path / "b")
    assert (tmp_path / "b/plots/per_task_four_suites.png").stat().st_size > 1000
    assert ("Plot: success per task, the four-suite policies (lite4)", "plots/per_task_four_suites.png") in items
    t1 = (tmp_path / "b/tables/table1_libero.md").read_text()
    line = next(x for x in t1.splitlines() if "all four suites (lite4)" in x and x.startswith("| V0"))
    for k in (2, 4, 6, 8):
        assert f"{10 * k:.1f} [{100 * wilson(k, 10)[0]:.1f}, {100 * wilson(k, 10)[1]:.1f}] n=10" in line
    assert str(mean_of_rates([Rate(k, 10) for k in (2, 4, 6, 8)])) in line
    assert "libero_goal (V0 trained on all four suites (lite4))" in t1 and "has no rows yet" not in t1
    assert "four_suites/eval_V0_four.csv" in t1
    assert (tmp_path / "b/tables/a1_oa_factorial.md").read_text() == before  # not pooled into the lite V0


def test_missing_csvs_say_so(tmp_path):
    out = tmp_path / "report"
    items = write_tables(tmp_path / "no_results_here", out)
    for name in ("table1_libero.md", "table2_perturbations.md", "a1_oa_factorial.md", "a2_swap_binding.md",
                 "a4_compose_loss.md", "diagnostics.md", "latency.md", "attribution.md", "roles_four_suites.md"):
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


def test_learning_curve_rows_stay_out_of_the_tables(tmp_path):
    """Snapshots of a variant (rows under learning_curve/), studies of another inference setting (studies/) and
    the family being retrained on other demos (regen/) must not mix into the shipped checkpoint's rate."""
    res = tmp_path / "r"
    append_rows(res / "eval_V0.csv", _rollouts("V0", "none", 1, 4), COLS)
    append_rows(res / "learning_curve" / "eval_V0_step500.csv", _rollouts("V0", "none", 4, 4), COLS)
    append_rows(res / "studies" / "eval_V0_replan8.csv", _rollouts("V0", "none", 4, 4), COLS)
    append_rows(res / "regen" / "eval_V0_libero_object.csv", _rollouts("V0", "none", 3, 4), COLS)  # other data
    ro = load_results(res)["rollouts"][0]
    assert len(ro) == 4 and int(ro["success"].sum()) == 1


def test_append_rows_refuses_other_header(tmp_path):
    p = tmp_path / "x.csv"
    append_rows(p, _rollouts("V0", "none", 1, 2), COLS)
    with pytest.raises(ValueError, match="x.csv"):
        append_rows(p, [{"a": 1}], ("a",))
    with pytest.raises(ValueError, match="lacks the column"):
        append_rows(p, [{"checkpoint": "c"}], COLS)
    assert len(pd.read_csv(p)) == 2


def test_rows_record_the_host_but_a_file_written_before_keeps_its_header(tmp_path):
    from oawam_lite.results import _done_episodes, load_results, rollout_columns

    old, new = tmp_path / "r" / "old.csv", tmp_path / "r" / "new.csv"
    append_rows(old, _rollouts("V0", "none", 1, 2), COLS)  # a file from before rows recorded the host
    assert rollout_columns(old) == COLS and rollout_columns(new) == COLS + ("host",)
    lp = COLS + ("source", "task_file", "lp_params", "error")  # LIBERO-plus's rows: the host after their own columns
    assert rollout_columns(new, lp) == lp + ("host",)
    append_rows(old, [dict(r, episode=7, host="h") for r in _rollouts("V0", "none", 1, 1)], rollout_columns(old))
    append_rows(new, [dict(r, host="h") for r in _rollouts("V1", "none", 1, 2)], rollout_columns(new))
    assert list(pd.read_csv(old).columns) == list(COLS) and len(pd.read_csv(old)) == 3
    assert list(pd.read_csv(new).columns) == list(COLS) + ["host"]
    # both kinds resume (the episodes they hold are found) and read back together, the old rows with no host
    assert len(_done_episodes(old, "0" * 64)) == 3 and len(_done_episodes(new, "0" * 64)) == 2
    ro = load_results(tmp_path / "r")["rollouts"][0]
    assert len(ro) == 5 and ro["host"].isna().sum() == 3 and set(ro["host"].dropna()) == {"h"}


def test_axes_are_the_papers_seven():
    from oawam_lite.paper import paper_table

    cols = paper_table("libero_plus").columns
    assert all(a in cols for a in AXES) and len(AXES) == 7
    assert np.isclose(paper_table("libero_plus").set_index("method").loc["OA-WAM", ["camera", "robot", "layout"]]
                      .mean(), 84.3, atol=0.06)


# ---- Student's t for means of per-episode values --------------------------------------------------------------
def test_t_quantile_known_values():
    for df, q in ((1, 12.706), (2, 4.303), (4, 2.776), (9, 2.262), (30, 2.042)):  # textbook t_{0.975, df}
        assert t_quantile(0.975, df) == pytest.approx(q, abs=1e-3)
    assert t_quantile(0.995, 4) == pytest.approx(4.604, abs=1e-3)
    assert t_quantile(0.95, 10) == pytest.approx(1.812, abs=1e-3)
    assert t_quantile(0.025, 4) == pytest.approx(-t_quantile(0.975, 4))  # symmetric
    assert t_quantile(0.5, 3) == 0.0
    assert t_quantile(0.975, 1e7) == pytest.approx(Z95, abs=1e-5)  # tends to the normal quantile
    for df in (1, 3.5, 20):
        for p in (0.6, 0.9, 0.99):
            assert t_cdf(t_quantile(p, df), df) == pytest.approx(p, abs=1e-10)
    assert betainc_reg(2, 3, 0.4) == pytest.approx(0.5248, abs=1e-12)  # 1 - (1-x)^3 (1 + 3x): closed form
    with pytest.raises(ValueError):
        t_quantile(1.0, 3)
    with pytest.raises(ValueError):
        t_quantile(0.9, 0)


def test_t_quantile_matches_scipy_where_installed():
    stats = pytest.importorskip("scipy.stats")
    for df in (1, 2, 3, 5, 8, 13, 50, 0.7):
        for p in (0.51, 0.75, 0.9, 0.975, 0.999):
            assert t_quantile(p, df) == pytest.approx(float(stats.t.ppf(p, df)), rel=1e-9)


def test_mean_ci_uses_student_t_not_1_96():
    x = [0.1, 0.3, 0.2, 0.5, 0.4]
    mean, sd, lo, hi, n = mean_ci(x)
    assert n == 5 and mean == pytest.approx(0.3)
    assert hi - mean == pytest.approx(2.776445 * sd / math.sqrt(5), rel=1e-6)  # t_{0.975, 4}, not 1.96
    mean, sd, lo, hi, n = mean_ci([0.6, 0.8])
    assert hi - lo == pytest.approx(2 * 12.7062 * sd / math.sqrt(2), rel=1e-4)  # n = 2: t_{0.975, 1}
    assert math.isnan(mean_ci([0.5])[2]) and mean_ci([])[4] == 0
    # success rates keep their Wilson interval
    r = Rate(7, 10)
    assert (r.lo, r.hi) == wilson(7, 10)


# ---- swap binding: only episodes the swap moved count -----------------------------------------------------------
def _swap_rows(variant, residuals, cosines, intervention="address"):
    return [dict(checkpoint=f"ck/{variant}", variant=variant, preset="debug", suite="libero_object", task=0, seed=0,
                 episode=e, init_state=e, target_slot=1, swap_slot=2, target_name="a", swap_name="b",
                 intervention=intervention, horizon=48, cosine=c, residual_norm=rn, disp_norm=0.2, weights_sha256="ab")
            for e, (rn, c) in enumerate(zip(residuals, cosines, strict=True))]


def test_swap_floor_is_1_cm_in_the_units_of_residual_norm():
    assert SWAP_MOVE_FLOOR_M == 0.01
    # evaluate.swap_cosine's residual norm: a 2 cm shift of the whole swapped path gives 0.02 (metres)
    orig = np.zeros((6, 3))
    _, rn, _ = swap_cosine(orig, orig + [0.02, 0.0, 0.0], np.zeros(3), np.array([0.2, 0.0, 0.0]))
    assert rn == pytest.approx(0.02)
    d = pd.DataFrame({"residual_norm": [rn, 0.005, 0.01, float("nan")]})
    assert swap_moved(d).tolist() == [True, False, False, False]  # strictly above the floor; NaN did not move


def _render(res):
    """The kit's tables from the result folder `res` (no plots)."""
    R = load_results(res)
    (ro, n_ro), (sw, n_sw), (dg, n_dg) = R["rollouts"], R["swap"], R["diag"]
    j = ", ".join
    return {"t1": table1(ro, n_ro, res), "t2": table2(ro, n_ro, res), "a1": table_a1(ro, sw, [j(n_ro), j(n_sw)], res),
            "a2": table_a2(sw, n_sw, res), "a3": table_a3(ro, n_ro, res), "a4": table_a4(ro, dg, n_ro, n_dg, res),
            "diag": table_diagnostics(ro, dg, sw, [j(n_ro), j(n_dg), j(n_sw)], res)}


def test_swap_binding_counts_only_moved_episodes(tmp_path):
    res = tmp_path / "r"
    # V0: two episodes moved (2-3 cm), two barely (< 1 cm) with cosines that must not count
    sw = _swap_rows("V0", [0.02, 0.03, 0.004, 0.009], [0.8, 0.9, -0.9, -0.7])
    # V1: the arm never reacts (sub-mm residuals), yet its raw cosines are high: it must get no cosine
    sw += _swap_rows("V1", [3e-4, 5e-5, 2e-4], [0.95, 0.94, 0.93])
    append_rows(res / "swap_binding.csv", sw, SWAP_COLUMNS)
    append_rows(res / "eval.csv", _rollouts("V0", "none", 3, 4) + _rollouts("V1", "none", 1, 4), COLS)
    out = _render(res)
    a2 = out["a2"]
    v0 = next(line for line in a2.splitlines() if "| V0 |" in line)
    v1 = next(line for line in a2.splitlines() if "| V1 |" in line)
    assert "0.85 +- 0.07" in v0 and "n=2" in v0  # mean of 0.8, 0.9 only
    assert str(Rate(2, 4)) in v0  # 2 of 4 episodes moved, with its Wilson interval
    assert "did not move" in v1 and "0/3" in v1 and str(Rate(0, 3)) in v1
    assert "0.9" not in v1.split("|")[3]  # no cosine in V1's swap_binding cell
    # the pattern sentence does not score a variant that did not react
    claim = next(line for line in a2.splitlines() if "binds far more than OA-WAM (V1" in line)
    assert "cannot be compared here" in claim and "V1 (0/3 episodes moved > 1 cm)" in claim
    assert "0.85 over the 2/4 episodes that moved" in claim and "shows it" not in claim
    a1 = out["a1"]
    assert "(moved 2/4)" in next(line for line in a1.splitlines() if line.startswith("| V0 |"))
    assert "did not move" in next(line for line in a1.splitlines() if line.startswith("| V1 |"))
    assert "V0 above V1 on swap binding" in a1 and "the kit shows it" not in a1
    diag = out["diag"]
    assert "(moved 2/4)" in next(line for line in diag.splitlines() if line.startswith("| V0 |"))
    row = next(line for line in diag.splitlines() if line.startswith("| V1 |"))
    assert "did not move" in row and "0.94" not in row


def test_a2_says_when_v0_did_not_move(tmp_path):
    res = tmp_path / "r"
    append_rows(res / "swap_binding.csv", _swap_rows("V0", [1e-4, 2e-4], [0.1, 0.2])
                + _swap_rows("V1", [0.05, 0.04], [0.3, 0.1]), SWAP_COLUMNS)
    a2 = _render(res)["a2"]
    assert "The kit's V0 did not move under the swap (0/2 episodes moved more than 1 cm)" in a2
    assert "well below the paper's" not in a2  # no cosine of V0 is quoted
    claim = next(line for line in a2.splitlines() if "binds far more than OA-WAM (V1" in line)
    assert "V0 (0/2 episodes moved > 1 cm)" in claim and "V1: 0.20 over the 2/2 episodes that moved" in claim


# ---- permutation KL / action L2: zero by construction -----------------------------------------------------------
def _diag_rows(variant, perm_kl, action_l2, n=3):
    return [dict({c: 0.1 for c in attn_columns(4)}, checkpoint=f"ck/{variant}", variant=variant, preset="debug",
                 suite="libero_object", task=0, axis="none", level=0, seed=0, episode=e, queries=3, target_attn=0.4,
                 perm_kl=perm_kl, action_l2=action_l2, insertion_drift=0.03 + 0.01 * e, weights_sha256="ab")
            for e in range(n)]


def test_perm_kl_and_action_l2_are_noted_as_zero_by_construction(tmp_path):
    res = tmp_path / "r"
    append_rows(res / "diagnostics.csv", _diag_rows("V0", 0.0, 0.0) + _diag_rows("no-compose", 1e-7, 0.0),
                DIAG_COLUMNS + attn_columns(4))
    append_rows(res / "eval.csv", _rollouts("V0", "layout", 3, 4) + _rollouts("no-compose", "layout", 1, 4), COLS)
    out = _render(res)
    diag = out["diag"]
    assert "| perm_kl \u2020 | action_l2_m \u2020 |" in diag
    assert "\u2020 Permutation KL and action L2: **zero by construction, not a finding.**" in diag
    assert "Not zero here" not in diag
    a4 = out["a4"]
    assert "perm_kl \u2020" in a4 and "zero by construction" in a4
    kl = next(line for line in a4.splitlines() if "lowers permutation KL" in line)
    assert "cannot be checked here" in kl and "0 by construction" in kl
    assert "does not show" not in kl and "points the same way" not in kl
    drift = next(line for line in a4.splitlines() if "lowers insertion drift" in line)
    assert "cannot be checked" not in drift  # insertion drift is a real measurement: still compared


def test_non_zero_perm_kl_is_flagged_not_reported(tmp_path):
    res = tmp_path / "r"
    append_rows(res / "diagnostics.csv", _diag_rows("V0", 0.02, 0.0) + _diag_rows("no-compose", 0.0, 0.0),
                DIAG_COLUMNS + attn_columns(4))
    out = _render(res)
    assert "**Not zero here: V0 perm_kl up to 0.02.**" in out["diag"]
    assert "V0 action_l2" not in out["diag"]
    kl = next(line for line in out["a4"].splitlines() if "lowers permutation KL" in line)
    assert "by construction" not in kl  # a non-zero value is compared (and flagged in the note)


# ---- Table 1: the paper's number against the kit's interval, both ways ------------------------------------------
def test_paper_vs_interval_reads_the_right_way_in_both_directions(tmp_path):
    assert paper_vs_interval(99.0, Rate(8, 10)).startswith("**lies above**")  # kit 80% [49, 94]: paper above
    assert paper_vs_interval(95.9, Rate(100, 100)).startswith("**lies below**")  # kit [96.3, 100]: paper below
    assert paper_vs_interval(70.0, Rate(7, 10)) == "lies inside the kit's interval"
    res = tmp_path / "r"
    append_rows(res / "eval.csv", _rollouts("V0", "none", 8, 10)
                + _rollouts("V0", "none", 100, 100, suite="libero_10"), COLS)
    t1 = _render(res)["t1"]
    obj = next(line for line in t1.splitlines() if line.startswith("- libero_object (V0 trained on libero_object (debug)):"))
    lon = next(line for line in t1.splitlines() if line.startswith("- libero_10 (V0 trained on libero_object (debug)):"))
    assert "the paper reports 99.0%" in obj and "**lies above** the kit's interval" in obj
    assert "this gap is expected" in obj  # the explanation of a shortfall goes with the shortfall only
    assert "the paper reports 95.9%" in lon and "**lies below** the kit's interval" in lon
    assert "does better than the paper reports" in lon and "this gap is expected" not in lon


# ---- the paper's numbers in pattern sentences come from its CSVs ------------------------------------------------
def test_pattern_sentences_read_the_papers_numbers_from_its_csvs(tmp_path, monkeypatch):
    from oawam_lite.paper import paper_table

    changes = {  # table: [(row name column value, column, new value)]; the new values appear nowhere else
        "libero_plus": [("OA-WAM", "avg", 81.7), ("OA-WAM", "geo_avg", 86.2), ("OA-WAM", "noise", 71.3),
                        ("OA-WAM", "light", 94.2), ("pi0.5", "geo_avg", 78.8)],
        "libero_simpler": [("OA-WAM", "libero_avg", 96.4), ("OA-WAM", "libero_object", 98.1)],
        "ablation_oa": [("V0 (full OA-WAM)", "lp_camera", 81.9), ("V1 (mask off; hook on)", "swap_binding", 0.23)],
        "swap_binding": [("OA-WAM (full)", "swap_binding", 0.77), ("OA-WAM (V1; mask off)", "swap_binding", 0.29),
                         ("OA-WAM (mean pool head)", "swap_binding", 0.28), ("WorldVLA", "swap_binding", 0.11)],
        "ablation_world_head": [("with world (ours)", "libero", 96.9), ("action only", "lp_camera", 72.1)],
        "ablation_compose": [("full (ours)", "perm_kl", 0.03), ("none", "insertion_drift", 0.17),
                             ("full (ours)", "lp_layout", 83.3)],
        "diagnostics": [("OA-WAM", "target_attn", 0.71), ("OA-WAM", "perception_failure_pct", 4.4),
                        ("OA-WAM", "policy_failure_pct", 8.8)],
    }
    paper_dir = tmp_path / "paper_tables"
    paper_dir.mkdir()
    for name in ("libero_plus", "libero_simpler", "ablation_oa", "swap_binding", "ablation_world_head",
                 "ablation_compose", "diagnostics"):
        df = paper_table(name)
        key = "method" if "method" in df.columns else df.columns[0]
        for row, col, val in changes.get(name, []):
            assert (df[key] == row).sum() == 1, (name, row)
            df.loc[df[key] == row, col] = val
        df.to_csv(paper_dir / f"{name}.csv", index=False)
    monkeypatch.setattr("oawam_lite.paper.paper_tables_dir", lambda: paper_dir)

    res = tmp_path / "r"
    rows = _rollouts("V0", "none", 8, 10) + _rollouts("holistic", "none", 7, 10) + _rollouts("no-world", "none", 6, 10)
    for v in ("V0", "holistic"):
        rows += _rollouts(v, "camera", 5, 10) + _rollouts(v, "robot", 5, 10) + _rollouts(v, "layout", 5, 10)
    rows += _rollouts("V0", "light", 8, 10) + _rollouts("V0", "noise", 2, 10, lost_every=2)
    rows += _rollouts("V1", "camera", 3, 10) + _rollouts("V2", "camera", 2, 10) + _rollouts("V3", "camera", 4, 10)
    rows += _rollouts("no-world", "camera", 3, 10) + _rollouts("no-compose", "layout", 4, 10)
    append_rows(res / "eval.csv", rows, COLS)
    sw = []
    for v, c in (("V0", 0.6), ("V1", 0.2), ("V2", 0.1), ("V3", 0.3), ("mean-pool", 0.1), ("holistic", 0.0)):
        sw += _swap_rows(v, [0.02, 0.03, 0.04], [c, c + 0.05, c + 0.1])
    append_rows(res / "swap_binding.csv", sw, SWAP_COLUMNS)
    append_rows(res / "diagnostics.csv", _diag_rows("V0", 0.0, 0.0) + _diag_rows("no-compose", 0.0, 0.0),
                DIAG_COLUMNS + attn_columns(4))
    out = _render(res)
    pattern = {k: v.split("## Pattern check", 1)[1] for k, v in out.items()}
    expect = {
        "t1": ["the paper reports 98.1% for OA-WAM"],
        "t2": ["(LP avg 81.7 vs LIBERO 96.4)", "the paper's drop (14.7 points)", "(Geo Avg 86.2 vs <= 78.8 for every",
               "(71.3 vs light 94.2)"],
        "a1": ["V0 above V1 on LP camera (81.9 vs 67.2)", "V0 above V1 on swap binding (0.87 vs 0.23)",
               "V1 above V2 on swap binding (0.23 vs 0.06)"],
        "a2": ["(0.77 vs 0.29)", "(0.77 vs 0.28)", "(0.77 vs <= 0.11 for every holistic method)"],
        "a3": ["in distribution (96.9 vs 95.6)", "on LP camera (80.5 vs 72.1)"],
        "a4": ["permutation KL (0.03 vs 0.21)", "insertion drift (0.05 vs 0.17)", "LP layout (83.3 vs 78.5)"],
        "diag": ["puts 0.71 of its mass", "(4.4% perception vs 8.8% policy)"],
    }
    for k, needles in expect.items():
        for needle in needles:
            assert needle in pattern[k], (k, needle, out[k])
    stale = {"t2": ["83.9 vs", "vs LIBERO 97.8", "84.3 vs", "<= 79.5", "(75.6", "light 96.5", "15 points"],
             "a2": ["(0.87 vs", "vs 0.19", "<= 0.09"], "a3": ["(97.8 vs", "vs 73.4"],
             "a4": ["(0.04 vs", "vs 0.19)", "(82.8 vs"], "diag": ["0.81 of", "3.4% perception", "7.2% policy"]}
    for k, olds in stale.items():
        for old in olds:
            assert old not in pattern[k], (k, old)


def test_paired_comparison_matches_episodes_and_gives_the_exact_mcnemar_p():
    from oawam_lite.stats import mcnemar_exact, paired

    assert mcnemar_exact(0, 0) == 1.0 and mcnemar_exact(3, 3) == 1.0
    assert mcnemar_exact(0, 6) == pytest.approx(2 / 64)  # both tails of Bin(6, 1/2) at the extreme
    assert mcnemar_exact(5, 1) == mcnemar_exact(1, 5)
    base = dict(suite="libero_object", axis="none", level=0, seed=0, episode=0)
    a = pd.DataFrame([dict(base, task=t, init_state=i, success=s) for t, i, s in
                      ((0, 0, True), (0, 1, True), (1, 0, False), (1, 1, True), (2, 0, True))])
    b = pd.DataFrame([dict(base, task=t, init_state=i, success=s) for t, i, s in
                      ((0, 1, False), (0, 0, True), (1, 0, True), (1, 1, False))])  # no (2, 0): not paired
    r = paired(a, b)
    assert (r["n"], r["k_a"], r["k_b"], r["only_a"], r["only_b"]) == (4, 3, 2, 2, 1)
    assert r["p"] == pytest.approx(mcnemar_exact(2, 1))
    with pytest.raises(ValueError, match="first rows hold an episode twice"):
        paired(pd.concat([a, a]), b)
    # two inference settings of the same init states: another axis (and seed) pairs nothing unless keys say so
    b2 = b.assign(axis="replan8", seed=7)
    with pytest.warns(UserWarning, match=r"no common value of \['axis', 'seed'\]"):
        assert paired(a, b2)["n"] == 0
    r2 = paired(a, b2, keys=("suite", "task", "level", "init_state"))
    assert (r2["n"], r2["only_a"], r2["only_b"]) == (4, 2, 1)
    with pytest.raises(ValueError, match="not columns of both"):
        paired(a, b2, keys=("suite", "camera"))


def test_learning_curves_plot_the_rates_of_their_rows(tmp_path):
    from oawam_lite.plots import plot_learning_curves

    def rows(k, n):
        return pd.DataFrame(dict(success=[True] * k + [False] * (n - k)))

    pts = plot_learning_curves({"Stage-II updates": {"V0": [(4000, rows(59, 100)), (2000, rows(30, 100))]},
                                "demos per task": {"V0": [(10, rows(4, 10))]}}, tmp_path / "lc.png")
    assert (tmp_path / "lc.png").stat().st_size > 1000
    first = pts[pts["panel"] == "Stage-II updates"]
    assert list(first["x"]) == [2000, 4000] and list(first["k"]) == [30, 59]  # sorted by x, counts from the rows
    assert pts.iloc[-1][["k", "n", "pct"]].tolist() == [4, 10, 40.0] and pts.iloc[-1]["lo"] < 40 < pts.iloc[-1]["hi"]
    with pytest.raises(ValueError, match="point without rows"):
        plot_learning_curves({"u": {"V0": [(1, rows(0, 0))]}}, tmp_path / "x.png")


def test_table2_shows_liberoplus_task_files_beside_the_kit_axes(tmp_path):
    res = tmp_path / "r"
    rows = _rollouts("V0", "none", 8, 10) + _rollouts("V0", "camera", 6, 20)
    append_rows(res / "eval_V0.csv", rows, COLS)
    lp = _rollouts("V0", "liberoplus_camera", 1, 4) + _rollouts("V0", "liberoplus_robot", 0, 3)
    append_rows(res / "liberoplus" / "eval_V0.csv", lp, COLS)
    t2 = _render(res)["t2"]
    kit, _, lp_part = t2.partition("## The same policies on LIBERO-plus's own task files")
    assert lp_part, "no LIBERO-plus section"
    v0 = next(line for line in lp_part.splitlines() if line.startswith("| V0 |"))
    assert str(Rate(1, 4)) in v0 and str(Rate(0, 3)) in v0  # its own rows, not the kit's camera rows
    assert str(Rate(6, 20)) not in v0 and "cannot run here" in v0  # light: no rows, and why
    assert "liberoplus/eval_V0.csv" in lp_part and "scene XML" in lp_part
    kit_v0 = next(line for line in kit.splitlines() if line.startswith("| V0 |"))
    assert str(Rate(6, 20)) in kit_v0 and str(Rate(1, 4)) not in kit_v0  # the kit's table keeps its own rows
    assert "outside the paper's seven" not in t2  # LIBERO-plus rows are shown, not listed as unknown axes
    src = next(line for line in kit.splitlines() if line.startswith("Source:"))
    assert src.startswith("Source: 20 rows of `eval_V0.csv`")  # the kit's camera rows, not LIBERO-plus's 7 as well
    # without LIBERO-plus rows there is no such section
    res2 = tmp_path / "r2"
    append_rows(res2 / "eval_V0.csv", rows, COLS)
    assert "LIBERO-plus's own task files" not in _render(res2)["t2"]


def _ck(root, name, **config):
    """A checkpoint folder with only the meta.json the attribution table reads (its config's perception fields)."""
    import json

    d = root / name
    d.mkdir(parents=True)
    (d / "meta.json").write_text(json.dumps({"preset": "debug", "variant": name.split("_")[0], "config": config}))
    return str(d)


def _cam_rows(ck, variant, k, n, axis="camera", level=1):
    rows = _rollouts(variant, axis, k, n, level=level)
    for r in rows:
        r["checkpoint"] = ck
    return rows


def test_attribution_splits_the_oa_constraint_from_the_privileged_inputs(tmp_path):
    from oawam_lite.results import NONPRIV_FOLDER
    from oawam_lite.stats import diff_ci
    from oawam_lite.tables import table_attribution

    cks = tmp_path / "ck"
    v0 = _ck(cks, "V0_priv", pose_source="sim")
    v2 = _ck(cks, "V2_priv")  # records no perception field: trained before the fields, i.e. with the defaults
    v0c = _ck(cks, "V0_cam", pose_source="camera", slot_source="sim", roles_from="bddl")
    wrong = _ck(cks, "V2_claims_nonpriv", pose_source="sim")
    res = tmp_path / "results"
    cols = COLS
    append_rows(res / "eval_V0.csv", _cam_rows(v0, "V0", 40, 50) + _cam_rows(v0, "V0", 45, 50, axis="none"), cols)
    append_rows(res / "eval_V2.csv", _cam_rows(v2, "V2", 20, 50) + _cam_rows(v2, "V2", 44, 50, axis="none"), cols)
    append_rows(res / NONPRIV_FOLDER / "eval_V0_cam.csv", _cam_rows(v0c, "V0", 10, 50), cols)
    append_rows(res / NONPRIV_FOLDER / "eval_V2_wrong.csv", _cam_rows(wrong, "V2", 50, 50), cols)

    ro, _ = load_results(res)["rollouts"]
    assert set(ro["checkpoint"]) == {v0, v2}  # the non-privileged folder never enters the privileged tables
    ro_np, _ = load_results(res / NONPRIV_FOLDER)["rollouts"]
    text = table_attribution(ro, ro_np, res)

    assert "| V0 | privileged (sim pose, every sim object, BDDL roles) | 90.0" in text
    assert "| V0 | pose_source=camera | not run | 20.0" in text  # its camera 1 cell: 10/50
    assert "| V2 | privileged" in text
    # the OA constraint at the privileged inputs: camera 40/50 - 20/50, with Newcombe's interval
    d, lo, hi = diff_ci(Rate(40, 50), Rate(20, 50))
    assert "| OA constraint: V0 - V2 | privileged (sim pose, every sim object, BDDL roles) | +2.0" in text
    assert f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}] (n 50 vs 50); paired on 50: 20 vs 0" in text
    # the privileged inputs for V0 on the camera axis: 40/50 against 10/50
    d, lo, hi = diff_ci(Rate(40, 50), Rate(10, 50))
    assert f"| privileged inputs, V0 | privileged - pose_source=camera | not run | {d:+.1f} [{lo:+.1f}" in text
    # rows filed as non-privileged whose checkpoint records the privileged inputs are left out, by name
    assert f"Left out: 50 rows under `{NONPRIV_FOLDER}/`" in text and wrong in text
    assert "Not measured yet: V2 (non-privileged)" in text
    assert "LP camera 60.5 -> 80.5" in text  # the paper's numbers, read from its CSV, labelled as the paper's


def test_attribution_counts_the_episodes_a_switch_changes(tmp_path):
    import pandas as pd

    from oawam_lite.results import NONPRIV_FOLDER
    from oawam_lite.same_inputs import COLUMNS
    from oawam_lite.tables import table_attribution

    cks = tmp_path / "ck"
    v0 = _ck(cks, "V0_priv")
    v0v = _ck(cks, "V0_vis", slot_source="visible")
    res = tmp_path / "results"
    append_rows(res / "eval_V0.csv", _cam_rows(v0, "V0", 40, 50), COLS)
    append_rows(res / NONPRIV_FOLDER / "eval_V0_vis.csv", _cam_rows(v0v, "V0", 38, 50), COLS)
    # the check: episode 38's first frame reads other inputs under the switch, the other 49 the same
    rows = [dict(setting="slot_source=visible", against="privileged", where="demo", suite="libero_object", task=0, axis="none", level=0,
                 episode="d0", differs="", unseen="", warning="")]
    rows += [dict(setting="slot_source=visible", against="privileged", where="eval", suite="libero_object", task=e % 3, axis="camera",
                  level=1, episode=e, differs="slot_names" if e == 38 else "", unseen="milk_1" if e == 38 else "",
                  warning="") for e in range(50)]
    pd.DataFrame(rows, columns=COLUMNS).to_csv(res / NONPRIV_FOLDER / "inputs.csv", index=False)
    ro, _ = load_results(res)["rollouts"]
    ro_np, _ = load_results(res / NONPRIV_FOLDER)["rollouts"]
    assert len(ro_np) == 50  # the check's CSV is not read as rollout rows
    text = table_attribution(ro, ro_np, res)
    assert "## Which episodes a switch changes" in text
    assert "| slot_source=visible | privileged | camera 1 | 50 | 1 | 1 |" in text and "| training demos | 1 | 0 | 0 |" in text
    # init 38 is left out (its inputs changed); init 39 succeeded with the privileged inputs only: 48 of 49 match
    assert ("V0, slot_source=visible: of its 49 episodes whose first frame reads the inputs of privileged, 48 give the "
            "privileged row's success (48 also its steps)") in text
    assert "'init_state': 39" in text


def test_attribution_without_rows_says_what_to_run(tmp_path):
    from oawam_lite.tables import table_attribution

    empty = load_results(tmp_path)["rollouts"][0]
    text = table_attribution(empty, empty, tmp_path)
    assert "No kit numbers yet" in text and "| V0 |" not in text


def _goal_rows(ck, task, k, inits):
    """libero_goal rows of lite4 V0 `ck` on `task`, init states `inits`, the first k of them solved."""
    return [dict(checkpoint=ck, variant="V0", suite="libero_goal", task=task, axis="none", level=0, seed=0, episode=i,
                 success=j < k, steps=150 if j < k else 300, preset="lite4", init_state=i, target_lost=False,
                 target_attn=0.5, wall_s=1.0, weights_sha256="0" * 64) for j, i in enumerate(inits)]


def test_roles_four_suites_compares_the_same_episodes_and_splits_the_changed_tasks(tmp_path):
    from oawam_lite.results import FOUR_SUITE_FOLDER, NONPRIV_FOLDER
    from oawam_lite.same_inputs import COLUMNS
    from oawam_lite.tables import ROLES4_SETTING, table_roles_four_suites

    cks = tmp_path / "ck"
    bddl = _ck(cks, "V0_bddl", roles_from="bddl")
    instr = _ck(cks, "V0_instr", roles_from="instruction")
    res = tmp_path / "results"
    four = res / FOUR_SUITE_FOLDER
    append_rows(four / "eval_V0_libero_goal.csv",
                _goal_rows(bddl, 3, 10, range(10)) + _goal_rows(bddl, 4, 5, range(10)) + _goal_rows(bddl, 5, 6, range(10)),
                COLS)
    # the BDDL model: task 3 (roles changed) 10 of 10, tasks 4 and 5 (unchanged) 5 and 6 of 10; the retrained model:
    # 2, 5 and 2 of 10, and one episode the BDDL model never ran (init 10, solved), which the comparison must leave out
    append_rows(four / NONPRIV_FOLDER / "eval_V0_roles_from-instruction_libero_goal.csv",
                _goal_rows(instr, 3, 2, range(10)) + _goal_rows(instr, 4, 5, range(10))
                + _goal_rows(instr, 4, 1, [10]) + _goal_rows(instr, 5, 2, range(10)), COLS)
    rows = [dict(setting=ROLES4_SETTING, against="privileged", where="demo", suite="libero_goal", task=t, axis="none",
                 level=0, episode=f"d{t}", differs="slot_names" if t == 3 else "", unseen="", warning="")
            for t in (3, 4, 5)]
    pd.DataFrame(rows, columns=COLUMNS).to_csv(four / "inputs.csv", index=False)

    ro4, _ = load_results(four)["rollouts"]
    assert set(ro4["checkpoint"]) == {bddl}  # Table 1's rows never take the retrained model's
    ro4_np, _ = load_results(four / NONPRIV_FOLDER)["rollouts"]
    text = table_roles_four_suites(ro4, ro4_np, res)
    assert f"| libero_goal task 3 | {Rate(10, 10)} | {Rate(2, 10)} | +80.0" in text
    assert "paired on 10: 8 vs 0" in text
    assert f"| the tasks the switch changes, pooled | {Rate(10, 10)} | {Rate(2, 10)} |" in text
    assert f"| the other tasks (the same inputs: only the retrained model differs) | {Rate(11, 20)} | {Rate(7, 20)} | +20.0" in text
    assert f"| the other tasks of libero_goal | {Rate(11, 20)} | {Rate(7, 20)} |" in text
    assert f"| all episodes both ran | {Rate(21, 30)} | {Rate(9, 30)} |" in text  # init 10 left out
    assert "libero_goal task 4 |" not in text  # an unchanged task has no row of its own
    # what a retraining alone changes (tasks 4 and 5: +0 and +40 points) against the changed task's +80
    assert "on the 2 tasks whose inputs are the same (n = 10 episodes each" in text
    assert "runs from +0 to +40 points" in text and "(n = 10) differ by +80 to +80 points: beyond that spread" in text
    # a damaged inputs.csv is named, the pooled row still shown, and the file left as it is
    (four / "inputs.csv").write_text("setting,where\nroles_from=instruction\n")
    before = (four / "inputs.csv").read_bytes()
    text = table_roles_four_suites(ro4, ro4_np, res)
    assert "cannot be read (KeyError" in text and f"| all episodes both ran | {Rate(21, 30)}" in text
    assert "libero_goal task 3 |" not in text and (four / "inputs.csv").read_bytes() == before


def test_roles_four_suites_without_the_retrained_rows_says_what_to_run(tmp_path):
    from oawam_lite.tables import table_roles_four_suites

    empty = load_results(tmp_path)["rollouts"][0]
    text = table_roles_four_suites(empty, empty, tmp_path)
    assert "No kit numbers yet" in text and "bash scripts/roles4.sh" in text and "| all episodes" not in text
