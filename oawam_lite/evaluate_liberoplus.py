"""Closed-loop rollouts on LIBERO-plus's own task files (`oawam eval --source liberoplus`), beside the kit's axes.

`evaluate_liberoplus(checkpoint, axis, episodes, tasks)` picks, for each base task, `episodes` of LIBERO-plus's
variants of `axis` that build here (`sim.liberoplus.missing_assets` empty; seeded shuffle of LIBERO-plus's list, so
the same seed picks the same files), and runs each once under LIBERO-plus's protocol: the variant's init state 0,
10 settle no-ops, the suite's step limit, the env's own success check (`evaluate.run_episode`). One job per variant
(each needs its own env). Rows: `results.ROLLOUT_COLUMNS + ROLLOUT_EXTRA + LIBEROPLUS_EXTRA` (+ the host), with axis
`liberoplus_<axis>`, episode = LIBERO-plus's task id, level = LIBERO-plus's difficulty (0 when unknown),
source `liberoplus`, task_file = LIBERO-plus's task name, lp_params = the variant's parameters, error = why the policy
did not act ('' normally; a LanguageError where the lite instruction parser finds no scene object in a paraphrase:
a failed episode of 0 steps); an interrupted run resumes (the task ids a file holds for the same weights are skipped).
"""

from __future__ import annotations

import random
from collections.abc import Iterator, Sequence
from pathlib import Path

from .results import LIBEROPLUS_EXTRA, ROLLOUT_COLUMNS, ROLLOUT_EXTRA, _done_keys, append_rows, rollout_columns

COLUMNS = ROLLOUT_COLUMNS + ROLLOUT_EXTRA + LIBEROPLUS_EXTRA


def _lp_job(job: dict) -> Iterator[dict]:
    """`evaluate._run_job` on one variant; a policy that refuses the variant's instruction (the lite instruction
    parser finds no object of the scene in it: `language.LanguageError`) gets a failed row (steps 0) that says so
    in `error`, as LIBERO-plus counts an episode its model does not act in."""
    import time

    from .evaluate import _run_job
    from .language import LanguageError
    from .util import host_id

    t0 = time.time()
    try:
        for r in _run_job(job):
            yield dict(r, error="")
    except LanguageError as e:
        (seed, ep), = job["episodes"]
        yield dict(checkpoint=job["checkpoint_name"], variant=job["variant"], suite=job["suite"], task=job["task"],
                   axis=job["row_axis"], level=job["level"], seed=seed, episode=ep, success=False, steps=0,
                   preset=job["preset"], init_state=0, target_lost=False, target_attn=float("nan"),
                   wall_s=round(time.time() - t0, 2), weights_sha256=job["weights_sha256"], host=host_id(),
                   **job["row_extra"], error=f"LanguageError: {str(e).split(' (objects')[0]}")


def pick(axis: str, episodes: int, tasks: Sequence[int], seed: int = 0, suite: str = "libero_object",
         levels: Sequence[int] | None = None) -> dict[int, list]:
    """{task: the first `episodes` of its runnable LIBERO-plus variants of `axis`, in a seeded shuffle}."""
    from .sim import liberoplus

    if axis not in liberoplus.AXES:
        from .util import did_you_mean

        raise ValueError(f"unknown LIBERO-plus axis '{axis}'.{did_you_mean(axis, liberoplus.AXES)} "
                         f"Valid: {list(liberoplus.AXES)}")
    out, why = {}, {}
    for t in tasks:
        vs = liberoplus.variants(suite, axis, tasks=[t], levels=levels)
        ok = [v for v in vs if not liberoplus.missing_assets(v)]
        if not ok:  # a task none of whose variants builds here is left out, with a line saying so
            why[t] = (len(vs), sorted({m for v in vs[:50] for m in liberoplus.missing_assets(v)})[:2])
            print(f"[eval liberoplus] task {t}: none of its {len(vs)} {axis} variants builds here (missing e.g. "
                  f"{why[t][1]}): left out")
            continue
        random.Random(f"{seed}|{suite}|{t}|{axis}").shuffle(ok)
        out[t] = ok[:episodes]
    if not out:
        raise liberoplus.LiberoPlusMissing(
            f"none of LIBERO-plus's {axis} variants of tasks {list(tasks)} builds here (missing e.g. "
            f"{next(iter(why.values()))[1] if why else []}); axes that run offline: " + ", ".join(liberoplus.OFFLINE_AXES))
    return out


def evaluate_liberoplus(checkpoint: Path | str, axis: str, episodes: int = 2, tasks: Sequence[int] | None = None,
                        seed: int = 0, suite: str = "libero_object", levels: Sequence[int] | None = None,
                        workers: int = 1, out_csv: Path | str = Path("data/results/liberoplus/eval.csv"),
                        max_steps: int | None = None):
    """Rollouts of `checkpoint` on LIBERO-plus's own `axis` task files (see the module docstring); returns the new
    rows as a DataFrame (also appended to `out_csv` as each variant finishes)."""
    import pandas as pd

    from .checkpoint import read_meta, resolve
    from .config import SUITE_MAX_STEPS
    from .evaluate import _BAR, _check_run, _checkpoint_name, _run_jobs
    from .sim import liberoplus

    folder = resolve(checkpoint)
    meta = read_meta(folder)
    tasks = _check_run(meta, suite, episodes, tasks)
    chosen = pick(axis, episodes, tasks, seed, suite, levels)
    sha = meta.get("weights_sha256", "")
    row_axis = liberoplus.row_axis(axis)
    columns = rollout_columns(out_csv, COLUMNS)  # with the host, unless out_csv was written before rows recorded it
    done = _done_keys(out_csv, sha, columns, ("suite", "axis", "seed", "episode"))
    jobs = []
    for t, vs in chosen.items():
        for v in vs:
            if (suite, row_axis, str(seed), str(v.lp_id)) in done:
                continue
            jobs.append(dict(fn=_lp_job, checkpoint=str(folder), checkpoint_name=_checkpoint_name(folder),
                             variant=meta["variant"], preset=meta["preset"],
                             suite=suite, task=t, axis=row_axis, level=v.level, seed=seed, episodes=[(seed, v.lp_id)],
                             n_init=1, starts=[liberoplus.init_states(v)[0]],
                             max_steps=int(max_steps or SUITE_MAX_STEPS[suite]), video=None, weights_sha256=sha,
                             row_axis=row_axis, liberoplus=v.name,
                             row_extra=dict(source=liberoplus.SOURCE, task_file=v.name, lp_params=v.params_str())))
    n_all = sum(len(vs) for vs in chosen.values())
    if len(jobs) < n_all:
        print(f"[eval liberoplus] {n_all - len(jobs)} of {n_all} variants of these weights are already in {out_csv}: "
              f"running the other {len(jobs)}")
    got: list[dict] = []
    _BAR.update(k=0, n=0)

    def on_rows(rows):
        append_rows(out_csv, rows, columns)
        got.extend(rows)
        _BAR["k"] += sum(bool(r["success"]) for r in rows)
        _BAR["n"] += len(rows)

    _run_jobs(jobs, workers, len(jobs), f"eval {meta['variant']} liberoplus {axis}", on_rows)
    return pd.DataFrame(got, columns=list(rollout_columns(None, COLUMNS)))
