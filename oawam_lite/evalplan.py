"""Evaluation plans: which closed-loop runs of which shipped checkpoints, how many episodes, into which file.

`oawam eval-plan full` runs the plan sized so that the paper's claims can be told apart on libero_object
(LIBERO protocol: fixed init states, seed 0, the suite's step limit):

- in distribution: V0 and holistic 500 episodes each (10 tasks x 50 init states); V1, V2, V3, no-world,
  no-compose, mean-pool 100 each (10 tasks x 10);
- camera axis, levels 1-5: 50 episodes per level (10 tasks x 5) for V0, V1, V2, V3 and holistic;
- the other six axes at level 3: 50 episodes each for V0, V2 and holistic;
- swap binding: 50 pairs per slot variant (V0-V3, mean-pool) and 50 instruction swaps for holistic;
- diagnostics: 20 episodes (10 tasks x 2) for V0 and no-compose.

`oawam eval-plan lite` is the main job's small plan (the former scripts/eval_lite.sh counts). Every cell
appends to `data/results/` (one file per variant and kind, the weights' sha256 in each row) and resumes:
a rerun skips the episodes those weights already have there, so a plan interrupted at any point goes on
where it stopped and counts every episode once. A variant whose shipped checkpoint (`plan.final`) is not
there is skipped with a message. `--dry-run` prints the cells, their episodes still to run and the time
they should take at the seconds per episode measured in the shipped rows (or the stated default).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

SUITE = "libero_object"
# measured on this kit's 2-core machine (docs/evaluation.md): a lite 280-step episode that fails costs ~9.2 s on
# one core (lazy rendering); successes stop early. Used only where no shipped row of the variant says better.
DEFAULT_S_PER_EPISODE = 9.2


@dataclass(frozen=True)
class Cell:
    kind: str  # "rollout" | "swap" | "diag"
    variant: str
    axis: str = "none"
    levels: tuple[int, ...] = (0,)
    tasks: tuple[int, ...] = tuple(range(10))
    episodes: int = 10  # per task (and level): init states 0..episodes-1
    horizon: int = 48  # swap / diagnostics rollouts

    @property
    def n(self) -> int:
        return len(self.tasks) * len(self.levels) * self.episodes

    def out(self, results: Path) -> Path:
        return results / {"rollout": f"eval_{self.variant}_{SUITE}.csv", "swap": "swap_binding.csv",
                          "diag": "diagnostics.csv"}[self.kind]


def _full() -> list[Cell]:
    cells = [Cell("rollout", v, episodes=50) for v in ("V0", "holistic")]
    cells += [Cell("rollout", v, episodes=10) for v in ("V1", "V2", "V3", "no-world", "no-compose", "mean-pool")]
    cells += [Cell("rollout", v, "camera", (1, 2, 3, 4, 5), episodes=5) for v in ("V0", "V1", "V2", "V3", "holistic")]
    for ax in ("robot", "layout", "light", "background", "language", "noise"):
        cells += [Cell("rollout", v, ax, (3,), episodes=5) for v in ("V0", "V2", "holistic")]
    cells += [Cell("swap", v, episodes=5) for v in ("V0", "V1", "V2", "V3", "mean-pool", "holistic")]
    cells += [Cell("diag", v, episodes=2) for v in ("V0", "no-compose")]
    return cells


def _lite() -> list[Cell]:
    t5, t3, t0 = tuple(range(5)), tuple(range(3)), (0,)
    cells = [Cell("rollout", "V0", tasks=t5, episodes=1), Cell("rollout", "V0", "camera", (1, 3, 5), t0, 1)]
    cells += [Cell("rollout", "V0", ax, (3,), t0, 1) for ax in ("robot", "layout", "light", "background", "language",
                                                                 "noise")]
    cells += [Cell("swap", "V0", tasks=(0, 1), episodes=1), Cell("diag", "V0", tasks=t0, episodes=1)]
    cells += [Cell("rollout", "V1", tasks=t5, episodes=1), Cell("rollout", "V1", "camera", (1, 3, 5), t0, 1),
              Cell("swap", "V1", tasks=(0, 1), episodes=1)]
    for v in ("V2", "V3", "holistic"):
        cells += [Cell("rollout", v, tasks=t3, episodes=1), Cell("rollout", v, "camera", (3,), t0, 1),
                  Cell("swap", v, tasks=(0, 1), episodes=1)]
    cells += [Cell("rollout", "no-world", tasks=t3, episodes=1), Cell("rollout", "no-compose", tasks=t3, episodes=1),
              Cell("rollout", "no-compose", "layout", (3,), t0, 1), Cell("diag", "no-compose", tasks=t0, episodes=1),
              Cell("swap", "mean-pool", tasks=(0, 1), episodes=1)]
    return cells


PLANS = {"full": _full, "lite": _lite}


def cells(name: str) -> list[Cell]:
    if name not in PLANS:
        raise ValueError(f"unknown evaluation plan '{name}'; valid: {sorted(PLANS)}")
    return PLANS[name]()


def _todo(cell: Cell, checkpoint: Path, results: Path) -> int:
    """Episodes of `cell` that its file does not hold yet for the checkpoint's weights."""
    from .checkpoint import read_meta
    from .results import DIAG_COLUMNS, SWAP_COLUMNS, _done_episodes, _done_keys, attn_columns

    meta = read_meta(checkpoint)
    sha = meta.get("weights_sha256", "")
    out = cell.out(results)
    if cell.kind == "rollout":
        done = _done_episodes(out, sha)
        want = {(SUITE, t, cell.axis, lv, 0, e) for t in cell.tasks for lv in cell.levels for e in range(cell.episodes)}
        return len(want - done)
    if cell.kind == "swap":
        done = _done_keys(out, sha, SWAP_COLUMNS, ("suite", "task", "seed", "episode"))
        want = {(SUITE, str(t), "0", str(e)) for t in cell.tasks for e in range(cell.episodes)}
        return len(want - done)
    from .checkpoint import config_from_meta

    cols = DIAG_COLUMNS + attn_columns(config_from_meta(meta, warn=False).n_roles)
    done = _done_keys(out, sha, cols, ("suite", "task", "axis", "level", "seed", "episode"))
    want = {(SUITE, str(t), "none", "0", "0", str(e)) for t in cell.tasks for e in range(cell.episodes)}
    return len(want - done)


def _s_per_episode(cell: Cell, results: Path) -> float:
    """Median wall seconds per episode of the variant's shipped rollout rows (swap: two rollouts of `horizon`
    steps; diagnostics: one of `horizon` steps plus its probes), else the stated default."""
    import pandas as pd

    from .config import SUITE_MAX_STEPS

    s = DEFAULT_S_PER_EPISODE
    f = results / f"eval_{cell.variant}_{SUITE}.csv"
    if f.exists():
        try:
            w = pd.read_csv(f, usecols=["wall_s"])["wall_s"]
            s = float(w.median()) if len(w) else s
        except (ValueError, pd.errors.ParserError):
            pass
    per_step = DEFAULT_S_PER_EPISODE / SUITE_MAX_STEPS[SUITE]
    return {"rollout": s, "swap": 2 * cell.horizon * per_step, "diag": 1.5 * cell.horizon * per_step}[cell.kind]


def run_plan(name: str = "full", results: Path | str | None = None, checkpoints: Path | str | None = None,
             workers: int = 2, preset: str = "lite", dry_run: bool = False, only: tuple[str, ...] | None = None,
             axes: tuple[str, ...] | None = None) -> list[dict]:
    """Run (or with dry_run, size) plan `name`; returns one dict per cell (variant, kind, axis, n, todo, est_min).

    `only` keeps the cells of these variants; `axes` keeps the rollout cells of these axes ("none" = in
    distribution) and the swap / diagnostics cells where it names "swap" / "diag", so that a plan can be run
    in the order its results are wanted (a rerun of the whole plan then skips what is done)."""
    plan_cells = cells(name)
    if axes is not None:
        valid = {c.axis for c in plan_cells} | {"swap", "diag"}
        bad = sorted(set(axes) - valid)
        if bad:
            raise ValueError(f"eval-plan: unknown axes {bad}; valid: {sorted(valid)}")
    from .evaluate import diagnostics, evaluate, swap_binding
    from .paths import results_dir, shipped_checkpoints_dir
    from .plan import final

    results = Path(results) if results else results_dir()
    root = Path(checkpoints) if checkpoints else shipped_checkpoints_dir()
    rows = []
    for c in plan_cells:
        if only and c.variant not in only:
            continue
        if axes is not None and (c.axis if c.kind == "rollout" else c.kind) not in axes:
            continue
        ck = final(preset, c.variant, root)
        row = dict(kind=c.kind, variant=c.variant, axis=c.axis, levels=",".join(map(str, c.levels)), n=c.n)
        if not (ck / "meta.json").is_file():
            print(f"[eval-plan] {c.variant}: no shipped checkpoint at {ck}; its {c.kind} cell is skipped")
            rows.append(dict(row, todo=None, est_min=None, checkpoint=str(ck)))
            continue
        todo = _todo(c, ck, results)
        est = todo * _s_per_episode(c, results) / 60 / max(1, workers)
        rows.append(dict(row, todo=todo, est_min=round(est, 1), checkpoint=str(ck)))
        if dry_run or todo == 0:
            continue
        print(f"[eval-plan] {c.kind} {c.variant} {c.axis} levels {row['levels']}: {todo} of {c.n} episodes to run "
              f"(~{est:.0f} min on {workers} worker(s))", flush=True)
        levels = list(c.levels) if c.axis != "none" else None
        if c.kind == "rollout":
            evaluate(ck, SUITE, axis=c.axis, levels=levels, episodes=c.episodes, seeds=[0], tasks=list(c.tasks),
                     workers=workers, out_csv=c.out(results))
        elif c.kind == "swap":
            swap_binding(ck, SUITE, episodes=c.episodes, tasks=list(c.tasks), horizon=c.horizon, workers=workers,
                         out_csv=c.out(results), traj_csv=results / "swap_trajectories.csv")
        else:
            diagnostics(ck, SUITE, episodes=c.episodes, tasks=list(c.tasks), horizon=c.horizon, workers=workers,
                        out_csv=c.out(results))
    left = [r for r in rows if r["todo"]]
    total = sum(r["est_min"] for r in left)
    print(f"[eval-plan] {name}: {len(rows)} cells, {sum(r['n'] for r in rows)} episodes; "
          f"{'to run' if dry_run else 'were to run'}: {sum(r['todo'] for r in left)} (~{total:.0f} min on {workers} "
          f"worker(s)); skipped (no checkpoint): {sum(r['todo'] is None for r in rows)}")
    return rows


def print_table(rows: list[dict]) -> None:
    import pandas as pd

    print(pd.DataFrame(rows).drop(columns=["checkpoint"]).to_string(index=False))
