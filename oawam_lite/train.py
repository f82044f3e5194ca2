"""One training loop for the three stages (paper §3.5 and App. G); the stage is `cfg.stage`.

=========  =================================================  ==================================
stage      trainable (model submodule names)                  loss (`losses.loss_weights`)
=========  =================================================  ==================================
0          trunk + lm_head + slots + world_head               VQ next-token CE + L_world; the OA
                                                              mask width is annealed from the full
                                                              width to addr_dim over the first
                                                              `cfg.oa_anneal_frac` of the stage
I  (1)     slots + world_head (trunk and lm_head frozen)      L_world
II (2)     LoRA (peft; q,k,v,o,gate,up,down of the trunk)     full Eq. 6: L_act + 0.5 L_world +
           + slots + world_head + action_head + role_attn     0.04 L_vq + ramped L_compose + L_role
=========  =================================================  ==================================

All stages: AdamW (cfg.betas, cfg.weight_decay on matrices only), cosine schedule with linear
warmup (cfg.warmup_frac) decaying to cfg.min_lr_frac of the peak cfg.lr[stage], gradient clipping
cfg.grad_clip. Stage II keeps an EMA of the trainable weights (cfg.ema_decay); the checkpoint's policy
weights are the EMA weights with LoRA merged into the base matrices, so a Stage-II checkpoint loads
into a plain `OAWAM(cfg)` with no `peft`. Departure from the paper: with a few hundred lite steps a
fixed 0.999 EMA would still be ~the initial weights, so the decay is warmed up as
``min(cfg.ema_decay, (1 + step) / (10 + step))`` (the usual EMA warmup); at paper scale it reaches
0.999 after ~9k of 100k steps.

Data: the loop owns a seeded sampler of `SampleDataset` indices (each index is one (episode, pivot)
training sample); its RNG state is part of the resume state, as are the torch / numpy / python RNGs,
the optimizer, the EMA and the log, so resuming is exact (bitwise on CPU: see tests/test_train.py).

Distributed: the same function under `torchrun --nproc_per_node N -m oawam_lite.train ...` uses DDP
(gloo on CPU, NCCL on GPU). `cfg.batch_size` is the global batch, as the paper's App. G states it (all ranks
together, one update): each of N ranks takes a disjoint slice of batch_size / N of the samples the one seeded
sampler draws, so N ranks train on the same batches as one process does (and `compose_samples` is split the same
way). For the `paper` preset (or `strategy="fsdp"`) the trunk's
decoder layers and the model are sharded with FSDP2 (`torch.distributed.fsdp.fully_shard`) and
bf16 compute on GPU; only rank 0 writes files, with a full (gathered) state dict.

What lives here: the loop `train` (its phases are the private helpers below it, in the order it runs
them) and its parts: the schedules (`lr_at`, `ema_decay_at`), the stage's trainable groups
(`STAGE_GROUPS`, `set_trainable`), LoRA (`add_lora`; `policy_state_dict`, the one LoRA merge), the
optimizer (`make_optimizer`), `EMA`, the seeded `IndexSampler`, the RNG state, and the torchrun entry
point `main`. Elsewhere: the distributed helpers (torchrun environment, process group, DDP / FSDP2
wrapping, full state dicts, all-reduce of logged values) in `oawam_lite.distributed`; the run log
(`RunLog`, `read_log`: train_log.csv) beside the checkpoint code in `oawam_lite.checkpoint`; the stage
chain 0 -> I -> II of every shipped variant in `oawam_lite.plan`. `Dist`, `setup_distributed`, `RunLog`,
`read_log` and `ckpt_log_rows` still import from here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import random
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import torch
import torch.nn as nn

from . import checkpoint as ckpt
from .checkpoint import RunLog, ckpt_log_rows, read_log  # noqa: F401  (re-exported: the run log lived here)
from .config import Config, get_config, variant
from .distributed import (  # Dist, setup_distributed: also imported from here (they lived here)
    Dist,
    allreduce_mean,
    barrier,
    full_state,
    full_tensor,
    gather_objects,
    load_optim_state,
    optim_state,
    setup_distributed,
    teardown,
    unwrap,
    wrap,
)
from .paths import checkpoints_dir

# Which submodules of OAWAM each stage trains (LoRA adapters are added in stage II).
STAGE_GROUPS: dict[int, tuple[str, ...]] = {
    0: ("trunk", "lm_head", "slots", "world_head"),
    1: ("slots", "world_head"),
    2: ("slots", "world_head", "action_head", "role_attn", "act_query"),
}
STAGE_NAMES = {0: "Stage 0 (trunk pretraining)", 1: "Stage I (slot-adapter alignment)",
               2: "Stage II (policy finetuning)"}
# The seven trunk projections LoRA adapts (names as in transformers' Chameleon).
from .params import LORA_TARGETS  # noqa: E402  (one list of the seven projections, shared with the accounting)


class TrainError(ValueError):
    """Bad input to the training loop (steps, dataset, resume request)."""


# ---------------------------------------------------------------------------------------------------
# schedules (pure functions)
# ---------------------------------------------------------------------------------------------------
def lr_at(step: int, total: int, peak: float, warmup_frac: float, min_lr_frac: float) -> float:
    """Learning rate for update `step` (0-based) of `total`: linear warmup, then cosine to min.

    Warmup lasts ``w = max(1, round(warmup_frac * total))`` updates and reaches `peak` at update
    w - 1; the cosine then decays to ``min_lr_frac * peak`` at the last update. E.g. total=10,
    warmup_frac=0.2, peak=1, min_lr_frac=0.1 gives
    [0.5, 1.0, 0.966, 0.868, 0.722, 0.55, 0.378, 0.232, 0.134, 0.1].
    """
    w = max(1, round(warmup_frac * total))
    if step < w:
        return peak * (step + 1) / w
    progress = (step - w + 1) / max(1, total - w)
    lo = min_lr_frac * peak
    return lo + (peak - lo) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def ema_decay_at(step: int, decay: float) -> float:
    """EMA decay used after update `step`: min(decay, (1+step)/(10+step)) (warmup; see module doc)."""
    return min(decay, (1.0 + step) / (10.0 + step))


# ---------------------------------------------------------------------------------------------------
# trainable groups, LoRA, EMA
# ---------------------------------------------------------------------------------------------------
def add_lora(model: nn.Module, cfg: Config) -> nn.Module:
    """Inject peft LoRA adapters (r, alpha, dropout from cfg) into the trunk's seven projections."""
    from .params import add_lora as inject

    inject(model, cfg)
    if not any("lora_" in n for n, _ in model.named_parameters()):
        raise RuntimeError(f"LoRA found none of {LORA_TARGETS} in model.trunk")
    return model


def set_trainable(model: nn.Module, stage: int, full_trunk: bool = False) -> list[str]:
    """Freeze everything, then unfreeze the stage's groups (+ LoRA in stage II, or the whole trunk with
    `full_trunk`: the paper's full-finetuning alternative, App. G). Returns trainable names."""
    for p in model.parameters():
        p.requires_grad_(False)
    for name in STAGE_GROUPS[stage]:
        mod = getattr(model, name, None)
        if mod is None:  # e.g. the holistic baseline has no slot stream, role_attention=False no role_attn
            continue
        for p in ([mod] if isinstance(mod, nn.Parameter) else mod.parameters()):
            p.requires_grad_(True)
    if stage == 2:
        for n, p in model.named_parameters():
            if "lora_" in n or (full_trunk and n.startswith("trunk.")):
                p.requires_grad_(True)
    return [n for n, p in model.named_parameters() if p.requires_grad]


def make_optimizer(named: list[tuple[str, nn.Parameter]], cfg: Config) -> torch.optim.AdamW:
    """AdamW over the trainable parameters; weight decay on matrices only (not on norms and biases)."""
    decay = [p for n, p in named if p.ndim >= 2]
    no_decay = [p for n, p in named if p.ndim < 2]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=cfg.lr[cfg.stage], betas=tuple(cfg.betas))


class EMA:
    """Exponential moving average of the trainable parameters (Stage II, decay cfg.ema_decay)."""

    def __init__(self, named: Iterable[tuple[str, nn.Parameter]], decay: float):
        self.decay = decay
        self.shadow = {n: p.detach().clone() for n, p in named}

    @torch.no_grad()
    def update(self, named: Iterable[tuple[str, nn.Parameter]], step: int) -> float:
        d = ema_decay_at(step, self.decay)
        for n, p in named:
            self.shadow[n].lerp_(p.detach(), 1.0 - d)  # shadow = d * shadow + (1 - d) * p
        return d

    @contextlib.contextmanager
    def swapped_in(self, model: nn.Module):
        """Temporarily put the EMA weights into `model` (restores the live weights exactly afterwards)."""
        params = dict(model.named_parameters())
        live = {n: params[n].detach().clone() for n in self.shadow}
        with torch.no_grad():
            for n, v in self.shadow.items():
                params[n].copy_(v)
        try:
            yield model
        finally:
            with torch.no_grad():
                for n, v in live.items():
                    params[n].copy_(v)

    def state_dict(self) -> dict:
        """Full tensors on CPU (under FSDP each shard is gathered: every rank must call this)."""
        return {"decay": self.decay, "shadow": {n: full_tensor(v).cpu() for n, v in self.shadow.items()}}

    def load_state_dict(self, sd: dict) -> None:
        missing = set(self.shadow) ^ set(sd["shadow"])
        if missing:
            raise ckpt.CheckpointError(f"EMA state does not fit the model: keys differ, e.g. {sorted(missing)[:3]}")
        for n, v in sd["shadow"].items():
            sh = self.shadow[n]
            if hasattr(sh, "device_mesh"):  # FSDP: keep only this rank's shard of the full tensor
                from torch.distributed.tensor import distribute_tensor

                v = distribute_tensor(v.to(sh.dtype), sh.device_mesh, sh.placements)
            sh.copy_(v)


@torch.no_grad()
def policy_state_dict(model: nn.Module, state: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """The model's weights with LoRA merged in: W + scaling * B @ A under the plain OAWAM key names.

    The one LoRA merge of the kit. `state`: a full state dict of `model` to merge (under FSDP the gathered
    one, `distributed.full_state`); default a copy of `model.state_dict()`. Each peft `LoraLayer` of `model`
    names its adapter (the active one) and its scaling, so no adapter name is assumed here; a model without
    LoRA passes through unchanged. Computed without touching the live weights (peft's merge/unmerge would
    round them), so exact resume is unaffected.
    """
    from peft.tuners.lora import LoraLayer

    if state is None:
        state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    sd = {k: v for k, v in state.items() if "lora_" not in k}
    for name, mod in model.named_modules():
        if isinstance(mod, LoraLayer):
            adapter = mod.active_adapters[0]
            a = state[f"{name}.lora_A.{adapter}.weight"].float()
            b = state[f"{name}.lora_B.{adapter}.weight"].float()
            delta = (b @ a).T if getattr(mod, "fan_in_fan_out", False) else b @ a
            base = sd.pop(f"{name}.base_layer.weight")
            sd[f"{name}.weight"] = base + (delta * mod.scaling[adapter]).to(base.dtype)
            if f"{name}.base_layer.bias" in sd:
                sd[f"{name}.bias"] = sd.pop(f"{name}.base_layer.bias")
    return sd


# ---------------------------------------------------------------------------------------------------
# data: the loop's own seeded sampler
# ---------------------------------------------------------------------------------------------------
class IndexSampler:
    """Seeded epochs of shuffled dataset indices; `next(k)` gives the next k (crossing epochs)."""

    def __init__(self, n: int, seed: int):
        if n <= 0:
            raise TrainError("the training dataset is empty (0 samples)")
        self.n = n
        self.gen = torch.Generator().manual_seed(seed)
        self.perm = torch.randperm(n, generator=self.gen)
        self.pos = 0
        self.epoch = 0

    def next(self, k: int) -> list[int]:
        out: list[int] = []
        while len(out) < k:
            if self.pos >= self.n:
                self.perm, self.pos, self.epoch = torch.randperm(self.n, generator=self.gen), 0, self.epoch + 1
            take = self.perm[self.pos:self.pos + (k - len(out))]
            out.extend(int(i) for i in take)
            self.pos += len(take)
        return out

    def state_dict(self) -> dict:
        return {"n": self.n, "gen": self.gen.get_state(), "perm": self.perm.clone(), "pos": self.pos,
                "epoch": self.epoch}

    def load_state_dict(self, sd: dict) -> None:
        if sd["n"] != self.n:
            raise ckpt.CheckpointError(f"the resume state's sampler saw {sd['n']} training samples but the "
                                       f"dataset now has {self.n}: the data changed since the checkpoint")
        self.gen.set_state(sd["gen"])
        self.perm, self.pos, self.epoch = sd["perm"].clone(), int(sd["pos"]), int(sd["epoch"])


def rank_batch(sampler: IndexSampler, global_batch: int, d: Dist) -> list[int]:
    """This rank's indices of the next global batch: the sampler draws `global_batch` indices (the same draw on
    every rank, since each holds the same seeded sampler) and rank r takes every world-th from position r, so the
    ranks' slices are disjoint and together are the batch one process would train on."""
    return sampler.next(global_batch)[d.rank::d.world]


def dataset_stats(dataset: Any) -> dict | None:
    """The dataset's data statistics (action normalization) as JSON values, or None if it has none."""
    for attr in ("stats", "action_stats", "norm_stats"):
        s = getattr(dataset, attr, None)
        if s is None:
            continue
        if callable(getattr(s, "to_dict", None)):
            s = s.to_dict()
        return ckpt.jsonable(s)
    return None


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def _load_dataset(cfg: Config):
    from .dataset import SampleDataset

    return SampleDataset(cfg, "train")


def _collate_fn(cfg: Config) -> Callable[[list[dict]], dict]:
    """`dataset.collate` with the run's config: the sequence layout follows the variant (the holistic
    baseline has no slot block) whichever config the dataset was opened with."""
    from .dataset import collate

    return lambda samples: collate(samples, cfg)


# ---------------------------------------------------------------------------------------------------
# RNG state (exact resume)
# ---------------------------------------------------------------------------------------------------
def _rng_state() -> dict:
    st = np.random.get_state()
    return {"torch": torch.get_rng_state(), "numpy": [st[0], st[1].tolist(), int(st[2]), int(st[3]), float(st[4])],
            "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}


def _set_rng_state(s: dict) -> None:
    torch.set_rng_state(s["torch"])
    n = s["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    py = s["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if s.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


def _seed_rank(cfg: Config, rank: int) -> None:
    """Seed torch / numpy / python for a fresh run, differently on each rank."""
    seed = cfg.seed + cfg.stage + 7919 * rank
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


# ---------------------------------------------------------------------------------------------------
# the loop
# ---------------------------------------------------------------------------------------------------
def default_out_dir(cfg: Config, variant_name: str) -> Path:
    return checkpoints_dir() / f"{cfg.name}_{variant_name}_stage{cfg.stage}"


def train(cfg: Config, variant_name: str = "V0", steps: int | None = None, out_dir: Path | None = None,
          init: Path | None = None, resume: bool = False, *, dataset: Any = None,
          collate: Callable | None = None, stop_after: int | None = None, save_every: int | None = None,
          half: bool = True, progress: bool = True, strategy: str | None = None,
          model_fn: Callable[[Config], nn.Module] | None = None, snapshots: tuple[int, ...] = ()) -> Path:
    """Train stage `cfg.stage` of variant `variant_name`; returns the checkpoint folder.

    steps: updates in this stage (default cfg.steps[stage]); the schedules span all of them.
    init: checkpoint of the previous stage (0 -> I -> II) whose weights start this one.
    resume: continue the unfinished (or interrupted) run saved in `out_dir` exactly.
    dataset / collate: default `SampleDataset(cfg, 'train')` / `dataset.collate`.
    stop_after: stop after this many updates (of `steps`) with a resumable checkpoint.
    save_every: also save a resumable checkpoint every this many updates.
    half: store model.safetensors in fp16 (the shipped size); the resume state stays fp32.
    model_fn: builds the model (default `OAWAM`); tests pass a tiny stand-in.
    snapshots: updates (multiples of save_every) at which a copy of the policy checkpoint, without the
        resume state, is kept beside it as `<out_dir>_step<k>` (learning-curve points).
    """
    cfg = variant(cfg, variant_name)
    stage = cfg.stage
    total = cfg.steps[stage] if steps is None else steps
    out_dir = Path(out_dir) if out_dir is not None else default_out_dir(cfg, variant_name)
    prev_meta = None
    if resume:
        prev_meta = _resume_meta(cfg, variant_name, out_dir, steps)
        total = int(prev_meta["total_steps"]) if steps is None else total
    _check_steps(total, steps, stage, stop_after)

    # ---- data ---------------------------------------------------------------------------------
    if dataset is None:
        dataset = _load_dataset(cfg)
    collate = collate or _collate_fn(cfg)
    if len(dataset) == 0:
        raise TrainError(f"the training dataset is empty (0 samples) for preset '{cfg.name}': "
                         f"write demos and build the cache first (oawam demos / oawam cache)")
    stats = dataset_stats(dataset)

    # ---- model, optimizer, EMA, sampler (from the resume state when resuming) -------------------
    d = setup_distributed(cfg, strategy)
    per_stage = bool(cfg.stage_batch[stage])  # the stage's batch comes from stage_batch, not batch_size
    for field, n in (("batch_size", cfg.batch_for(stage)), ("compose_samples", cfg.compose_samples)):
        if n % d.world:  # global counts: each rank takes its equal share
            ok = max(d.world, n // d.world * d.world)
            if field == "batch_size" and per_stage:
                field, fix = f"stage_batch[{stage}]", ",".join(
                    str(ok if k == stage else b) for k, b in enumerate(cfg.stage_batch))
                hint = f"get_config(..., stage_batch=({fix}))"  # a tuple: not a --set scalar
            else:
                hint = f"--set {field}={ok}"
            raise TrainError(f"{field} = {n} is the count for all {d.world} ranks together and "
                             f"must divide evenly among them (e.g. {hint})")
    full_trunk = stage == 2 and cfg.stage2_trunk == "full"
    lora = stage == 2 and not full_trunk
    model, init_meta = _build_model(cfg, variant_name, model_fn, None if resume else init, stats, d.device,
                                    lora=lora, full_trunk=full_trunk)
    if not resume and not _has_work(cfg, total, model):
        # e.g. no-world or holistic in Stage I, whose only loss (L_world) is off / who have no slot path
        msg = (f"variant {variant_name} has no loss term weighted in (or nothing to train) for stage {stage}: "
               f"the checkpoint holds the starting (--init) weights unchanged")
        warnings.warn(msg, stacklevel=2)
        if d.main:
            _save_unchanged(out_dir, model, cfg, variant_name, total, msg, stats, init, init_meta, half)
        return out_dir
    state = _load_resume_state(out_dir, model, prev_meta, stats) if resume else None
    run = _start_run(model, cfg, d, len(dataset))
    if state is not None:
        start, log_rows = _restore(run, state, out_dir)
    else:
        start, log_rows = 0, []
        _seed_rank(cfg, d.rank)  # per-rank noise (flow tau, augmentations)
    log = ckpt.RunLog(out_dir, log_rows, enabled=d.main)

    # ---- the updates, saving as they go -------------------------------------------------------
    from .losses import loss_weights

    n_tokens = None
    t_run = time.perf_counter()
    seconds_before = float(prev_meta.get("train_seconds", 0.0)) if prev_meta else 0.0  # resumed: time so far
    end = stop_after if stop_after is not None else total
    if start >= end:
        log.close()
        return out_dir
    meta_common = _meta_common(cfg, variant_name, total, stats, run, dataset, lora=lora, full_trunk=full_trunk,
                               init=init, init_meta=init_meta, resumed_meta=prev_meta)
    save = _saver(run, log, out_dir, meta_common, start=start, t_run=t_run, seconds_before=seconds_before, half=half)
    bar = _progress_bar(cfg, variant_name, start, end, full_trunk) if progress and d.main else None
    run_means: dict[str, float] = {}
    warned_nograd = False
    done, snap = start, None
    try:
        run.model.train()
        for step in range(start, end):
            t0, c0 = time.perf_counter(), time.process_time()
            snap = (run.sampler.state_dict(), _rng_state())  # what an interrupted update must give back
            idx = rank_batch(run.sampler, cfg.batch_for(stage), d)
            batch = _to_device(collate([dataset[i] for i in idx]), d.device)
            if "input_ids" in batch:
                n_tokens = int(batch["input_ids"].numel()) * d.world
            losses, lr, mw, gn, ema_d = _update(run, cfg, batch, step, total)
            if not losses["total"].requires_grad and not warned_nograd:  # nothing was stepped
                warnings.warn(f"{variant_name} stage {stage}: the total loss has no gradient (every term is "
                              f"switched off for this variant); steps only log", stacklevel=2)
                warned_nograd = True
            done = step + 1
            vals = {k: float(v.detach()) for k, v in losses.items() if isinstance(v, torch.Tensor) and v.numel() == 1}
            vals = allreduce_mean(vals, d)
            weights = loss_weights(cfg, step, total)
            log.add(_log_row(step, vals, weights, lr=lr, grad_norm=gn, mask_width=mw, ema_decay=ema_d, t0=t0, c0=c0))
            _show_progress(bar, run_means, vals, weights)
            if save_every and (step + 1) % save_every == 0 and step + 1 < end:
                save(step + 1, n_tokens)
                if d.main and (step + 1) in snapshots:  # a learning-curve point: the policy at this update
                    _snapshot(out_dir, step + 1)
        save(end, n_tokens)
    except KeyboardInterrupt:  # keep what was done: a resumable checkpoint at the last finished update
        if done > start:
            if snap is not None and done == step:  # interrupted mid-update: undo its draw from sampler and RNGs
                run.sampler.load_state_dict(snap[0])
                _set_rng_state(snap[1])
            log.rows = [r for r in log.rows if r["step"] < done]
            save(done, n_tokens)
        raise
    finally:
        if bar is not None:
            bar.close()
        log.close()
    barrier(d)
    return out_dir


# ---------------------------------------------------------------------------------------------------
# the phases of train(), in the order it runs them
# ---------------------------------------------------------------------------------------------------
def _resume_meta(cfg: Config, variant_name: str, out_dir: Path, steps: int | None) -> dict:
    """meta.json of the run to resume in `out_dir`, refused if it is another preset, variant or stage, another
    step count than `steps` (when given) or another recipe than `cfg`."""
    if not (out_dir / ckpt.META).is_file():
        raise FileNotFoundError(f"--resume: no checkpoint to resume in '{out_dir}' (missing {ckpt.META})")
    prev_meta = ckpt.read_meta(out_dir)
    for key, want in (("preset", cfg.name), ("variant", variant_name), ("stage", cfg.stage)):
        if prev_meta[key] != want:
            raise ckpt.CheckpointError(f"--resume: checkpoint '{out_dir}' has {key}={prev_meta[key]!r} "
                                       f"but this run has {key}={want!r}")
    if steps is not None and steps != prev_meta["total_steps"]:
        raise TrainError(f"--resume: checkpoint '{out_dir}' was a {prev_meta['total_steps']}-step run; "
                         f"--steps {steps} would change its schedule")
    from .plan import recipe_drift  # plan imports train lazily; here the other way round

    drift = recipe_drift(prev_meta, cfg)
    if drift:  # resuming would finish one schedule with another recipe's settings (e.g. a forgotten --set)
        raise TrainError(f"--resume: checkpoint '{out_dir}' was trained with another recipe than this run: "
                         f"{'; '.join(drift[:4])}; resume with the same settings or train into a new folder")
    return prev_meta


def _check_steps(total: Any, steps: int | None, stage: int, stop_after: int | None) -> None:
    """Refuse a step count that is not a positive int, and a stop_after outside 1..total."""
    if not isinstance(total, int) or isinstance(total, bool) or total <= 0:
        raise TrainError(f"step count must be a positive int, got {total!r} "
                         f"({'--steps' if steps is not None else f'cfg.steps[{stage}]'})")
    if stop_after is not None and not 0 < stop_after <= total:
        raise TrainError(f"stop_after must be in 1..{total}, got {stop_after}")


def _build_model(cfg: Config, variant_name: str, model_fn: Callable[[Config], nn.Module] | None,
                 init: Path | None, stats: dict | None, device: torch.device, *, lora: bool,
                 full_trunk: bool) -> tuple[nn.Module, dict | None]:
    """This stage's model on `device`, built with the loop's seed (the same initial weights on every rank),
    started from the `init` checkpoint if given (refused if its data statistics differ from `stats`; warns
    if it is not the previous stage or is another variant), with LoRA for Stage II's LoRA route and the
    stage's groups trainable. Returns (model, the init checkpoint's meta or None)."""
    stage = cfg.stage
    torch.manual_seed(cfg.seed + stage)  # same initial weights on every rank
    if model_fn is None:
        from .model import OAWAM as model_fn  # noqa: N813
    model = model_fn(cfg)
    init_meta = None
    if init is not None:  # the warnings' stacklevel=3 names train()'s caller
        init_meta = ckpt.read_meta(init)
        ckpt.check_data_stats(init_meta, stats, f"'{ckpt.resolve(init)}' ")
        ckpt.load_into(model, init, cfg)
        if stage > 0 and init_meta["stage"] not in (stage - 1, stage):  # same stage: a warm restart (plan.py)
            warnings.warn(f"--init checkpoint is stage {init_meta['stage']}, not the previous stage {stage - 1}",
                          stacklevel=3)
        if init_meta["variant"] != variant_name:
            warnings.warn(f"--init checkpoint is variant {init_meta['variant']!r}, this run {variant_name!r}",
                          stacklevel=3)
    if lora:
        add_lora(model, cfg)
    set_trainable(model, stage, full_trunk)
    model.to(device)
    return model, init_meta


def _has_work(cfg: Config, total: int, model: nn.Module) -> bool:
    """Whether the stage weights in a loss term (at its first, middle or last update) and has anything to train."""
    from .losses import loss_weights

    active = any(v > 0 for s in sorted({0, total // 2, total - 1}) for v in loss_weights(cfg, s, total).values())
    return active and any(p.requires_grad for p in model.parameters())


def _save_unchanged(out_dir: Path, model: nn.Module, cfg: Config, variant_name: str, total: int, msg: str,
                    stats: dict | None, init: Path | None, init_meta: dict | None, half: bool) -> None:
    """The checkpoint of a stage with nothing to train: the starting weights, complete, `skipped` in its meta."""
    ckpt.RunLog(out_dir, [], enabled=False).write()
    ckpt.save(out_dir, policy_state_dict(model), dict(
        preset=cfg.name, variant=variant_name, stage=cfg.stage, step=total, total_steps=total, complete=True,
        skipped=msg, data_stats=stats, config=dataclasses.asdict(cfg), trainable_params=0,
        init=None if init_meta is None else dict(path=str(init), variant=init_meta["variant"],
                                                 stage=init_meta["stage"], step=init_meta["step"]),
        git=ckpt.git_commit()), half=half)


def _load_resume_state(out_dir: Path, model: nn.Module, prev_meta: dict, stats: dict | None) -> dict:
    """The resume state saved in `out_dir`, its live weights loaded into `model` (refused if the dataset's
    statistics or the tensor shapes differ from the checkpoint's)."""
    state = ckpt.load_train_state(out_dir)
    ckpt.check_data_stats(prev_meta, stats, f"'{out_dir}' ")
    ckpt.check_shapes(state["model"], model, f"'{out_dir}' ({ckpt.STATE}) ")
    model.load_state_dict(state["model"])
    return state


@dataclasses.dataclass
class _Run:
    """What the updates and the saves of one run share."""

    model: nn.Module  # wrapped for the strategy (DDP / FSDP2); `unwrap(model)` is the plain model
    d: Dist
    named: list[tuple[str, nn.Parameter]]  # the trainable parameters
    opt: torch.optim.AdamW
    ema: EMA | None  # Stage II only
    sampler: IndexSampler


def _start_run(model: nn.Module, cfg: Config, d: Dist, n_samples: int) -> _Run:
    """Wrap `model` for the strategy, then AdamW over its trainable parameters, the EMA (Stage II) and the
    seeded sampler of the `n_samples` dataset indices."""
    model = wrap(model, d)
    named = [(n, p) for n, p in unwrap(model).named_parameters() if p.requires_grad]
    opt = make_optimizer(named, cfg)
    ema = EMA(named, cfg.ema_decay) if cfg.stage == 2 else None
    sampler = IndexSampler(n_samples, seed=cfg.seed * 1000 + cfg.stage)
    return _Run(model, d, named, opt, ema, sampler)


def _restore(run: _Run, state: dict, out_dir: Path) -> tuple[int, list[dict]]:
    """Put a resume state into the optimizer, EMA, sampler and this rank's RNGs; returns (the update to go on
    from, the log rows before it)."""
    d = run.d
    load_optim_state(run.opt, run.model, state["optimizer"], d)
    if run.ema is not None:
        run.ema.load_state_dict(state["ema"])
    run.sampler.load_state_dict(state["sampler"])
    start = int(state["step"])
    rng = state["rng"][d.rank] if d.rank < len(state["rng"]) else state["rng"][0]
    _set_rng_state(rng)
    return start, [r for r in ckpt.ckpt_log_rows(out_dir) if int(r["step"]) < start]


def _meta_common(cfg: Config, variant_name: str, total: int, stats: dict | None, run: _Run, dataset: Any, *,
                 lora: bool, full_trunk: bool, init: Path | None, init_meta: dict | None,
                 resumed_meta: dict | None) -> dict:
    """The meta.json fields every checkpoint of this run shares (each save adds step, timing, completeness)."""
    d, stage, named = run.d, cfg.stage, run.named
    groups = [g for g in STAGE_GROUPS[stage] if getattr(unwrap(run.model), g, None) is not None]
    meta = dict(preset=cfg.name, variant=variant_name, stage=stage, total_steps=total, data_stats=stats,
                config=dataclasses.asdict(cfg),
                trainable_groups=groups + (["lora"] if lora else ["trunk"] if full_trunk else []),
                trainable_params=sum(p.numel() for _, p in named),
                lora=dict(r=cfg.lora_r, alpha=cfg.lora_alpha, dropout=cfg.lora_dropout,
                          targets=list(LORA_TARGETS), merged_into_weights=True) if lora else None,
                ema=dict(decay=cfg.ema_decay, warmup="min(decay, (1+step)/(10+step))",
                         weights_are_ema=True) if stage == 2 else None,
                init=None if init_meta is None else dict(path=str(init), preset=init_meta["preset"],
                                                         variant=init_meta["variant"],
                                                         stage=init_meta["stage"], step=init_meta["step"]),
                data=dict(n_samples=len(dataset), n_episodes=len(getattr(dataset, "episodes", [])) or None,
                          backend=ckpt.jsonable(getattr(dataset, "backend", None)),
                          cache=ckpt.jsonable(getattr(dataset, "root", None))),
                vq_path=ckpt.jsonable(getattr(dataset, "vq_path", None)),
                world_size=d.world, strategy=d.strategy, batch_size_per_rank=cfg.batch_for() // d.world,
                git=ckpt.git_commit())
    if resumed_meta:  # a resumed run keeps the init its first part recorded
        meta["init"] = resumed_meta.get("init")
    return meta


def _saver(run: _Run, log: ckpt.RunLog, out_dir: Path, meta_common: dict, *, start: int, t_run: float,
           seconds_before: float, half: bool) -> Callable[[int, int | None], None]:
    """`save(step_done, tokens_per_step)`: the run's checkpoint after `step_done` updates (policy weights,
    resume state, log, meta). Every rank calls it (the gathers are collective); rank 0 writes."""
    model, d, ema, total = run.model, run.d, run.ema, meta_common["total_steps"]

    def save(step_done: int, tokens_per_step: int | None) -> None:
        live = full_state(model, d)
        policy = live
        if ema is not None:  # Stage II: the policy is the EMA weights with LoRA merged in
            with ema.swapped_in(unwrap(model)):
                # under FSDP the gathered state (only rank 0 gets it; merged there, below)
                policy = full_state(model, d) if d.strategy == "fsdp" else policy_state_dict(unwrap(model))
        rngs = gather_objects(_rng_state(), d)
        optim = optim_state(run.opt, model, d)  # collective under FSDP: every rank calls it
        ema_state = ema.state_dict() if ema is not None else None
        if not d.main:
            return
        if ema is not None and d.strategy == "fsdp":
            policy = policy_state_dict(unwrap(model), policy)
        train_state = {"model": live, "optimizer": optim, "ema": ema_state,
                       "sampler": run.sampler.state_dict(), "rng": rngs, "step": step_done}
        seconds = seconds_before + (time.perf_counter() - t_run)
        done_steps = step_done - start
        meta = dict(meta_common, step=step_done, complete=step_done >= total, train_seconds=round(seconds, 3),
                    s_per_step=round((time.perf_counter() - t_run) / max(1, done_steps), 4),
                    tokens_per_step=tokens_per_step)
        log.write()
        ckpt.save(out_dir, policy, meta, train_state=train_state, half=half)

    return save


def _progress_bar(cfg: Config, variant_name: str, start: int, end: int, full_trunk: bool):
    """A tqdm bar (on stderr) over the updates start..end, named after the run."""
    from tqdm.auto import tqdm

    return tqdm(total=end, initial=start, desc=f"{cfg.name} {variant_name} {STAGE_NAMES[cfg.stage]}"
                + (f" [trunk: {'full' if full_trunk else 'LoRA'}]" if cfg.stage == 2 else ""),
                dynamic_ncols=True, file=sys.stderr)


def _update(run: _Run, cfg: Config, batch: dict, step: int,
            total: int) -> tuple[dict, float, float | None, torch.Tensor, float | None]:
    """Update `step` of `total` on `batch`: the scheduled learning rate, the forward (Stage 0: at the scheduled
    OA mask width; bf16 autocast on GPU, and on CPU with `cpu_bf16`), backward, gradient clipping, the AdamW step (none when the loss has
    no gradient) and the EMA. Returns (losses, lr, mask width or None, grad norm, EMA decay or None)."""
    from .losses import mask_width

    lr = lr_at(step, total, cfg.lr[cfg.stage], cfg.warmup_frac, cfg.min_lr_frac)
    for g in run.opt.param_groups:
        g["lr"] = lr
    mw = mask_width(cfg, step, total) if cfg.stage == 0 else None
    autocast = (torch.autocast("cuda", dtype=torch.bfloat16) if run.d.device.type == "cuda"
                else torch.autocast("cpu", dtype=torch.bfloat16) if cfg.cpu_bf16 else contextlib.nullcontext())
    with autocast:
        _, losses = run.model(batch, step=step, total_steps=total, mask_width=mw)
    loss = losses["total"]
    run.opt.zero_grad(set_to_none=True)
    if loss.requires_grad:
        loss.backward()
        grads = [p for _, p in run.named if p.grad is not None]
        # max_norm=inf when clipping is off: the norm is still logged and the grads scale by 1.0
        gn = (torch.nn.utils.clip_grad_norm_(grads, cfg.grad_clip if cfg.grad_clip > 0 else math.inf)
              if grads else torch.zeros(()))
        run.opt.step()
    else:  # e.g. the no-world variant in Stage I, whose only loss is switched off
        gn = torch.zeros(())
    ema_d = run.ema.update(run.named, step) if run.ema is not None else None
    return losses, lr, mw, gn, ema_d


def _log_row(step: int, vals: dict[str, float], weights: dict, *, lr: float, grad_norm: torch.Tensor,
             mask_width: float | None, ema_decay: float | None, t0: float, c0: float) -> dict:
    """One train_log.csv row: the update's losses (mean over ranks), their weights, lr, grad norm, mask width,
    EMA decay, and wall / CPU seconds since `t0` / `c0`."""
    row = {"step": step, "lr": lr, **{f"loss_{k}" if k != "total" else "loss": v for k, v in vals.items()}}
    row.update({f"w_{k}": float(v) for k, v in weights.items()})
    row.update(grad_norm=float(grad_norm), mask_width=mask_width if mask_width is not None else "",
               ema_decay=ema_decay if ema_decay is not None else "", sec=round(time.perf_counter() - t0, 4),
               cpu_sec=round(time.process_time() - c0, 4))
    return row


def _show_progress(bar, run_means: dict[str, float], vals: dict[str, float], weights: dict) -> None:
    """Fold `vals` into the running means; on the bar (if any), one more update and the running total and
    every term weighted in at this step."""
    for k, v in vals.items():
        run_means[k] = v if k not in run_means else 0.9 * run_means[k] + 0.1 * v
    if bar is not None:
        bar.update(1)
        bar.set_postfix({k: f"{v:.3g}" for k, v in sorted(run_means.items(), key=lambda kv: kv[0] != "total")
                         if k == "total" or weights.get(k, 0.0) > 0}, refresh=False)


def _snapshot(out_dir: Path, step: int) -> Path:
    """A copy of the checkpoint in `out_dir` without its resume state, `<out_dir>_step<step>`."""
    snap_dir = out_dir.parent / f"{out_dir.name}_step{step}"
    shutil.rmtree(snap_dir, ignore_errors=True)
    shutil.copytree(out_dir, snap_dir, ignore=shutil.ignore_patterns(ckpt.STATE, "*.partial"))
    return snap_dir


# ---------------------------------------------------------------------------------------------------
# torchrun entry point: torchrun --nproc_per_node 2 -m oawam_lite.train --preset debug --stage 0 ...
# ---------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    import argparse

    from .config import PRESETS, VARIANTS

    p = argparse.ArgumentParser(prog="python -m oawam_lite.train", description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="lite", choices=sorted(PRESETS))
    p.add_argument("--stage", type=int, choices=(0, 1, 2), required=True)
    p.add_argument("--variant", default="V0", choices=sorted(VARIANTS))
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--init", default=None)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--out", default=None)
    p.add_argument("--strategy", default=None, choices=("single", "ddp", "fsdp"))
    a = p.parse_args(argv)
    cfg = get_config(a.preset, stage=a.stage)
    try:
        train(cfg, a.variant, steps=a.steps, out_dir=Path(a.out) if a.out else None,
              init=Path(a.init) if a.init else None, resume=a.resume, strategy=a.strategy)
    except (ValueError, FileNotFoundError) as e:
        print(f"oawam train: error: {e}", file=sys.stderr)
        return 2
    finally:
        teardown()
    return 0


if __name__ == "__main__":
    sys.exit(main())


# ---------------------------------------------------------------------------------------------------
# exercises of notebooks/05_training_stages.ipynb (answers computed by the functions above)
# ---------------------------------------------------------------------------------------------------
def _register_exercises() -> None:
    from .exercises import exercise
    from .losses import loss_weights

    @exercise("05.role_off", "At which update (0-based) of the lite preset's Stage II is L_role switched off?")
    def _role_off() -> int:
        c = get_config("lite", stage=2)
        return next(s for s in range(c.steps[2]) if loss_weights(c, s, c.steps[2])["role"] == 0.0)

    @exercise("05.peak_lr", "At which update (0-based) does the lite preset's Stage 0 learning rate reach its peak?")
    def _peak_lr() -> int:
        c = get_config("lite", stage=0)
        lrs = [lr_at(s, c.steps[0], c.lr[0], c.warmup_frac, c.min_lr_frac) for s in range(c.steps[0])]
        return lrs.index(max(lrs))

    @exercise("05.stage1_params", "How many parameters does Stage I train in the lite preset (V0)?")
    def _stage1_params() -> int:
        from .model import OAWAM

        with torch.device("meta"):
            m = OAWAM(get_config("lite", stage=1))
        set_trainable(m, 1)
        return sum(p.numel() for p in m.parameters() if p.requires_grad)


_register_exercises()
