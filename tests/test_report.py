"""The main job's choices that do not need a simulator: which preset each notebook is executed with."""

from oawam_lite.report import notebook_preset


def test_report_executes_05_to_08_with_its_preset_and_00_to_04_reduced():
    assert [notebook_preset(f"0{i}_x.ipynb", "lite") for i in range(9)] == ["debug"] * 5 + ["lite"] * 4
    assert notebook_preset("07_x.ipynb", "lite", override="debug") == "debug"  # OAWAM_REPORT_NB_PRESET


def test_plan_rows_are_copied_with_the_reports_latency_and_without_unshipped_folders(tmp_path, monkeypatch):
    from oawam_lite.report import plan_results

    monkeypatch.setenv("OAWAM_DATA", str(tmp_path / "data"))
    assert plan_results(tmp_path / "out") is None  # no plan on this machine: the report says so
    plan = tmp_path / "data" / "results" / "regen"
    (plan / "studies").mkdir(parents=True)
    (plan / "eval_V0_libero_object.csv").write_text("variant,episode,success\nV0,0,True\n")
    (plan / "studies" / "eval_V0_libero_object.csv").write_text("variant,episode,success\nV0,0,False\n")
    lat = tmp_path / "latency_lite.csv"
    lat.write_text("preset,ms\nlite,1.0\n")
    got = plan_results(tmp_path / "out", latency=lat)
    assert sorted(p.name for p in got.rglob("*.csv")) == ["eval_V0_libero_object.csv", "latency_lite.csv"]
    assert (got / "eval_V0_libero_object.csv").read_text() == (plan / "eval_V0_libero_object.csv").read_text()


def test_the_shipped_plan_renders_every_variant_in_table_a1(tmp_path, monkeypatch):
    """The plan's shipped rows (data/results/regen/, read only: the copy goes to tmp_path) hold in-distribution
    episodes of all four OA variants, so A1's LIBERO column is measured (a rate with its n) for each."""
    from oawam_lite.paths import REPO
    from oawam_lite.report import plan_results
    from oawam_lite.tables import write_tables

    monkeypatch.setenv("OAWAM_DATA", str(REPO / "data"))  # the test run's own data root holds no shipped rows
    plan = plan_results(tmp_path / "results")
    assert plan is not None, "no plan rows in data/results/regen/"
    write_tables(results=plan, out_dir=tmp_path)
    a1 = (tmp_path / "tables" / "a1_oa_factorial.md").read_text()
    rows = [line.split("|")[1:-1] for line in a1.splitlines() if line.startswith("| V")]
    head = next(line.split("|")[1:-1] for line in a1.splitlines() if line.startswith("| variant"))
    col = [c.strip() for c in head].index("libero")
    for v in ("V0", "V1", "V2", "V3"):
        cells = [r[col] for r in rows if r[0].strip() == v]
        assert cells and " n=" in cells[0], (v, a1)
