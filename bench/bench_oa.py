"""Cost of object-addressable attention (paper §3.3, App. C: "contributes negligibly to runtime").

Times forward + backward of the `lite` trunk with OA (key mask + address reset + the App. C block mask)
against the same trunk without (no key mask, no reset, plain causal mask), in one run, interleaved,
and prints the ratio (goal <= 1.10). A third line adds the optional SE(3) bias. Prints; never asserts.

    .venv/bin/python bench/bench_oa.py [--preset lite] [--batch 4] [--reps 7] [--threads 1]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import torch

from oawam_lite.config import get_config
from oawam_lite.sequence import build_sequence
from oawam_lite.trunk import Trunk, relative_se3
from oawam_lite.vocab import TokenType, vocab_layout


def make_inputs(cfg, B: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    vl = vocab_layout(cfg)
    T, S = cfg.history, cfg.n_slots
    valid = torch.ones(B, S, dtype=torch.bool)
    valid[:, S // 2:] = False
    valid[:, 0] = True
    seq = build_sequence(cfg, vl.text_start + torch.randint(0, vl.n_text, (B, cfg.text_max_len), generator=g),
                         torch.rand(B, 7, generator=g) * 2 - 1, torch.randint(0, vl.n_codes, (B, T, cfg.n_codes), generator=g),
                         torch.rand(B, T - 1, 7, generator=g) * 2 - 1, slot_valid=valid)
    L = seq["input_ids"].shape[1]
    pose = torch.randn(B, T, S, 9, generator=g)
    return dict(seq, x=torch.randn(B, L, cfg.hidden, generator=g), slot=seq["token_type"] == TokenType.SLOT,
                addr=torch.randn(B, L, cfg.addr_dim, generator=g), geo=relative_se3(pose),
                causal=torch.tril(torch.ones(L, L, dtype=torch.bool))[None].expand(B, L, L).contiguous())


def step(trunk: Trunk, d: dict, oa: bool) -> None:
    x = d["x"].clone().requires_grad_(True)
    if oa:
        h = trunk(x, d["position_ids"], d["attn_mask"], d["slot"], d["addr"], d["geo"] if trunk.cfg.se3_bias else None)
    else:
        h = trunk(x, d["position_ids"], d["causal"])
    h.pow(2).mean().backward()


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="lite")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--reps", type=int, default=7)
    p.add_argument("--threads", type=int, default=1)
    a, _ = p.parse_known_args(argv)  # known only: `oawam bench oa` runs this file with the CLI's argv
    torch.set_num_threads(a.threads)
    base = get_config(a.preset)
    torch.manual_seed(0)
    cfgs = {"plain": dataclasses.replace(base, key_mask=False, reset_hook=False, se3_bias=False),
            "oa": dataclasses.replace(base, key_mask=True, reset_hook=True, se3_bias=False),
            "oa+se3": dataclasses.replace(base, key_mask=True, reset_hook=True, se3_bias=True)}
    V = vocab_layout(base).size
    trunks = {k: Trunk(c, V) for k, c in cfgs.items()}
    sd = trunks["plain"].state_dict()
    for k in ("oa", "oa+se3"):
        trunks[k].load_state_dict(sd, strict=False)  # same weights
    d = make_inputs(base, a.batch)
    times: dict[str, list[float]] = {k: [] for k in trunks}
    for r in range(a.reps + 1):  # interleaved; the first round is warm-up
        for k, t in trunks.items():
            t0 = time.perf_counter()
            step(t, d, oa=k != "plain")
            if r:
                times[k].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    L = d["input_ids"].shape[1]
    print(f"bench_oa: preset={base.name} B={a.batch} L={L} D={base.hidden} layers={base.n_layers} "
          f"threads={a.threads} reps={a.reps} (median fwd+bwd, seconds)")
    print(f"  without OA (causal mask, no key mask, no reset): {med['plain']:.4f}")
    print(f"  with OA (key mask + reset + block mask):         {med['oa']:.4f}")
    print(f"  with OA + SE(3) bias:                            {med['oa+se3']:.4f}")
    print(f"  ratio OA / without = {med['oa'] / med['plain']:.3f} (goal <= 1.10); "
          f"OA+SE(3) / without = {med['oa+se3'] / med['plain']:.3f}")


if __name__ == "__main__":
    main()
