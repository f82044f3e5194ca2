"""The main job: every table and plot of the kit into `reports/<preset>/`, with a README index.

`main_job('lite')` (what `make report` runs) works from the shipped checkpoints and
saved result files; `from_scratch=True` first rebuilds demonstrations, the image
tokenizer, the perception cache, every training stage and the evaluation runs.
"""

from __future__ import annotations

import os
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


def execute_notebooks(out: Path, preset: str, timeout: int = 1800) -> list[tuple[str, str, float]]:
    """Run every notebook with OAWAM_PRESET=preset and save the executed copy (with outputs) under `out`."""
    import nbformat
    from nbconvert.preprocessors import ExecutePreprocessor

    out.mkdir(parents=True, exist_ok=True)
    done = []
    env_before = os.environ.get("OAWAM_PRESET")
    os.environ["OAWAM_PRESET"] = preset
    try:
        for nb_path in sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb")):
            t0 = time.time()
            nb = nbformat.read(nb_path, as_version=4)
            status = "ok"
            try:
                ExecutePreprocessor(timeout=timeout, kernel_name="python3").preprocess(
                    nb, {"metadata": {"path": str(nb_path.parent)}})
            except Exception as e:  # keep going: the index says which notebook failed and why
                status = f"FAILED: {type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
            nbformat.write(nb, out / nb_path.name)
            done.append((nb_path.name, status, time.time() - t0))
            print(f"[report] {nb_path.name}: {status} ({time.time() - t0:.0f} s)", flush=True)
    finally:
        if env_before is None:
            os.environ.pop("OAWAM_PRESET", None)
        else:
            os.environ["OAWAM_PRESET"] = env_before
    return done


def run_evaluation(preset: str, results: Path, workers: int = 2) -> None:
    """Closed-loop runs of the shipped checkpoints (scripts/eval_lite.sh) and the latency bench into `results`."""
    from .paths import shipped_checkpoints_dir

    results.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
               PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "egl"), LP_NUM_THREADS="1")
    t0 = time.time()
    subprocess.run(["bash", str(REPO / "scripts" / "eval_lite.sh"), str(shipped_checkpoints_dir()), str(results),
                    str(workers)], check=True, env=env)
    print(f"[report] evaluation runs: {time.time() - t0:.0f} s")
    subprocess.run([sys.executable, str(REPO / "bench" / "bench_latency.py"), "--preset", preset,
                    "--out", str(results / f"latency_{preset}.csv")], check=True, env=env)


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
    results = out / "results"  # the rows of *this* run; the tables below read only these
    if os.environ.get("OAWAM_REPORT_SKIP_EVAL") and any(results.glob("*.csv")):
        print(f"[report] OAWAM_REPORT_SKIP_EVAL set: re-rendering from the saved runs in {results}")
    else:
        if results.exists():
            for f in results.glob("*.csv"):
                f.unlink()
        run_evaluation(preset, results)
    index = [f"# oawam_lite report ({preset} preset)", "",
             "Every kit number here comes from the closed-loop runs this report just did from the shipped "
             "checkpoints (`data/checkpoints/`); their rows are in [`results/`](results/). The paper's numbers "
             "are shown beside them and labelled as the paper's. Episode counts and 95% intervals are in each "
             "table; the plan is `scripts/eval_lite.sh` (docs/evaluation.md).", "",
             "The shipped lite checkpoints are trained for a few hundred updates on 50 scripted demos of one suite, "
             "so they are not expected to solve tasks, and episode counts are small: read each table's 'pattern' "
             "lines, which say plainly where the lite numbers do not show the paper's pattern.", ""]
    sections = []
    try:
        from .tables import write_tables  # the kit's measured tables (evaluation issue)

        sections += write_tables(results=results, out_dir=out)
    except ImportError:
        index += ["_Measured tables: not available yet (the evaluation module has not landed)._", ""]
    for title, rel in sections:
        index.append(f"- [{title}]({rel})")
    index.append(f"- [The paper's tables]({_write_paper_tables(out).name})")
    nb_preset = notebooks_preset or os.environ.get("OAWAM_REPORT_NB_PRESET", preset)
    nbs = execute_notebooks(out / "notebooks", nb_preset)
    index += ["", "## Executed notebooks", "", f"Executed with `OAWAM_PRESET={nb_preset}` (`make report` runs them in "
              "the reduced mode CI uses, so the report stays under 30 minutes; the tables above are the lite runs).",
              "", "| notebook | status | seconds |", "|---|---|---|"]
    index += [f"| [{n}](notebooks/{n}) | {s} | {t:.0f} |" for n, s, t in nbs]
    index += ["", f"Report written in {time.time() - t0:.0f} s by `oawam report --preset {preset}`."]
    (out / "README.md").write_text("\n".join(index) + "\n")
    print(f"[report] wrote {out / 'README.md'} in {time.time() - t0:.0f} s")
    failed = [n for n, s, _ in nbs if s != "ok"]
    if failed:
        print(f"[report] notebooks that failed: {failed}", file=sys.stderr)
        raise SystemExit(1)
    return out
