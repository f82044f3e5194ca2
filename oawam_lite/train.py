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
(gloo on CPU, NCCL on GPU); each rank takes a disjoint slice of the global batch of
`cfg.batch_size * world_size` samples. For the `paper` preset (or `strategy="fsdp"`) the trunk's
decoder layers and the model are sharded with FSDP2 (`torch.distributed.fsdp.fully_shard`) and
bf16 compute on GPU; only rank 0 writes files, with a full (gathered) state dict.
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
from .distributed import (  # noqa: F401  (Dist, setup_distributed: re-exported, they lived here)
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
        if not (out_dir / ckpt.META).is_file():
            raise FileNotFoundError(f"--resume: no checkpoint to resume in '{out_dir}' (missing {ckpt.META})")
        prev_meta = ckpt.read_meta(out_dir)
        for key, want in (("preset", cfg.name), ("variant", variant_name), ("stage", stage)):
            if prev_meta[key] != want:
                raise ckpt.CheckpointError(f"--resume: checkpoint '{out_dir}' has {key}={prev_meta[key]!r} "
                                           f"but this run has {key}={want!r}")
        if steps is None:
            total = int(prev_meta["total_steps"])
        elif steps != prev_meta["total_steps"]:
            raise TrainError(f"--resume: checkpoint '{out_dir}' was a {prev_meta['total_steps']}-step run; "
                             f"--steps {steps} would change its schedule")
        from .plan import recipe_drift  # plan imports train lazily; here the other way round

        drift = recipe_drift(prev_meta, cfg)
        if drift:  # resuming would finish one schedule with another recipe's settings (e.g. a forgotten --set)
            raise TrainError(f"--resume: checkpoint '{out_dir}' was trained with another recipe than this run: "
                             f"{'; '.join(drift[:4])}; resume with the same settings or train into a new folder")
    if not isinstance(total, int) or isinstance(total, bool) or total <= 0:
        raise TrainError(f"step count must be a positive int, got {total!r} "
                         f"({'--steps' if steps is not None else f'cfg.steps[{stage}]'})")
    if stop_after is not None and not 0 < stop_after <= total:
        raise TrainError(f"stop_after must be in 1..{total}, got {stop_after}")

    # ---- data ---------------------------------------------------------------------------------
    if dataset is None:
        dataset = _load_dataset(cfg)
    collate = collate or _collate_fn(cfg)
    if len(dataset) == 0:
        raise TrainError(f"the training dataset is empty (0 samples) for preset '{cfg.name}': "
                         f"write demos and build the cache first (oawam demos / oawam cache)")
    stats = dataset_stats(dataset)

    # ---- model --------------------------------------------------------------------------------
    d = setup_distributed(cfg, strategy)
    torch.manual_seed(cfg.seed + stage)  # same initial weights on every rank
    if model_fn is None:
        from .model import OAWAM as model_fn  # noqa: N813
    model = model_fn(cfg)
    init_meta = None
    if init is not None and not resume:
        init_meta = ckpt.read_meta(init)
        ckpt.check_data_stats(init_meta, stats, f"'{ckpt.resolve(init)}' ")
        ckpt.load_into(model, init, cfg)
        if stage > 0 and init_meta["stage"] not in (stage - 1, stage):  # same stage: a warm restart (plan.py)
            warnings.warn(f"--init checkpoint is stage {init_meta['stage']}, not the previous stage {stage - 1}",
                          stacklevel=2)
        if init_meta["variant"] != variant_name:
            warnings.warn(f"--init checkpoint is variant {init_meta['variant']!r}, this run {variant_name!r}",
                          stacklevel=2)
    full_trunk = stage == 2 and cfg.stage2_trunk == "full"
    lora = stage == 2 and not full_trunk
    if lora:
        add_lora(model, cfg)
    set_trainable(model, stage, full_trunk)
    model.to(d.device)

    from .losses import loss_weights, mask_width

    active = any(v > 0 for s in sorted({0, total // 2, total - 1}) for v in loss_weights(cfg, s, total).values())
    if not resume and (not active or not any(p.requires_grad for p in model.parameters())):
        # e.g. no-world or holistic in Stage I, whose only loss (L_world) is off / who have no slot path
        msg = (f"variant {variant_name} has no loss term weighted in (or nothing to train) for stage {stage}: "
               f"the checkpoint holds the starting (--init) weights unchanged")
        warnings.warn(msg, stacklevel=2)
        if d.main:
            ckpt.RunLog(out_dir, [], enabled=False).write()
            ckpt.save(out_dir, policy_state_dict(model), dict(
                preset=cfg.name, variant=variant_name, stage=stage, step=total, total_steps=total, complete=True,
                skipped=msg, data_stats=stats, config=dataclasses.asdict(cfg), trainable_params=0,
                init=None if init_meta is None else dict(path=str(init), variant=init_meta["variant"],
                                                         stage=init_meta["stage"], step=init_meta["step"]),
                git=ckpt.git_commit()), half=half)
        return out_dir

    state = None
    if resume:
        state = ckpt.load_train_state(out_dir)
        ckpt.check_data_stats(prev_meta, stats, f"'{out_dir}' ")
        ckpt.check_shapes(state["model"], model, f"'{out_dir}' ({ckpt.STATE}) ")
        model.load_state_dict(state["model"])
    model = wrap(model, d)
    named = [(n, p) for n, p in unwrap(model).named_parameters() if p.requires_grad]
    opt = make_optimizer(named, cfg)
    ema = EMA(named, cfg.ema_decay) if stage == 2 else None
    sampler = IndexSampler(len(dataset), seed=cfg.seed * 1000 + stage)
    start = 0
    log_rows: list[dict] = []
    if state is not None:
        load_optim_state(opt, model, state["optimizer"], d)
        if ema is not None:
            ema.load_state_dict(state["ema"])
        sampler.load_state_dict(state["sampler"])
        start = int(state["step"])
        rng = state["rng"][d.rank] if d.rank < len(state["rng"]) else state["rng"][0]
        _set_rng_state(rng)
        log_rows = [r for r in ckpt.ckpt_log_rows(out_dir) if int(r["step"]) < start]
    else:
        torch.manual_seed(cfg.seed + stage + 7919 * d.rank)  # per-rank noise (flow tau, augmentations)
        np.random.seed((cfg.seed + stage + 7919 * d.rank) % 2**32)
        random.seed(cfg.seed + stage + 7919 * d.rank)
    log = ckpt.RunLog(out_dir, log_rows, enabled=d.main)

    n_tokens = None
    t_run = time.perf_counter()
    seconds_before = float(prev_meta.get("train_seconds", 0.0)) if prev_meta and state is not None else 0.0
    end = stop_after if stop_after is not None else total
    if start >= end:
        log.close()
        return out_dir
    run_means: dict[str, float] = {}
    warned_nograd = False
    groups = [g for g in STAGE_GROUPS[stage] if getattr(unwrap(model), g, None) is not None]
    meta_common = dict(preset=cfg.name, variant=variant_name, stage=stage, total_steps=total, data_stats=stats,
                       config=dataclasses.asdict(cfg), trainable_groups=groups + (["lora"] if lora else ["trunk"] if full_trunk else []),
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
                       world_size=d.world, strategy=d.strategy, batch_size_per_rank=cfg.batch_size,
                       git=ckpt.git_commit())
    if prev_meta and state is not None:
        meta_common["init"] = prev_meta.get("init")

    def save(step_done: int) -> None:
        """Checkpoint after `step_done` updates: policy weights, resume state, log, meta (rank 0 writes)."""
        live = full_state(model, d)
        policy = live
        if ema is not None:  # Stage II: the policy is the EMA weights with LoRA merged in
            with ema.swapped_in(unwrap(model)):
                # under FSDP the gathered state (only rank 0 gets it; merged there, below)
                policy = full_state(model, d) if d.strategy == "fsdp" else policy_state_dict(unwrap(model))
        rngs = gather_objects(_rng_state(), d)
        optim = optim_state(opt, model, d)  # collective under FSDP: every rank calls it
        ema_state = ema.state_dict() if ema is not None else None
        if not d.main:
            return
        if ema is not None and d.strategy == "fsdp":
            policy = policy_state_dict(unwrap(model), policy)
        train_state = {"model": live, "optimizer": optim, "ema": ema_state,
                       "sampler": sampler.state_dict(), "rng": rngs, "step": step_done}
        seconds = seconds_before + (time.perf_counter() - t_run)
        done_steps = step_done - start
        meta = dict(meta_common, step=step_done, complete=step_done >= total, train_seconds=round(seconds, 3),
                    s_per_step=round((time.perf_counter() - t_run) / max(1, done_steps), 4),
                    tokens_per_step=n_tokens)
        log.write()
        ckpt.save(out_dir, policy, meta, train_state=train_state, half=half)

    bar = None
    if progress and d.main:
        from tqdm.auto import tqdm

        bar = tqdm(total=end, initial=start, desc=f"{cfg.name} {variant_name} {STAGE_NAMES[stage]}"
                   + (f" [trunk: {'full' if full_trunk else 'LoRA'}]" if stage == 2 else ""),
                   dynamic_ncols=True, file=sys.stderr)
    done, snap = start, None
    try:
        model.train()
        for step in range(start, end):
            t0, c0 = time.perf_counter(), time.process_time()
            snap = (sampler.state_dict(), _rng_state())  # what an interrupted update must give back
            idx = sampler.next(cfg.batch_size * d.world)[d.rank::d.world]
            batch = _to_device(collate([dataset[i] for i in idx]), d.device)
            if "input_ids" in batch:
                n_tokens = int(batch["input_ids"].numel()) * d.world
            lr = lr_at(step, total, cfg.lr[stage], cfg.warmup_frac, cfg.min_lr_frac)
            for g in opt.param_groups:
                g["lr"] = lr
            mw = mask_width(cfg, step, total) if stage == 0 else None
            autocast = (torch.autocast("cuda", dtype=torch.bfloat16) if d.device.type == "cuda"
                        else contextlib.nullcontext())
            with autocast:
                _, losses = model(batch, step=step, total_steps=total, mask_width=mw)
            loss = losses["total"]
            opt.zero_grad(set_to_none=True)
            if loss.requires_grad:
                loss.backward()
                grads = [p for _, p in named if p.grad is not None]
                # max_norm=inf when clipping is off: the norm is still logged and the grads scale by 1.0
                gn = (torch.nn.utils.clip_grad_norm_(grads, cfg.grad_clip if cfg.grad_clip > 0 else math.inf)
                      if grads else torch.zeros(()))
                opt.step()
            else:  # e.g. the no-world variant in Stage I, whose only loss is switched off
                gn = torch.zeros(())
                if not warned_nograd:
                    warnings.warn(f"{variant_name} stage {stage}: the total loss has no gradient (every term is "
                                  f"switched off for this variant); steps only log", stacklevel=2)
                    warned_nograd = True
            ema_d = ema.update(named, step) if ema is not None else None
            done = step + 1
            vals = {k: float(v.detach()) for k, v in losses.items() if isinstance(v, torch.Tensor) and v.numel() == 1}
            vals = allreduce_mean(vals, d)
            row = {"step": step, "lr": lr, **{f"loss_{k}" if k != "total" else "loss": v for k, v in vals.items()}}
            weights = loss_weights(cfg, step, total)
            row.update({f"w_{k}": float(v) for k, v in weights.items()})
            row.update(grad_norm=float(gn), mask_width=mw if mw is not None else "",
                       ema_decay=ema_d if ema_d is not None else "", sec=round(time.perf_counter() - t0, 4),
                       cpu_sec=round(time.process_time() - c0, 4))
            log.add(row)
            for k, v in vals.items():
                run_means[k] = v if k not in run_means else 0.9 * run_means[k] + 0.1 * v
            if bar is not None:
                bar.update(1)
                # running means of the total and of every term that is weighted in at this step
                bar.set_postfix({k: f"{v:.3g}" for k, v in sorted(run_means.items(), key=lambda kv: kv[0] != "total")
                                 if k == "total" or weights.get(k, 0.0) > 0}, refresh=False)
            if save_every and (step + 1) % save_every == 0 and step + 1 < end:
                save(step + 1)
                if d.main and (step + 1) in snapshots:  # a learning-curve point: the policy at this update
                    snap_dir = out_dir.parent / f"{out_dir.name}_step{step + 1}"
                    shutil.rmtree(snap_dir, ignore_errors=True)
                    shutil.copytree(out_dir, snap_dir, ignore=shutil.ignore_patterns(ckpt.STATE, "*.partial"))
        save(end)
    except KeyboardInterrupt:  # keep what was done: a resumable checkpoint at the last finished update
        if done > start:
            if snap is not None and done == step:  # interrupted mid-update: undo its draw from sampler and RNGs
                sampler.load_state_dict(snap[0])
                _set_rng_state(snap[1])
            log.rows = [r for r in log.rows if r["step"] < done]
            save(done)
        raise
    finally:
        if bar is not None:
            bar.close()
        log.close()
    barrier(d)
    return out_dir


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
