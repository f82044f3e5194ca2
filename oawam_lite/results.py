"""Result rows: the CSV schemas, the atomic CSV writer, and the readers of result folders.

Every kind of run (`evaluate.evaluate`, `evaluate.swap_binding`, `evaluate.diagnostics`) writes one row per
episode with the columns defined here (:data:`ROLLOUT_COLUMNS` + :data:`ROLLOUT_EXTRA`, :data:`SWAP_COLUMNS`,
:data:`DIAG_COLUMNS` + :func:`attn_columns`, :data:`TRAJ_COLUMNS`) through :func:`append_rows`; an interrupted
run resumes by skipping the episodes a file already holds for the same weights (:func:`_done_episodes`,
:func:`_done_keys`); the tables read the folder back with :func:`load_results`.

Only the standard library and pandas (in the readers) are imported, so the schema is cheap to read.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pandas as pd

# ---- CSV schemas ---------------------------------------------------------------------------------------------
ROLLOUT_COLUMNS = ("checkpoint", "variant", "suite", "task", "axis", "level", "seed", "episode", "success", "steps")
# extra per-episode facts: which init state, whether the target's mask was lost (perception failure), the
# mean attention mass of role query r_1 on the target slot, the preset, wall-clock seconds, and the sha256 of
# the checkpoint's weights (meta.json), which ties each row to the exact weights that produced it
ROLLOUT_EXTRA = ("preset", "init_state", "target_lost", "target_attn", "wall_s", "weights_sha256")
# the machine that ran the row (util.host_id: CPU and library versions), last, so that a rollout file written before
# it existed keeps its header and takes new rows without it (rollout_columns); its rows read back with no host
HOST_COLUMN = "host"
# rows of LIBERO-plus's own task files (oawam eval --source liberoplus): the rollout columns, then where the task came
# from ('liberoplus'), its task file (LIBERO-plus's task name), the variant's parameters read from it and why the
# policy did not act ('' normally); their `axis` is 'liberoplus_<axis>' and their `episode` LIBERO-plus's task id, so
# no kit axis cell mixes with them
LIBEROPLUS_EXTRA = ("source", "task_file", "lp_params", "error")
SWAP_COLUMNS = ("checkpoint", "variant", "preset", "suite", "task", "seed", "episode", "init_state", "target_slot",
                "swap_slot", "target_name", "swap_name", "intervention", "horizon", "cosine", "residual_norm",
                "disp_norm", "weights_sha256")
SLOT_TYPES = ("robot", "target", "reference", "distractor", "padding")
DIAG_COLUMNS = ("checkpoint", "variant", "preset", "suite", "task", "axis", "level", "seed", "episode", "queries",
                "target_attn", "perm_kl", "action_l2", "insertion_drift", "weights_sha256")
TRAJ_COLUMNS = ("checkpoint", "variant", "suite", "task", "seed", "episode", "condition", "t", "x", "y", "z")
# bench/bench_latency.py's rows (the columns that identify a latency CSV)
LATENCY_COLUMNS = ("stage", "ms", "preset", "repeats")


def attn_columns(n_roles: int) -> tuple[str, ...]:
    """Diagnostics columns of alpha's mass per role query r and slot type, e.g. `attn_r0_target`."""
    return tuple(f"attn_r{r}_{s}" for r in range(n_roles) for s in SLOT_TYPES)


# ---- the CSV writer ------------------------------------------------------------------------------------------
def append_rows(path: Path | str, rows: Sequence[dict], columns: Sequence[str]) -> Path:
    """Append `rows` to the CSV at `path`, atomically: the old content plus the new rows are written to a
    temporary file beside it, which is then renamed over it (`os.replace`), so a crash never loses earlier
    rows or leaves half a row. An existing file with another header raises ValueError naming the file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = list(columns)
    old = ""
    if path.exists() and path.stat().st_size > 0:
        old = path.read_text()
        header = next(csv.reader(io.StringIO(old)), [])
        if header != columns:
            raise ValueError(f"result file '{path}' has columns {header}, not the expected {columns}: "
                             f"write to another --out file or move the old one away")
        if not old.endswith("\n"):
            old += "\n"
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, extrasaction="raise", lineterminator="\n")
    if not old:
        w.writeheader()
    for r in rows:
        missing = [c for c in columns if c not in r]
        if missing:
            raise ValueError(f"row for '{path}' lacks the column(s) {missing}: {r}")
        w.writerow({c: r[c] for c in columns})
    from .util import atomic_write  # temp file in the same folder, fsync, rename

    text = old + buf.getvalue()
    return atomic_write(path, lambda tmp: tmp.write_text(text, newline=""))


def rollout_columns(path: Path | str | None, base: Sequence[str] = ROLLOUT_COLUMNS + ROLLOUT_EXTRA) -> tuple[str, ...]:
    """The columns of result rows written to `path`: `base` (ROLLOUT_COLUMNS + ROLLOUT_EXTRA; LIBERO-plus's rows add
    LIBEROPLUS_EXTRA; swap binding SWAP_COLUMNS, diagnostics DIAG_COLUMNS + attn_columns) + the host, or without the
    host where `path` is a file written before the host was recorded (its header is kept: append_rows refuses a
    header change, and the earlier rows stay as they are)."""
    old = tuple(base)
    if path is not None and Path(path).exists() and Path(path).stat().st_size > 0:
        with Path(path).open(newline="") as f:
            if next(csv.reader(f), []) == list(old):
                return old
    return old + (HOST_COLUMN,)


# ---- resuming: the episodes a result file already holds --------------------------------------------------------
def _done_episodes(out_csv: Path | str, sha: str) -> set[tuple]:
    """(suite, task, axis, level, seed, episode) cells that `out_csv` already holds for the weights `sha`, so that an
    interrupted evaluation resumes where it stopped instead of appending the same episodes twice."""
    key = ("suite", "task", "axis", "level", "seed", "episode")
    cells = _done_keys(out_csv, sha, ROLLOUT_COLUMNS + ROLLOUT_EXTRA, key)
    return {(s, int(t), a, int(lv), int(se), int(e)) for s, t, a, lv, se, e in cells}


def _key(ident: dict, episode: int, key: Sequence[str]) -> tuple:
    return tuple(str({**ident, "episode": episode}[k]) for k in key)


def _done_keys(out_csv: Path | str | None, sha: str, columns: Sequence[str], key: Sequence[str]) -> set[tuple]:
    """The `key` cells (as strings) that `out_csv` already holds for the weights `sha` (rollouts, swap, diagnostics);
    its header is `columns`, with or without the host column after them."""
    path = Path(out_csv) if out_csv else None
    if not sha or path is None or not path.exists() or path.stat().st_size == 0:
        return set()
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames not in (list(columns), list(columns) + [HOST_COLUMN]):
            return set()  # append_rows refuses a foreign header with a clear error
        return {tuple(r[k] for k in key) for r in reader if r["weights_sha256"] == sha}


# ---- reading a result folder -----------------------------------------------------------------------------------
# folders of a result tree whose rows are not the shipped checkpoints' table rows (scratch runs, learning-curve
# snapshots, studies of another inference setting such as `oawam eval --replan`, the family being retrained on
# today's demos in checkpoints/regen/ until it becomes the shipped one): the tables, the reproduction check and the
# report's copy of the shipped rows all leave them out
NOT_SHIPPED_FOLDERS = ("tmp", "learning_curve", "studies", "regen")
# rows of checkpoints trained with a non-privileged perception setting (config pose_source / slot_source /
# roles_from; docs/design.md): shipped, but read only by the attribution table (`tables.table_attribution`, from
# this subfolder of the result folder), so that no table of the privileged defaults mixes them into a variant
NONPRIV_FOLDER = "nonpriv"
# rows of the lite4 preset (one policy trained on all four LIBERO suites, as the paper trains, issue 14): shipped, but
# read only by Table 1 (`tables.table1`, from this subfolder), so that no table pools them with the libero_object
# policies of the lite preset under the same variant name
FOUR_SUITE_FOLDER = "four_suites"


def _read_kind(results: Path, columns: Sequence[str]) -> tuple[pd.DataFrame, list[str]]:
    """Every CSV under `results` whose header holds `columns`, concatenated; plus their file names. Folders
    named in NOT_SHIPPED_FOLDERS (`tmp`, `learning_curve`, `studies`, `regen`: rows that are not the shipped
    checkpoints' table rows), the NONPRIV_FOLDER (read on its own by the attribution table) and the
    FOUR_SUITE_FOLDER (read on its own by Table 1) are skipped.

    A row repeated by a rerun (same identity columns) is kept once (the last), so appending a rerun never
    double-counts episodes.
    """
    import pandas as pd

    frames, names = [], []
    if results.is_dir():
        for p in sorted(results.rglob("*.csv")):
            if {*NOT_SHIPPED_FOLDERS, NONPRIV_FOLDER, FOUR_SUITE_FOLDER} & set(p.relative_to(results).parts):
                continue  # scratch rows, and rows of non-shipped checkpoints (learning-curve snapshots)
            try:
                head = pd.read_csv(p, nrows=0)
            except (pd.errors.EmptyDataError, pd.errors.ParserError, UnicodeDecodeError):
                continue
            if all(c in head.columns for c in columns):
                df = pd.read_csv(p)
                df["source_file"] = str(p.relative_to(results))
                frames.append(df)
                names.append(str(p.relative_to(results)))
    if not frames:
        return pd.DataFrame(columns=list(columns) + ["source_file"]), names
    df = pd.concat(frames, ignore_index=True)
    key = [c for c in columns if c not in ("success", "steps", "cosine", "residual_norm", "disp_norm", "t", "x", "y",
                                           "z", "queries", "target_attn", "perm_kl", "action_l2", "insertion_drift",
                                           "target_slot", "swap_slot", "target_name", "swap_name", "horizon",
                                           "intervention", "init_state")]
    if "t" in columns:
        key = key + ["t"]
    df = df.drop_duplicates(subset=key, keep="last").reset_index(drop=True)
    return df, names


def load_results(results: Path | str) -> dict[str, tuple[pd.DataFrame, list[str]]]:
    """{'rollouts', 'swap', 'diag', 'traj', 'latency'} -> (rows, source files) from the result folder."""
    results = Path(results)
    out = {
        "rollouts": _read_kind(results, ROLLOUT_COLUMNS),
        "swap": _read_kind(results, SWAP_COLUMNS),
        "diag": _read_kind(results, DIAG_COLUMNS),
        "traj": _read_kind(results, TRAJ_COLUMNS),
        "latency": _read_kind(results, LATENCY_COLUMNS),
    }
    ro = out["rollouts"][0]
    if len(ro):
        ro["success"] = ro["success"].astype(str).str.lower().isin(["true", "1", "1.0"])
        ro["axis"] = ro["axis"].astype(str)
    return out


def variants(df: pd.DataFrame, order: Sequence[str] = ("V0", "V1", "V2", "V3", "holistic", "no-world", "no-compose",
                                                      "mean-pool")) -> list[str]:
    """The variants present in result rows `df`, in the tables' order (`order` first, then the others as met)."""
    have = list(dict.fromkeys(df["variant"].astype(str))) if len(df) else []
    return [v for v in order if v in have] + [v for v in have if v not in order]
