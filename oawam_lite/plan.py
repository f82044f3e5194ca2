"""The training plan of the shipped variants: one home for the stage chain (`oawam train-all`, notebooks).

The paper trains one trunk for the A1 variants ("V2 retains identical ... trunk weights ... as V0", §4.3), so
the kit trains **one Stage 0** (V0's, with the OA key-mask anneal of App. G) and starts every slot variant's
Stage I from it; the OA switches (key mask, reset hook) then differ in Stages I and II. The A2-A4 variants
(no-world, no-compose, mean-pool) differ only in Stage II's loss or head, so they start Stage II from V0's
Stage I. The holistic baseline has no slot stream: its own Stage 0 (VQ loss on the same trunk, the only Stage
0 loss it has) and Stage II.

Stage II runs as `cfg.stage2_cycles` warm-restarted cycles (SGDR-style): cycle 1 is `<variant>_stage2`, cycle k
> 1 is `<variant>_stage2_x<k>`, which starts from cycle k-1's weights with a fresh optimiser and a fresh
warmup + cosine schedule of `steps[2]` updates. The lite preset measured that a second cycle of 2000 updates
lifts V0 from 8/100 to 30/100 on libero_object (docs/training.md). `final(cfg, variant)` names the last
cycle: the checkpoint a variant ships and the evaluation reads.

`plan(variants)` lists the stage runs in order, each with the checkpoint it starts from; `train_all` runs
them: a finished stage (meta.json `complete`) is skipped, an interrupted one resumes exactly from its last
saved update (`train(resume=True)`), and every stage prints its progress bar; between stages the time left
is estimated from the seconds per update measured so far in this plan. A finished checkpoint whose recorded
training fields differ from today's preset (`recipe_drift`, e.g. a variant trained before a recipe change) is
"stale": `train_all` refuses to start, naming each such folder and its differences, rather than skip it (and
chain today's cycles onto an old recipe) or train over it.
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

from .config import BEFORE_FIELD_EXISTED, TRAINING_FIELDS, VARIANTS, Config, get_config, variant
from .paths import checkpoints_dir


class PlanError(ValueError):
    """A training plan that cannot run as asked (e.g. a finished checkpoint of another recipe in its way)."""


SHIPPED = ("V0", "V1", "V2", "V3", "holistic", "no-world", "no-compose", "mean-pool")


@dataclass(frozen=True)
class StageRun:
    variant: str  # the variant this run's checkpoint belongs to
    stage: int
    init: str | None  # "<variant>_stage<k>" of the checkpoint it starts from, or None (from scratch)
    cycle: int = 1  # Stage II's warm-restart cycle (1 = the first; see the module docstring)

    @property
    def name(self) -> str:
        return run_name(self.variant, self.stage, self.cycle)


def run_name(variant_name: str, stage: int, cycle: int = 1) -> str:
    return f"{variant_name}_stage{stage}" + (f"_x{cycle}" if cycle > 1 else "")


def chain(name: str, cycles: int = 1) -> list[StageRun]:
    """The stage runs that produce variant `name`'s Stage-II checkpoint (shared runs included)."""
    if name not in VARIANTS:
        raise ValueError(f"unknown variant '{name}'; valid: {sorted(VARIANTS)}")
    if cycles < 1:
        raise ValueError(f"stage2_cycles must be >= 1, got {cycles}")
    if name == "holistic":
        runs = [StageRun("holistic", 0, None), StageRun("holistic", 2, "holistic_stage0")]
    elif name in ("V0", "V1", "V2", "V3"):
        runs = [StageRun("V0", 0, None), StageRun(name, 1, "V0_stage0"), StageRun(name, 2, f"{name}_stage1")]
    else:  # A2-A4: from V0's Stage I
        runs = [StageRun("V0", 0, None), StageRun("V0", 1, "V0_stage0"), StageRun(name, 2, "V0_stage1")]
    for k in range(2, cycles + 1):
        runs.append(StageRun(name, 2, run_name(name, 2, k - 1), cycle=k))
    return runs


def plan(variants=SHIPPED, cycles: int = 1) -> list[StageRun]:
    """Every stage run the variants need, each once, in an order where inits come first."""
    out: list[StageRun] = []
    for v in variants:
        for r in chain(v, cycles):
            if r not in out:
                out.append(r)
    return out


def final(cfg: Config | str, variant_name: str, root: Path | None = None) -> Path:
    """The folder of `variant_name`'s shipped Stage-II checkpoint: the last warm-restart cycle of the preset."""
    cfg = get_config(cfg) if isinstance(cfg, str) else cfg
    return folder(cfg, run_name(variant_name, 2, cfg.stage2_cycles), root)


def folder(cfg: Config, run: StageRun | str, root: Path | None = None) -> Path:
    name = run if isinstance(run, str) else run.name
    return (root or checkpoints_dir()) / f"{cfg.name}_{name}"


def _meta(path: Path) -> dict | None:
    p = path / "meta.json"
    return json.loads(p.read_text()) if p.is_file() else None


# training fields that may differ between a finished run and today's plan without making it another recipe:
# the number of cycles (a plan with more cycles reuses the first ones), the stage (rebuilt per run), the notes, and
# the action head's initial noise at inference (flow_noise: no training step reads it)
_SAME_RECIPE_ANYWAY = frozenset({"stage", "stage2_cycles", "extra", "flow_noise"})


def recipe_drift(meta: dict, cfg: Config) -> list[str]:
    """How a checkpoint's recorded config differs from the run `cfg` (preset + variant + stage) would make:
    'field: checkpoint X vs plan Y' for every recorded training field, and every switch of what the model is fed
    (`config.BEFORE_FIELD_EXISTED`, at its value from before it existed where the checkpoint did not record it),
    that differs (per-stage tuples compared at the run's stage). Other unrecorded fields are not compared."""
    rec = dict(meta.get("config") or {})
    if meta.get("config"):
        rec.update({k: v for k, v in BEFORE_FIELD_EXISTED.items() if k not in rec})
    out = []
    for f in sorted((TRAINING_FIELDS | set(BEFORE_FIELD_EXISTED)) - _SAME_RECIPE_ANYWAY):
        if f not in rec:
            continue
        have, want = rec[f], getattr(cfg, f)
        if f in ("steps", "lr", "stage_batch"):
            have, want = (list(have)[cfg.stage] if isinstance(have, (list, tuple)) and len(have) > cfg.stage
                          else have), want[cfg.stage]
        elif isinstance(want, tuple):
            want = list(want)
        if isinstance(want, float) and isinstance(have, (int, float)) and not isinstance(have, bool):
            same = abs(float(have) - want) <= 1e-12 * max(1.0, abs(want))
        else:
            same = have == want
        if not same:
            out.append(f"{f}: checkpoint {have!r} vs plan {want!r}")
    return out


def run_config(base: Config, run: StageRun) -> Config:
    """The config one run of the plan trains with: `base` at the run's stage, with the run's variant."""
    return variant(dataclasses.replace(base, stage=run.stage), run.variant)


def status(cfg: Config, runs: list[StageRun], root: Path | None = None) -> list[dict]:
    """Per run: done / partial (resumable, with its step) / todo / stale (a finished checkpoint trained with
    another recipe than today's preset: `drift` lists the training fields that differ)."""
    rows = []
    for r in runs:
        m = _meta(folder(cfg, r, root))
        state = "todo" if m is None else "done" if m.get("complete") else "partial"
        drift = recipe_drift(m, run_config(cfg, r)) if m else []
        if drift and state == "done":
            state = "stale"
        rows.append(dict(run=r.name, stage=r.stage, init=r.init, state=state,
                         step=(m or {}).get("step", 0), total=cfg.steps[r.stage], drift=drift))
    return rows


def train_all(preset: str = "lite", variants=SHIPPED, root: Path | None = None, dataset_fn=None, **overrides) -> list[Path]:
    """Run `plan(variants)` for `preset` (resumable; see the module docstring). Returns the Stage-II folders."""
    from .distributed import launched_rank
    from .train import train

    base = get_config(preset, **overrides)
    runs = plan(variants, base.stage2_cycles)
    rows = status(base, runs, root)
    # under torchrun every rank runs the plan (each update needs them all); rank 0 alone speaks. train() ends on a
    # barrier, so every rank reads the same finished folders before the next run
    say = print if launched_rank() == 0 else (lambda *a, **k: None)
    say("[train-all] plan: " + ", ".join(f"{r['run']} ({r['state']})" for r in rows))
    stale = [r for r in rows if r["state"] == "stale"]
    if stale:  # skipping it would chain today's recipe onto an old one; retraining over it would lose it
        lines = "\n".join(f"  {folder(base, q['run'], root)}: {'; '.join(q['drift'][:4])}" for q in stale)
        raise PlanError(f"{len(stale)} finished checkpoint(s) of this plan were trained with another recipe than "
                        f"preset '{preset}' today:\n{lines}\nMove them aside (e.g. into a folder 'old/' under "
                        f"{root or checkpoints_dir()}) to retrain them with today's recipe; nothing was trained or "
                        f"written.")
    sec_per_step: dict[int, float] = {}
    t0 = time.time()
    for i, r in enumerate(runs):
        cfg = run_config(base, r)
        out = folder(base, r, root)
        m = _meta(out)
        if m is not None and m.get("complete"):
            sec_per_step.setdefault(r.stage, float(m.get("s_per_step") or 0.0))
            continue
        est = sum(sec_per_step.get(q["stage"], 0.0) * (q["total"] - q["step"])
                  for q in status(base, runs[i:], root) if q["state"] != "done")
        when = f"; time left at the s/update measured so far: {est / 60:.0f} min" if est else ""
        say(f"[train-all] {i + 1}/{len(runs)} {r.name} from {r.init or 'scratch'}{when}", flush=True)
        resume = m is not None and (out / "train_state.pt").is_file()
        with warnings.catch_warnings():
            # the plan starts V1-V3 from V0's Stage 0 and no-world / no-compose / mean-pool from V0's Stage I on
            # purpose (`chain`): train()'s warning about an --init of another variant is for hand-made chains
            warnings.filterwarnings("ignore", message="--init checkpoint is variant", category=UserWarning)
            train(cfg, r.variant, out_dir=out, init=None if resume or r.init is None else folder(base, r.init, root),
                  resume=resume, save_every=max(1, base.steps[r.stage] // 20),
                  dataset=dataset_fn(cfg) if dataset_fn else None,
                  snapshots=tuple(k * base.steps[2] // 4 for k in (1, 2, 3))
                  if r.stage == 2 and r.variant == "V0" and r.cycle == 1 else ())
        m = _meta(out) or {}
        sec_per_step[r.stage] = float(m.get("s_per_step") or 0.0)
    say(f"[train-all] done in {(time.time() - t0) / 60:.1f} min")
    return [final(base, v, root) for v in variants]
