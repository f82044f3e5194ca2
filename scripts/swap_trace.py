"""Study: does the trained policy route target selection through the address? (the swap ordering, issue 11)

For each (task, init state) pair of A2's swap test, roll the policy out 48 steps four times from the same seed:
unswapped, with the target's and the partner's cached addresses exchanged (`address`: the kit's A2, the paper's
intervention), with the content-side identity exchanged instead (`content`: the label embedding l_k and the
kit's "named by the instruction" flag in raw_k^t, in every frame the policy reads; features, pose and shape stay
with the physical object), and with both (`address+content`: a full identity swap, the cosine a policy gets when
it re-targets completely). Per rollout it records A2's cosine and mean residual (`metrics.swap_cosine`) and the
mass that role query r0 (the target role) puts on the target slot and on the partner slot, averaged over the
rollout's queries.

    python scripts/swap_trace.py data/checkpoints/regen/lite_V0_stage2_x5 [...] --tasks 0,...,9 --inits 0
        --out data/results/studies/swap_trace_regen.csv

Rows append (`results.append_rows`); a (task, init) the file already holds for the same weights is skipped. Cost:
~13 s per pair (4 rollouts of 48 steps) on one core (measured 2026-12-24, beside a two-worker evaluation).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

COLUMNS = ["checkpoint", "variant", "weights_sha256", "task", "init_state", "seed", "target_name", "partner_name",
           "condition", "cosine", "residual_cm", "r0_target", "r0_partner", "queries"]
CONDITIONS = ("none", "address", "content", "address+content")


def swap_content(policy, i: int, j: int) -> None:
    """Exchange slots i and j's label embedding and 'named' flag in the perception and in every cached frame."""
    from oawam_lite.perception import FLAGS, raw_slot_layout

    per = policy.perception
    per.named[i], per.named[j] = per.named[j], per.named[i]
    per.label[[i, j]] = per.label[[j, i]]
    lay = raw_slot_layout(policy.cfg)
    named = lay["flags"].start + FLAGS.index("named")
    for frame in policy._frame_cache.values():
        raw = frame["raw"]
        for part in (lay["label"], slice(named, named + 1)):
            raw[[i, j], part] = raw[[j, i], part]


def r0_mass(records: list[dict], i: int, j: int) -> tuple[float, float, int]:
    a = np.stack([r["alpha"][0] for r in records if "alpha" in r])  # (queries, S): role r0 = the target role
    return float(a[:, i].mean()), float(a[:, j].mean()), len(a)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--tasks", default="0,1,2,3,4,5,6,7,8,9")
    ap.add_argument("--inits", default="0")
    ap.add_argument("--horizon", type=int, default=48)
    ap.add_argument("--out", default="data/results/studies/swap_trace_regen.csv")
    args = ap.parse_args()
    import torch

    from oawam_lite import evaluate as E
    from oawam_lite.checkpoint import read_meta
    from oawam_lite.metrics import swap_cosine
    from oawam_lite.results import _done_keys, append_rows

    torch.set_num_threads(1)
    out = Path(args.out)
    tasks = [int(t) for t in args.tasks.split(",")]
    inits = [int(e) for e in args.inits.split(",")]
    for ck in args.checkpoints:
        policy = E._policy_for(ck)
        if not policy.cfg.use_slots:
            raise SystemExit(f"{ck}: the holistic variant has no addresses to swap")
        sha = read_meta(ck)["weights_sha256"]
        done = _done_keys(out, sha, COLUMNS, ("task", "init_state"))
        for task in tasks:
            todo = [e for e in inits if (str(task), str(e)) not in done]
            if not todo:
                continue
            env = E._make_env("libero_object", task, policy.cfg, "none", 0, 0)
            try:
                for e in todo:
                    t0 = time.time()
                    s = E.episode_seed(0, "libero_object", task, "swap", 0, e)
                    base = E.run_episode(env, policy, "libero_object", task, e, s, args.horizon, track_ee=True,
                                         stop_on_success=False)
                    names = list(policy.perception.slot_names)
                    i, j = int(policy.perception.role_target[0]), policy.swap_partner(s)
                    if j < 1:
                        continue
                    poses = base["obs0"]["object_poses"]
                    rows = []
                    for cond in CONDITIONS:
                        def intervene(p, _obs, cond=cond, i=i, j=j):
                            if "address" in cond:
                                p.swap_addresses(i, j)
                            if "content" in cond:
                                swap_content(p, i, j)
                            return cond
                        roll = base if cond == "none" else E.run_episode(
                            env, policy, "libero_object", task, e, s, args.horizon, track_ee=True,
                            stop_on_success=False, intervene=intervene)
                        cos, rn, _ = swap_cosine(base["ee"], roll["ee"], poses[names[i]][:3], poses[names[j]][:3])
                        mi, mj, q = r0_mass(policy.records, i, j)
                        rows.append(dict(checkpoint=ck, variant=policy.variant, weights_sha256=sha, task=task,
                                         init_state=e, seed=s, target_name=names[i], partner_name=names[j],
                                         condition=cond, cosine=round(cos, 4), residual_cm=round(100 * rn, 3),
                                         r0_target=round(mi, 4), r0_partner=round(mj, 4), queries=q))
                    append_rows(out, rows, COLUMNS)
                    print(f"[swap-trace] {policy.variant} task {task} init {e}: " + "; ".join(
                        f"{r['condition']} cos {r['cosine']:+.2f} res {r['residual_cm']:.1f} cm r0 on partner "
                        f"{r['r0_partner']:.2f}" for r in rows[1:]) + f" ({time.time() - t0:.0f} s)", flush=True)
            finally:
                env.close()


if __name__ == "__main__":
    main()
