"""The main job's reproduction check: re-run a seeded sample of shipped episodes and compare them row by row.

A shipped rollout row (`data/results/eval_*.csv`) names its checkpoint, the weights' sha256 and the episode's
identity (suite, task, axis, level, seed, episode); an episode is deterministic given that identity
(`evaluate.episode_seed`, `evaluate.run_episode` clears the solver's warm start and the gripper's last
command), so re-running it from the shipped checkpoint must give the same success, step count and target
attention. `reproduce(results)` samples `n` rows spread over the variants and axes (round-robin over the
(variant, axis) cells, seeded), checks that each row's checkpoint is there with the row's preset and weights
hash (a row whose checkpoint differs is *refused*, with both values named, not re-run), re-runs the others
and writes one row per re-run episode: shipped and re-run values and whether they match exactly.
"""

from __future__ import annotations

import random
from pathlib import Path

import pandas as pd

from .results import NOT_SHIPPED_FOLDERS, ROLLOUT_COLUMNS, ROLLOUT_EXTRA, append_rows
from .util import host_id

REPRO_COLUMNS = ("source_file", "line", "checkpoint", "variant", "suite", "task", "axis", "level", "seed", "episode",
                 "status", "success", "steps", "target_attn", "rerun_success", "rerun_steps", "rerun_target_attn",
                 "wall_s", "why", "host", "rerun_host")


def shipped_rows(results: Path | str) -> pd.DataFrame:
    """Every rollout row under `results` (folders of `NOT_SHIPPED_FOLDERS` skipped, as the tables do), with
    the file and 1-based line it came from. A file with a missing column is skipped with its name printed."""
    results = Path(results)
    frames = []
    need = list(ROLLOUT_COLUMNS + ROLLOUT_EXTRA)
    for p in sorted(results.rglob("*.csv")):
        if set(NOT_SHIPPED_FOLDERS) & set(p.relative_to(results).parts):
            continue
        try:
            head = pd.read_csv(p, nrows=0)
        except (pd.errors.EmptyDataError, pd.errors.ParserError, UnicodeDecodeError):
            continue
        if "episode" not in head.columns or "success" not in head.columns:
            continue  # another kind of result file (swap binding, diagnostics, latency ...)
        missing = [c for c in need if c not in head.columns]
        if missing:
            print(f"[reproduce] {p}: rollout file without column(s) {missing}; left out of the sample")
            continue
        df = pd.read_csv(p)
        df["source_file"] = str(p.relative_to(results))
        df["line"] = range(2, len(df) + 2)  # the header is line 1
        frames.append(df)
    if not frames:
        return pd.DataFrame(columns=need + ["source_file", "line"])
    return pd.concat(frames, ignore_index=True)


def sample_rows(rows: pd.DataFrame, n: int, seed: int = 0) -> pd.DataFrame:
    """`n` rows spread over the (variant, axis) cells: shuffle each cell (seeded), then take one row of each
    cell in turn until `n` are taken (or the rows run out)."""
    rng = random.Random(seed)
    cells = []
    for _, g in sorted(rows.groupby(["variant", "axis"]), key=lambda kv: kv[0]):
        idx = list(g.index)
        rng.shuffle(idx)
        cells.append(idx)
    picked: list[int] = []
    while len(picked) < n and any(cells):
        for c in cells:
            if c and len(picked) < n:
                picked.append(c.pop())
    return rows.loc[picked].reset_index(drop=True)


def _refusal(row: pd.Series) -> str:
    """Why `row` cannot be re-run from the checkpoint it names ('' if it can)."""
    from .checkpoint import read_meta, resolve
    from .paths import REPO

    path = Path(str(row["checkpoint"]))
    path = path if path.is_absolute() else REPO / path
    try:
        meta = read_meta(resolve(path))
    except (FileNotFoundError, ValueError) as e:
        return f"checkpoint '{row['checkpoint']}' is not there ({type(e).__name__}: {e})"
    if str(meta.get("preset")) != str(row["preset"]):
        return f"checkpoint preset '{meta.get('preset')}' differs from the row's preset '{row['preset']}'"
    if str(meta.get("weights_sha256", "")) != str(row["weights_sha256"]):
        return (f"checkpoint weights sha256 {meta.get('weights_sha256')} differ from the row's "
                f"{row['weights_sha256']}")
    if str(row.get("source", "")) == "liberoplus":  # a row of LIBERO-plus's own task files needs its package
        from .sim import liberoplus

        try:
            liberoplus.data_root()
        except liberoplus.LiberoPlusMissing as e:
            return str(e)
    return ""


def _rerun(row: pd.Series, max_steps: int | None = None) -> dict:
    """Re-run one shipped episode in this process; its success, steps and target attention."""
    from .checkpoint import read_meta, resolve
    from .evaluate import _make_env, _policy_for, demo_init_states, episode_seed, run_episode
    from .language import LanguageError
    from .paths import REPO
    from .sim.env import fixed_init_states

    path = Path(str(row["checkpoint"]))
    folder = resolve(path if path.is_absolute() else REPO / path)
    policy = _policy_for(str(folder))
    suite, task, level, seed, ep = str(row["suite"]), int(row["task"]), int(row["level"]), int(row["seed"]), int(row["episode"])
    demo = row["axis"] == "demo_init"
    env_axis = "none" if demo else str(row["axis"])
    lp = str(row.get("source", "")) == "liberoplus"
    if lp:  # LIBERO-plus's task file (evaluate_liberoplus.py): its env and its init state 0
        from .sim import liberoplus

        env, lp_init = liberoplus.episode_env(str(row["task_file"]), suite, ep, policy.cfg, seed=seed, wrist=False)
    else:
        env = _make_env(suite, task, policy.cfg, env_axis, level, seed)
    try:
        if lp:
            init = lp_init
        elif demo:
            starts = demo_init_states(read_meta(folder)["preset"], suite, task)
            init = starts[ep % len(starts)]
        else:
            init = ep % len(fixed_init_states(suite, task))
        from .config import SUITE_MAX_STEPS

        # the seed formula uses the axis the rows were run under: 'none' for demo-init rows (evaluate.evaluate)
        s = episode_seed(seed, suite, task, env_axis, level, ep)
        try:
            r = run_episode(env, policy, suite, task, init, s, int(max_steps or SUITE_MAX_STEPS[suite]))
        except LanguageError:
            if not lp:
                raise
            # evaluate_liberoplus writes a paraphrase the lite parser refuses as a failed 0-step episode
            return dict(success=False, steps=0, target_attn=float("nan"))
    finally:
        env.close()
    return dict(success=bool(r["success"]), steps=int(r["steps"]), target_attn=float(f"{r['target_attn']:.4g}"))


def _same(a, b) -> bool:
    try:
        return abs(float(a) - float(b)) <= 1e-9 or (pd.isna(a) and pd.isna(b))
    except (TypeError, ValueError):
        return str(a) == str(b)


def reproduce(results: Path | str, n: int = 20, seed: int = 0, out_csv: Path | str | None = None,
              progress: bool = True, max_steps: int | None = None) -> pd.DataFrame:
    """Re-run `n` sampled shipped episodes (see the module docstring); print and return the comparison.
    `max_steps` only for rows that were run with a step limit other than the suite's (tests)."""
    import time

    from tqdm.auto import tqdm

    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    rows = shipped_rows(results)
    if rows.empty:
        raise FileNotFoundError(f"no rollout rows under '{results}' to reproduce (scripts/eval_lite.sh writes them)")
    # the sampled rows, grouped by checkpoint so that each policy is loaded once (the sample itself is unchanged)
    picked = sample_rows(rows, n, seed).sort_values(["checkpoint", "source_file", "line"], kind="stable")
    out = []
    if out_csv is not None:  # written row by row, so an interrupted check keeps the episodes it re-ran
        Path(out_csv).unlink(missing_ok=True)
    for _, row in tqdm(picked.iterrows(), total=len(picked), desc="reproduce shipped episodes", unit="ep",
                       disable=not progress):
        base = {c: row[c] for c in ("source_file", "line", "checkpoint", "variant", "suite", "task", "axis", "level",
                                    "seed", "episode", "success", "steps", "target_attn")}
        base.update(host=row_host(row), rerun_host=host_id())
        why = _refusal(row)
        t0 = time.time()
        if why:
            res = dict(base, status="refused", rerun_success="", rerun_steps="", rerun_target_attn="", wall_s=0.0,
                       why=why)
        else:
            try:
                r = _rerun(row, max_steps)
            except Exception as e:  # one episode that cannot be re-run is reported, the others still run
                res = dict(base, status="error", rerun_success="", rerun_steps="", rerun_target_attn="",
                           wall_s=round(time.time() - t0, 2), why=f"{type(e).__name__}: {str(e)[:300]}")
            else:
                diff = [k for k in ("success", "steps", "target_attn") if not _same(_as(row[k], k), r[k])]
                why = "" if not diff else "differs in " + ", ".join(diff) + (
                    "" if base["host"] == base["rerun_host"] else
                    f" (the row was run on {base['host'] or 'a host it does not record'}, re-run on {base['rerun_host']})")
                res = dict(base, status="match" if not diff else "mismatch", rerun_success=r["success"],
                           rerun_steps=r["steps"], rerun_target_attn=r["target_attn"],
                           wall_s=round(time.time() - t0, 2), why=why)
        out.append(res)
        if out_csv is not None:
            append_rows(out_csv, [res], REPRO_COLUMNS)
    df = pd.DataFrame(out, columns=list(REPRO_COLUMNS))
    k = int((df["status"] == "match").sum())
    k_success, n_rerun = same_success(df)
    k_here, n_here = same_host_matches(df)
    print(f"[reproduce] {k} of {len(df)} re-run shipped episodes match their rows exactly "
          f"(success, steps, target attention); {k_success} of the {n_rerun} re-run give the same success; "
          f"{k_here} of the {n_here} re-run rows run on this host match exactly; "
          f"{int((df['status'] == 'refused').sum())} refused, {int((df['status'] == 'error').sum())} could not be "
          "re-run")
    print(f"[reproduce] this host: {host_id()}")
    for _, r in df[df["status"] != "match"].iterrows():
        print(f"[reproduce]   {r['status']}: {r['source_file']} line {r['line']} ({r['variant']} task {r['task']} "
              f"{r['axis']}/{r['level']} seed {r['seed']} episode {r['episode']}): {r['why']}"
              + (f"; shipped success={r['success']} steps={r['steps']}, re-run success={r['rerun_success']} "
                 f"steps={r['rerun_steps']}" if r["status"] == "mismatch" else ""))
    return df


def same_success(df: pd.DataFrame) -> tuple[int, int]:
    """(re-run episodes whose success is the shipped row's, re-run episodes). Exact agreement of steps and target
    attention needs the host that ran the rows: on another one a closed-loop episode can end a step earlier or
    later (docs/evaluation.md, "The other two switches"), so the success count is given beside the exact one."""
    ran = df[df["status"].isin(("match", "mismatch"))]
    same = [_as(a, "success") == _as(b, "success") for a, b in zip(ran["success"], ran["rerun_success"], strict=True)]
    return int(sum(same)), len(ran)


def row_host(row: pd.Series) -> str:
    """The host a rollout row records (util.host_id), '' for a row written before rows recorded it."""
    h = row.get("host", "")
    return "" if pd.isna(h) else str(h)


def same_host_matches(df: pd.DataFrame) -> tuple[int, int]:
    """(exact matches, re-run episodes) among the re-run rows that were run on the host that re-ran them: the ones
    that must match exactly (a row of another or an unrecorded host may end a step off, `same_success`)."""
    ran = df[df["status"].isin(("match", "mismatch"))]
    here = ran[ran["host"].astype(str) == ran["rerun_host"].astype(str)]
    return int((here["status"] == "match").sum()), len(here)


def _as(v, key: str):
    if key == "success":
        return str(v).strip().lower() in ("true", "1")
    return v


def markdown(df: pd.DataFrame) -> str:
    """The comparison as a markdown section for the report."""
    k = int((df["status"] == "match").sum())
    k_success, n_rerun = same_success(df)
    k_here, n_here = same_host_matches(df)
    ran = df[df["status"].isin(("match", "mismatch"))]
    hosts = sorted({h or "not recorded (rows written before the host was)" for h in ran["host"].astype(str)})
    lines = ["# Reproduction check", "",
             f"{k} of {len(df)} shipped episodes, re-run just now from the shipped checkpoints, match their shipped rows "
             f"exactly (success, steps, target attention); {k_success} of the {n_rerun} re-run give the same success "
             "(on a host other than the one that ran the rows, an episode can end a step earlier or later); "
             f"{k_here} of the {n_here} re-run rows that were run on this host match exactly.", "",
             f"- this host: {host_id()}",
             *[f"- the re-run rows' host: {h}" for h in hosts], "",
             "The rows re-run (file and line of each):", "",
             "| file | line | variant | task | axis | level | episode | shipped success / steps | re-run | status |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for _, r in df.iterrows():
        rerun = f"{r['rerun_success']} / {r['rerun_steps']}" if r["status"] not in ("refused", "error") else r["why"]
        lines.append(f"| {r['source_file']} | {r['line']} | {r['variant']} | {r['task']} | {r['axis']} | {r['level']} "
                     f"| {r['episode']} | {r['success']} / {r['steps']} | {rerun} | {r['status']} |")
    return "\n".join(lines) + "\n"
