"""Measure how long each notebook takes in each mode and write it into the notebook's first cell.

    python scripts/time_notebooks.py [--modes debug,lite] [--only 05,06] [--timeout 900]

Executes every notebook (notebooks/NN_*.ipynb) once per mode with OAWAM_PRESET=<mode> (the executed copies go to a
temporary folder; the notebooks themselves are not re-saved with outputs), writes the wall times to
notebooks/run_times.csv (one row per notebook and mode, with the date and the machine's core count; `make report`
adds the runs it makes there too) and puts one line into each notebook's first markdown cell:

    *Run time (measured <date>, N-core CPU, `python scripts/time_notebooks.py`): reduced debug mode X s; lite mode Y s.*

A mode that failed or ran past the timeout is written as such, not as a time. Run it on an otherwise idle
machine: the times are wall clock.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

MARK = "*Run time (measured"
MODE_NAME = {"debug": "reduced debug mode", "lite": "lite mode"}


def run_line(rows: dict[tuple[str, str], dict], notebook: str) -> str | None:
    """The first cell's run-time line for `notebook` from the measured rows (None if none measured)."""
    mine = [r for (n, _), r in sorted(rows.items()) if n == notebook]
    if not mine:
        return None
    parts = []
    for r in sorted(mine, key=lambda r: list(MODE_NAME).index(r["mode"]) if r["mode"] in MODE_NAME else 9):
        name = MODE_NAME.get(r["mode"], f"{r['mode']} mode")
        parts.append(f"{name} {float(r['seconds']):.0f} s" if r["status"] == "ok" else f"{name}: {r['status']}")
    dates = sorted({r["date"] for r in mine})
    cores = sorted({r["cores"] for r in mine})
    return (f"{MARK} {', '.join(dates)}, {'/'.join(cores)}-core CPU, `python scripts/time_notebooks.py`): "
            + "; ".join(parts) + ".*")


def stamp(nb_path: Path, line: str) -> None:
    """Replace (or append) the run-time line of the notebook's first markdown cell; nothing else changes."""
    import nbformat

    nb = nbformat.read(nb_path, as_version=4)
    cell = next((c for c in nb.cells if c.cell_type == "markdown"), None)
    if cell is None:
        raise ValueError(f"{nb_path.name}: no markdown cell to hold the run time")
    kept = [ln for ln in cell.source.splitlines() if not ln.startswith(MARK)]
    while kept and not kept[-1].strip():
        kept.pop()
    cell.source = "\n".join(kept + ["", line])
    nbformat.write(nb, nb_path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modes", default="debug,lite")
    ap.add_argument("--only", default="", help="comma-separated notebook numbers (default: all)")
    ap.add_argument("--timeout", type=int, default=900, help="seconds per cell")
    ap.add_argument("--stamp-only", action="store_true",
                    help="run nothing: write the first-cell lines from notebooks/run_times.csv as measured so far "
                         "(`make report` adds its own runs to it)")
    args = ap.parse_args(argv)
    from oawam_lite.report import execute_notebooks, notebook_paths, read_run_times, record_run_times

    only = tuple(x.strip() for x in args.only.split(",") if x.strip())
    if not args.stamp_only:
        for mode in [m.strip() for m in args.modes.split(",") if m.strip()]:
            with tempfile.TemporaryDirectory() as tmp:
                record_run_times(execute_notebooks(Path(tmp), mode, timeout=args.timeout, override=mode,
                                                   only=only or None))
    rows = read_run_times()
    for nb_path in notebook_paths():
        line = run_line(rows, nb_path.name)
        if line:
            stamp(nb_path, line)
            print(f"{nb_path.name}: {line}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
