"""scripts/time_notebooks.py: the first cell's run-time line comes from measured rows, a failed mode says so,
and stamping twice replaces the line instead of adding a second one."""

import importlib.util
from pathlib import Path

import nbformat

_spec = importlib.util.spec_from_file_location("time_notebooks",
                                               Path(__file__).resolve().parents[1] / "scripts" / "time_notebooks.py")
tn = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tn)


def test_run_line_from_rows_and_stamp_replaces(tmp_path):
    rows = {("01_x.ipynb", "debug"): dict(notebook="01_x.ipynb", mode="debug", status="ok", seconds="68.4",
                                          date="2026-12-16", cores="2"),
            ("01_x.ipynb", "lite"): dict(notebook="01_x.ipynb", mode="lite", status="FAILED: Timeout", seconds="900",
                                         date="2026-12-16", cores="2")}
    line = tn.run_line(rows, "01_x.ipynb")
    assert "reduced debug mode 68 s" in line and "lite mode: FAILED: Timeout" in line and "900" not in line
    assert tn.run_line(rows, "02_y.ipynb") is None  # never measured: no line, not a guess
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("x = 1"), nbformat.v4.new_markdown_cell("# Title\n\ntext")])
    p = tmp_path / "01_x.ipynb"
    nbformat.write(nb, p)
    tn.stamp(p, line)
    tn.stamp(p, line.replace("68 s", "70 s"))
    src = nbformat.read(p, as_version=4).cells[1].source
    assert src.count(tn.MARK) == 1 and "70 s" in src and src.startswith("# Title\n\ntext")
    assert nbformat.read(p, as_version=4).cells[0].source == "x = 1"
