"""Training throughput and peak memory of the `lite` preset, beside a plain causal trunk (App. G).

Each row runs in its own subprocess (so its peak memory is its own) on the same synthetic perception
cache (`dataset.fake_episode` -> frozen perception -> cache; no simulator needed):

- `plain trunk`: the same trunk size (layers, width, FFN, vocabulary) with OA off (no key mask, no
  address reset, no SE(3) bias), a plain causal mask, next-token cross-entropy through `lm_head`, every
  parameter trained with the same AdamW / clipping -- the reference a standard decoder would get;
- `stage 0`, `stage I`, `stage II`: `oawam_lite.train.train` itself (V0), so the figures include the
  sampler, collate (sequence and mask building), the OA trunk, the heads, the loss terms (Stage II runs
  a second forward for L_compose) and the optimizer / EMA;
- `same, no SE(3) bias`: stage 0 with the optional relative-geometry bias off, to show its share;
- `stage II, old recipe`: Stage II as the lite preset had it before the working-policy recipe
  (`OLD_STAGE2`), beside today's: samples per CPU-second and (tau, eps) draws per CPU-second of both.

Throughput = training tokens per second = B * L / (median seconds per update, first update excluded),
both by wall time and by the process's CPU time (with 1 thread the CPU time is what an idle core gives;
it does not move when other processes load a shared machine).
Peak memory = the subprocess's peak resident set size (ru_maxrss), and its increase over the process
after imports and data loading. The ratio stage 0 / plain compares like with like (full trunk
trained in both; goal >= 0.9). Prints, never asserts.

    .venv/bin/python bench/bench_train.py [--preset lite] [--steps 5] [--threads 1] [--profile | --bf16]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

KINDS = ("plain", "stage0", "stage0-nose3", "stage1", "stage2", "stage2-old")
# --profile: where one Stage-II update's time goes, by removing one piece at a time from the new recipe (each
# row in its own process, same batches): the saving of a row is that piece's cost; `collate` times the sampler
# + collation (sequence and mask building) alone; the rest of the update is the trunk's forward + backward,
# the slot tokenizer, the action head and the optimizer.
PROFILE = {"stage2-nocompose": dict(use_compose=False), "stage2-noworld": dict(use_world=False),
           "stage2-novq": dict(lambda_vq=0.0), "stage2-K1": dict(flow_draws=1)}
# --bf16: the same Stage-II update with the forward under bf16 autocast on the CPU (`cpu_bf16`), beside fp32
BF16 = {"stage2-bf16": dict(cpu_bf16=True), "stage0-bf16": dict(cpu_bf16=True)}
PROFILE_PIECES = {"stage2-nocompose": "second forward of L_compose", "stage2-noworld": "world head + L_world",
                  "stage2-novq": "VQ logits over the vocabulary + L_vq", "stage2-K1": "the K-1 extra flow-matching draws"}
LABELS = {"plain": "plain causal trunk", "stage0": "OA-WAM stage 0", "stage0-nose3": "  same, no SE(3) bias",
          "stage1": "OA-WAM stage I", "stage2": "OA-WAM stage II", "stage2-old": "  stage II, old recipe",
          "stage2-nocompose": "  II without L_compose", "stage2-noworld": "  II without L_world",
          "stage2-novq": "  II without L_vq", "stage2-K1": "  II with 1 draw", "collate": "sampler + collate",
          "stage2-bf16": "  II, bf16 autocast", "stage0-bf16": "  0, bf16 autocast"}
# The Stage-II recipe of the lite preset before the working-policy change (LoRA r=8 on a frozen trunk, one
# flow-matching draw per sample, L_compose's second forward on the whole batch): the bench's "old" row.
OLD_STAGE2 = dict(stage2_trunk="lora", flow_draws=1, compose_samples=0)


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def build_cache(preset: str, root: Path, n_episodes: int = 4, n_frames: int = 16) -> Path:
    import torch

    from oawam_lite.config import get_config
    from oawam_lite.dataset import fake_episode, perceive_episode, write_cache
    from oawam_lite.language import LabelEncoder
    from oawam_lite.perception import EpisodePerception
    from oawam_lite.vq import LiteVQ

    cfg = get_config(preset)
    torch.manual_seed(0)
    per = EpisodePerception(cfg, LiteVQ(cfg).eval(), LabelEncoder(cfg, backend="learned"))
    eps = []
    for s in range(n_episodes):
        fe = fake_episode(cfg, n_frames, seed=s)
        ep = perceive_episode(per, fe["obs"], bddl=fe["bddl"])
        ep.update(actions=fe["actions"], instruction=fe["instruction"], key=f"bench_{s:02d}")
        eps.append(ep)
    return write_cache(cfg, eps, root)


def _plain(cfg, ds, steps: int) -> tuple[list[float], list[float], int]:
    """A plain causal decoder of the same size, trained by next-token CE on the same batches."""
    import dataclasses
    import math

    import torch
    import torch.nn.functional as F

    from oawam_lite.dataset import collate
    from oawam_lite.train import IndexSampler, lr_at, make_optimizer
    from oawam_lite.trunk import Trunk
    from oawam_lite.vocab import vocab_layout

    pc = dataclasses.replace(cfg, key_mask=False, reset_hook=False, se3_bias=False, stage=0)
    V = vocab_layout(pc).size
    torch.manual_seed(0)
    model = torch.nn.ModuleDict({"trunk": Trunk(pc, V), "lm_head": torch.nn.Linear(pc.hidden, V, bias=False)})
    named = list(model.named_parameters())
    opt = make_optimizer(named, pc)
    sampler = IndexSampler(len(ds), seed=0)
    secs, cpus, L = [], [], 0
    for step in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        batch = collate([ds[i] for i in sampler.next(pc.batch_size)])
        ids = batch["input_ids"]
        B, L = ids.shape
        causal = torch.tril(torch.ones(L, L, dtype=torch.bool))[None].expand(B, L, L)
        for g in opt.param_groups:
            g["lr"] = lr_at(step, steps, pc.lr[0], pc.warmup_frac, pc.min_lr_frac)
        h = model["trunk"](model["trunk"].embed_tokens(ids), batch["position_ids"], causal)
        loss = F.cross_entropy(model["lm_head"](h[:, :-1]).flatten(0, 1), ids[:, 1:].flatten())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for _, p in named], pc.grad_clip or math.inf)
        opt.step()
        secs.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return secs, cpus, L


def run_one(kind: str, preset: str, cache: Path, steps: int, threads: int) -> dict:
    import torch

    from oawam_lite.config import get_config
    from oawam_lite.dataset import SampleDataset
    from oawam_lite.train import read_log, train

    torch.set_num_threads(threads)
    cfg = get_config(preset)
    ds = SampleDataset(cfg, "train", cache=cache)
    ds[0]
    base = _rss_mb()
    c = cfg
    if kind == "plain":
        secs, cpus, L = _plain(cfg, ds, steps)
        B = cfg.batch_size
    elif kind == "collate":
        from oawam_lite.dataset import collate
        from oawam_lite.train import IndexSampler

        sampler, secs, cpus = IndexSampler(len(ds), seed=0), [], []
        for _ in range(steps):
            t0, c0 = time.perf_counter(), time.process_time()
            batch = collate([ds[i] for i in sampler.next(cfg.batch_size)])
            secs.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        B, L = batch["input_ids"].shape
    else:
        stage = int(kind[len("stage")])
        with tempfile.TemporaryDirectory() as tmp:
            extra = OLD_STAGE2 if kind.endswith("-old") else PROFILE.get(kind) or BF16.get(kind, {})
            c = get_config(preset, stage=stage, se3_bias=not kind.endswith("-nose3") and get_config(preset).se3_bias,
                           **extra)
            out = train(c, "V0", steps=steps, out_dir=Path(tmp) / "ck", dataset=ds, progress=False)
            log = read_log(out)
            secs, cpus = [float(r["sec"]) for r in log], [float(r["cpu_sec"]) for r in log]
            meta = json.loads((out / "meta.json").read_text())
            B, L = cfg.batch_size, meta["tokens_per_step"] // cfg.batch_size
    sec = statistics.median(secs[1:] if len(secs) > 1 else secs)
    cpu = statistics.median(cpus[1:] if len(cpus) > 1 else cpus)
    K = c.flow_draws if kind.startswith("stage2") else 0
    return {"kind": kind, "B": B, "L": L, "K": K, "s_per_step": sec, "tokens_per_s": B * L / sec, "cpu_s_per_step": cpu,
            "cpu_tokens_per_s": B * L / cpu,
            "peak_rss_mb": _rss_mb(), "rss_after_setup_mb": base, "threads": threads}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="lite")
    p.add_argument("--steps", type=int, default=5, help="updates per row (the first one is warm-up)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--kinds", default=",".join(KINDS))
    p.add_argument("--profile", action="store_true",
                   help="Stage II new vs old recipe, and where one Stage-II update's time goes")
    p.add_argument("--bf16", action="store_true",
                   help="Stage 0 and Stage II in fp32 beside the same updates under bf16 autocast (cpu_bf16)")
    p.add_argument("--one", default=None, help=argparse.SUPPRESS)  # internal: run one row, print JSON
    p.add_argument("--cache", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.one:
        print("BENCH_JSON " + json.dumps(run_one(a.one, a.preset, Path(a.cache), a.steps, a.threads)))
        return
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        cache = build_cache(a.preset, Path(tmp) / "cache")
        print(f"bench_train: preset={a.preset} synthetic cache built in {time.perf_counter() - t0:.1f} s; "
              f"{a.steps} updates per row, threads={a.threads}, each row in its own process")
        rows = []
        env = dict(os.environ, OMP_NUM_THREADS=str(a.threads))
        kinds = (["stage2", "stage2-old", *PROFILE, "collate"] if a.profile
                 else ["stage0", "stage0-bf16", "stage2", "stage2-bf16"] if a.bf16 else a.kinds.split(","))
        for kind in kinds:
            r = subprocess.run([sys.executable, __file__, "--one", kind, "--preset", a.preset, "--cache", str(cache),
                                "--steps", str(a.steps), "--threads", str(a.threads)], capture_output=True, text=True,
                               env=env)
            line = [x for x in r.stdout.splitlines() if x.startswith("BENCH_JSON ")]
            if r.returncode or not line:
                print(f"  {kind}: failed\n{r.stderr[-2000:]}")
                continue
            rows.append(json.loads(line[-1][len("BENCH_JSON "):]))
    if not rows:
        return
    plain = next((r for r in rows if r["kind"] == "plain"), None)
    print(f"  {'row':22s} {'B x L':>9s} {'wall s/upd':>10s} {'tokens/s':>8s} {'CPU s/upd':>9s} {'CPU tok/s':>9s} "
          f"{'vs plain':>8s} {'peak RSS MB':>11s} {'(+ setup)':>9s}")
    for r in rows:
        ratio = f"{r['cpu_tokens_per_s'] / plain['cpu_tokens_per_s']:.2f}" if plain else "-"
        print(f"  {LABELS[r['kind']]:22s} {r['B']:>4d} x {r['L']:<4d}{r['s_per_step']:>10.3f} {r['tokens_per_s']:>8.0f} "
              f"{r['cpu_s_per_step']:>9.3f} {r['cpu_tokens_per_s']:>9.0f} {ratio:>8s} {r['peak_rss_mb']:>11.0f} "
              f"{r['peak_rss_mb'] - r['rss_after_setup_mb']:>+9.0f}")
    s0 = next((r for r in rows if r["kind"] == "stage0"), None)
    if plain and s0:
        print(f"  throughput ratio stage 0 / plain trunk = {s0['cpu_tokens_per_s'] / plain['cpu_tokens_per_s']:.3f} "
              f"by CPU time, {s0['tokens_per_s'] / plain['tokens_per_s']:.3f} by wall time "
              f"(goal >= 0.9; both train the full trunk on the same batches)")
    print("  (CPU time = this process's CPU seconds per update: with 1 thread it is the wall time an idle core "
          "would give, and it does not move with the load other processes put on the machine)")
    new, old = (next((r for r in rows if r["kind"] == k), None) for k in ("stage2", "stage2-old"))
    if new and old:
        sps_new, sps_old = new["B"] / new["cpu_s_per_step"], old["B"] / old["cpu_s_per_step"]
        print(f"  stage II samples per CPU-second: new recipe {sps_new:.2f}, old {sps_old:.2f} (new/old "
              f"{sps_new / sps_old:.2f}); flow-matching draws per CPU-second: new {sps_new * new['K']:.1f}, "
              f"old {sps_old * old['K']:.1f} (new/old {sps_new * new['K'] / (sps_old * old['K']):.1f})")
    if new and any(r["kind"] in PROFILE or r["kind"] == "collate" for r in rows):
        full = new["cpu_s_per_step"]
        print(f"  where one Stage-II update's {full:.3f} CPU-s go (saving when the piece is removed):")
        rest = full
        for r in rows:
            if r["kind"] in PROFILE or r["kind"] == "collate":
                cost = r["cpu_s_per_step"] if r["kind"] == "collate" else full - r["cpu_s_per_step"]
                rest -= cost
                name = PROFILE_PIECES.get(r["kind"], "sampler + collation").replace("K-1", str(new["K"] - 1))
                print(f"    {name:40s} {cost:>7.3f} CPU-s  ({100 * cost / full:4.1f}%)")
        print(f"    {'trunk fwd+bwd, slots, action head, optim':40s} {rest:>7.3f} CPU-s  ({100 * rest / full:4.1f}%)")
    for k in ("stage0", "stage2"):
        f32, b16 = (next((r for r in rows if r["kind"] == kk), None) for kk in (k, k + "-bf16"))
        if f32 and b16:
            print(f"  {k}: fp32 / bf16 autocast = {f32['cpu_s_per_step'] / b16['cpu_s_per_step']:.2f}x by CPU time, "
                  f"{f32['s_per_step'] / b16['s_per_step']:.2f}x by wall time (same batches, one process each)")
    peak = max(r["peak_rss_mb"] for r in rows)
    print(f"  peak memory of any row: {peak / 1024:.2f} GB (goal: lite training under ~6 GB)")


if __name__ == "__main__":
    main()
