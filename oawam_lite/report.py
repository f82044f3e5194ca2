"""The main job: every table and plot of the kit into `reports/<preset>/`, with a README index.

`main_job('lite')` (what `make report` runs) works from the shipped checkpoints and
saved result files; `from_scratch=True` first rebuilds demonstrations, the image
tokenizer, the perception cache, every training stage and the evaluation runs.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from .paper import TABLES, markdown_table, paper_table
from .paths import REPO, reports_dir


def _write_paper_tables(out: Path) -> Path:
    lines = ["# The paper's tables (transcribed from oa-wam.tex; the paper's numbers, not the kit's)", ""]
    for name, title in TABLES.items():
        lines += [f"## {title}", "", markdown_table(paper_table(name)), ""]
    path = out / "paper_tables.md"
    path.write_text("\n".join(lines))
    return path


# Notebooks 00-04 teach the same lesson in the reduced debug mode (seconds, synthetic inputs); 05-08 read the
# shipped lite checkpoints and result rows, so the report executes them with the report's own preset.
LITE_NOTEBOOKS = ("05", "06", "07", "08")


def notebook_preset(name: str, preset: str, override: str | None = None) -> str:
    """The preset notebook `name` is executed with in the report of `preset` (`override`: every notebook)."""
    if override:
        return override
    return preset if name[:2] in LITE_NOTEBOOKS else "debug"


def notebook_paths() -> list[Path]:
    """The kit's ordered notebooks (notebooks/NN_*.ipynb)."""
    return sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb"))


def execute_notebooks(out: Path, preset: str, timeout: int = 1800, override: str | None = None,
                      only: tuple[str, ...] | None = None) -> list[tuple[str, str, float, str]]:
    """Run every notebook (OAWAM_PRESET from `notebook_preset`; `only`: those whose number is listed) and save
    the executed copy under `out`; returns (name, status, seconds, preset) per notebook."""
    import nbformat
    from nbconvert.preprocessors import ExecutePreprocessor

    out.mkdir(parents=True, exist_ok=True)
    done = []
    env_before = os.environ.get("OAWAM_PRESET")
    try:
        for nb_path in notebook_paths():
            if only and nb_path.name[:2] not in only:
                continue
            nb_preset = notebook_preset(nb_path.name, preset, override)
            os.environ["OAWAM_PRESET"] = nb_preset
            t0 = time.time()
            nb = nbformat.read(nb_path, as_version=4)
            status = "ok"
            try:
                ExecutePreprocessor(timeout=timeout, kernel_name="python3").preprocess(
                    nb, {"metadata": {"path": str(nb_path.parent)}})
            except Exception as e:  # keep going: the index says which notebook failed and why
                status = f"FAILED: {type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
            nbformat.write(nb, out / nb_path.name)
            done.append((nb_path.name, status, time.time() - t0, nb_preset))
            print(f"[report] {nb_path.name} ({nb_preset}): {status} ({time.time() - t0:.0f} s)", flush=True)
    finally:
        if env_before is None:
            os.environ.pop("OAWAM_PRESET", None)
        else:
            os.environ["OAWAM_PRESET"] = env_before
    return done


def _copy_rows(src: Path, dst: Path) -> None:
    """Replace `dst` with a copy of the result rows under `src`, the folders of `results.NOT_SHIPPED_FOLDERS` left out."""
    from .results import NOT_SHIPPED_FOLDERS

    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(*NOT_SHIPPED_FOLDERS))


def shipped_results(preset: str, results: Path) -> None:
    """Copy the shipped result rows (`data/results/`, folders of `results.NOT_SHIPPED_FOLDERS` left out) into `results`
    and measure the latency bench there: the rows every table of this report reads."""
    from .paths import results_dir

    _copy_rows(results_dir(), results)
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
               PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "egl"), LP_NUM_THREADS="1")
    subprocess.run([sys.executable, str(REPO / "bench" / "bench_latency.py"), "--preset", preset,
                    "--out", str(results / f"latency_{preset}.csv")], check=True, env=env)


PLAN_FOLDER = "regen"  # the evaluation plan's rows: `oawam eval-plan full --results data/results/regen` (docs/evaluation.md)


def _plan_folder() -> Path | None:
    """`data/results/regen/` where it holds rollout rows, else None."""
    from .paths import results_dir

    src = results_dir() / PLAN_FOLDER
    return src if any(src.glob("eval_*.csv")) else None


def plan_results(results: Path, latency: Path | None = None) -> Path | None:
    """Copy the evaluation plan's rows (`data/results/regen/`, the family every variant was retrained in) into
    `results`, with the latency rows this report just measured (`latency`: the same lite preset); None where the
    plan has no rows on this machine."""
    src = _plan_folder()
    if src is None:
        return None
    _copy_rows(src, results)
    if latency is not None and latency.exists():
        shutil.copy2(latency, results / latency.name)
    return results


def reproduction_check(out: Path, n: int) -> dict[str, tuple[int, int]]:
    """Re-run `n` sampled shipped episodes of the first set (`data/results/`) and `n` of the evaluation plan
    (`data/results/regen/`) from the shipped checkpoints (oawam_lite.reproduce); write `reproduction.md` / `.csv`
    into `out` (the plan's rows named by their path under data/results/); return {family: (matches, n re-run)}."""
    import pandas as pd

    from .paths import results_dir
    from .reproduce import markdown, reproduce

    frames, counts = [], {}
    for prefix, folder in (("", results_dir()), (f"{PLAN_FOLDER}/", _plan_folder())):
        if folder is None:
            continue
        part = out / f"reproduction_{prefix.strip('/') or 'first_set'}.csv"
        df = reproduce(folder, n=n, out_csv=part)
        df["source_file"] = prefix + df["source_file"].astype(str)
        part.unlink(missing_ok=True)
        frames.append(df)
        counts["the evaluation plan" if prefix else "the first set"] = (int((df["status"] == "match").sum()), len(df))
    df = pd.concat(frames, ignore_index=True)
    df.to_csv(out / "reproduction.csv", index=False)
    (out / "reproduction.md").write_text(markdown(df))
    return counts


RUN_TIMES = REPO / "notebooks" / "run_times.csv"  # measured wall time per notebook and mode (first cells cite it)
RUN_TIME_COLUMNS = ("notebook", "mode", "status", "seconds", "date", "cores")


def read_run_times(path: Path = RUN_TIMES) -> dict[tuple[str, str], dict]:
    """{(notebook, mode): row} of the measured notebook run times ({} if none were measured)."""
    import csv

    if not Path(path).exists():
        return {}
    with Path(path).open() as f:
        return {(r["notebook"], r["mode"]): r for r in csv.DictReader(f)}


def record_run_times(done: list[tuple[str, str, float, str]], path: Path = RUN_TIMES) -> None:
    """Merge `execute_notebooks`' (name, status, seconds, preset) into `path`: one row per notebook and mode, the
    latest measurement kept; a failed run is written with its status, not as a time."""
    import csv
    import datetime
    import re

    rows = read_run_times(path)
    today, cores = datetime.date.today().isoformat(), str(os.cpu_count())
    for name, status, seconds, mode in done:
        status = "ok" if status == "ok" else re.sub(r"\s+", " ", status)[:120]
        rows[(name, mode)] = dict(notebook=name, mode=mode, status=status, seconds=f"{seconds:.1f}", date=today,
                                  cores=cores)
    with Path(path).open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(RUN_TIME_COLUMNS))
        w.writeheader()
        for k in sorted(rows):
            w.writerow({c: rows[k].get(c, "") for c in RUN_TIME_COLUMNS})


def _from_scratch(preset: str) -> None:
    script = REPO / "scripts" / "rebuild_all.sh"
    print(f"[report] rebuilding everything with {script} (demos, tokenizer, cache, training, evaluation)")
    subprocess.run(["bash", str(script), preset], check=True)


def main_job(preset: str = "lite", from_scratch: bool = False, notebooks_preset: str | None = None) -> Path:
    """Write `reports/<preset>/` (tables, plots, executed notebooks, README index); return the folder."""
    t0 = time.time()
    out = reports_dir(preset)
    out.mkdir(parents=True, exist_ok=True)
    if from_scratch:
        _from_scratch(preset)
    results = out / "results"  # the rows the tables below read: the shipped ones (+ latency measured now)
    shipped_results(preset, results)
    n_repro = int(os.environ.get("OAWAM_REPORT_REPRODUCE", "20"))
    index = [f"# oawam_lite report ({preset} preset)", "",
             "Every kit number here comes from the shipped result rows (`data/results/`, copied into "
             "[`results/`](results/); each rollout row names its checkpoint and the weights' sha256) or, for "
             "latency, from the bench this report just ran. The paper's numbers are shown beside them and labelled "
             "as the paper's. Episode counts and 95% intervals are in each table; how the rows were made is in "
             "docs/evaluation.md and docs/training.md.", ""]
    if n_repro > 0:
        per = reproduction_check(out, n_repro)
        said = "; ".join(f"{k} of {n} of {family}" for family, (k, n) in per.items())
        index += [f"**Reproduction check:** shipped episodes re-run just now from the shipped checkpoints (a seeded "
                  f"sample across variants and axes of each family) that match their rows exactly: {said}. "
                  "[reproduction.md](reproduction.md) lists every re-run row; docs/evaluation.md says what is known of "
                  "the rows that do not match.", ""]
    else:
        index += ["_Reproduction check skipped (OAWAM_REPORT_REPRODUCE=0)._", ""]
    from .tables import write_tables

    sections = write_tables(results=results, out_dir=out)
    index += ["## The first set (data/results/)", "",
              "The shipped V0 and holistic of the first training (the LIBERO protocol, 500 episodes each) and their "
              "perturbed cells.", ""]
    for title, rel in sections:
        index.append(f"- [{title}]({rel})")
    plan = plan_results(out / "plan" / "results", latency=results / f"latency_{preset}.csv")
    index += ["", "## The evaluation plan (data/results/regen/)", ""]
    if plan is None:
        index += ["_No rows of the plan on this machine (`oawam eval-plan full --results data/results/regen "
                  "--checkpoints data/checkpoints/regen` writes them)._", ""]
    else:
        index += ["Every variant retrained in one family (data/checkpoints/regen/) and evaluated by `oawam eval-plan "
                  "full`: in distribution, the camera axis at levels 1-5, the six other axes at level 3, swap binding "
                  "and diagnostics, at the episode counts of docs/evaluation.md (\"The regen family's plan\"), which says "
                  "where these counts tell the variants apart and where they do not.", ""]
        index += [f"- [{title}](plan/{rel})" for title, rel in write_tables(results=plan, out_dir=out / "plan")]
    index.append(f"- [The paper's tables]({_write_paper_tables(out).name})")
    override = notebooks_preset or os.environ.get("OAWAM_REPORT_NB_PRESET") or None
    nbs = execute_notebooks(out / "notebooks", preset, override=override)
    record_run_times(nbs)  # notebooks/run_times.csv; `python scripts/time_notebooks.py --stamp-only` cites it
    index += ["", "## Executed notebooks", "", "00-04 run in the reduced debug mode CI uses (the same lesson on "
              f"synthetic inputs); 05-08 with `OAWAM_PRESET={preset}`, on the shipped checkpoints and result rows."
              + (f" (Overridden: every notebook with `OAWAM_PRESET={override}`.)" if override else ""),
              "", "| notebook | preset | status | seconds |", "|---|---|---|---|"]
    index += [f"| [{n}](notebooks/{n}) | {p} | {s} | {t:.0f} |" for n, s, t, p in nbs]
    index += ["", f"Report written in {time.time() - t0:.0f} s by `oawam report --preset {preset}`."]
    (out / "README.md").write_text("\n".join(index) + "\n")
    print(f"[report] wrote {out / 'README.md'} in {time.time() - t0:.0f} s")
    failed = [n for n, s, _, _ in nbs if s != "ok"]
    if failed:
        print(f"[report] notebooks that failed: {failed}", file=sys.stderr)
        raise SystemExit(1)
    return out
