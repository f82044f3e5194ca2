"""The training loop under torchrun: 2 CPU processes (gloo) for a few `debug` steps, with DDP and with
the FSDP2 path the `paper` preset uses (Stage 0, and Stage II with its LoRA merge of the gathered state);
both ranks must end with identical weights. The global batch is split among the ranks, and the whole plan
(`train-all`) runs under torchrun.

This file is also the worker that torchrun launches (`python -m torch.distributed.run ... this_file`).
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

STEPS = 3


def _plan_worker(cache: str, out: str) -> None:
    """Both ranks run the whole plan of one variant (`oawam train-all` under torchrun): Stage 0 -> I -> II x 2."""
    from oawam_lite.dataset import SampleDataset
    from oawam_lite.plan import train_all

    torch.set_num_threads(1)
    train_all("debug", variants=("V1",), root=Path(out), dataset_fn=lambda c: SampleDataset(c, "train", cache=Path(cache)),
              steps=(2, 2, 2), stage2_cycles=2)


def _worker(cache: str, out: str, strategy: str, stage: int) -> None:
    import torch.distributed as dist

    from oawam_lite.config import get_config
    from oawam_lite.dataset import SampleDataset
    from oawam_lite.model import OAWAM
    from oawam_lite.train import train

    torch.set_num_threads(1)
    cfg = get_config("debug", stage=stage)
    held = {}

    def build(c):  # keep a handle on this rank's model to compare the ranks afterwards
        held["m"] = OAWAM(c)
        return held["m"]

    ds = SampleDataset(cfg, "train", cache=Path(cache))
    train(cfg, steps=STEPS, out_dir=Path(out) / "ckpt", dataset=ds, progress=False, strategy=strategy, model_fn=build)
    sd = {k: (v.full_tensor() if hasattr(v, "full_tensor") else v).detach().cpu()
          for k, v in held["m"].state_dict().items()}
    torch.save(sd, Path(out) / f"rank{dist.get_rank()}.pt")
    dist.barrier()
    dist.destroy_process_group()


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    from test_train import fake_cache

    from oawam_lite.config import get_config

    return fake_cache(get_config("debug"), tmp_path_factory.mktemp("cache"))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_two_ranks(*args: str) -> subprocess.CompletedProcess:
    port = _free_port()  # other test runs may share this machine
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(port), __file__, *args]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


def _launch(cache, out, strategy, stage):
    _run_two_ranks("--worker", str(cache), str(out), strategy, str(stage))
    return [torch.load(out / f"rank{i}.pt") for i in range(2)]


def test_ranks_split_the_global_batch_one_process_would_train_on():
    """batch_size is the global batch (the paper's App. G): N ranks take disjoint slices of the draw one process
    makes from the same seeded sampler, across epoch ends too."""
    from oawam_lite.distributed import Dist
    from oawam_lite.train import IndexSampler, rank_batch

    one, ranks = IndexSampler(50, seed=3), [IndexSampler(50, seed=3) for _ in range(2)]
    for _ in range(7):  # 7 x 16 > 2 epochs of 50
        full = rank_batch(one, 16, Dist())
        parts = [rank_batch(s, 16, Dist(rank=r, world=2)) for r, s in enumerate(ranks)]
        assert len(full) == 16 and [len(q) for q in parts] == [8, 8]
        # disjoint positions of the one draw (an index value may repeat where a batch spans two epochs)
        assert parts == [full[0::2], full[1::2]]


def test_a_global_count_that_does_not_divide_among_the_ranks_is_refused(cache, tmp_path, monkeypatch):
    import oawam_lite.train as T
    from oawam_lite.config import get_config
    from oawam_lite.dataset import SampleDataset

    monkeypatch.setattr(T, "setup_distributed", lambda cfg, strategy=None: T.Dist(world=2, strategy="ddp"))
    ds = SampleDataset(get_config("debug"), "train", cache=Path(cache))
    for field, value in (("batch_size", 5), ("compose_samples", 3)):
        cfg = get_config("debug", stage=2, **{field: value})
        with pytest.raises(T.TrainError, match=f"{field} = {value} is the count for all 2 ranks"):
            T.train(cfg, steps=1, out_dir=tmp_path / field, dataset=ds, progress=False)
        assert not (tmp_path / field).exists()  # refused before anything was written


def test_train_all_under_torchrun_runs_the_whole_plan_once(cache, tmp_path):
    """`torchrun --nproc_per_node 2 -m oawam_lite.cli train-all`: both ranks walk the plan together (each stage
    ends on a barrier, so both see the same finished folders), rank 0 alone writes and prints."""
    from oawam_lite import checkpoint as ckpt

    r = _run_two_ranks("--plan", str(cache), str(tmp_path))
    for run in ("debug_V0_stage0", "debug_V1_stage1", "debug_V1_stage2", "debug_V1_stage2_x2"):
        m = ckpt.read_meta(tmp_path / run)
        assert m["complete"] and m["world_size"] == 2 and m["batch_size_per_rank"] == 2, run
    assert ckpt.read_meta(tmp_path / "debug_V1_stage2_x2")["init"]["path"].endswith("debug_V1_stage2")
    assert r.stdout.count("[train-all] plan:") == 1 and r.stdout.count("[train-all] done") == 1


@pytest.mark.parametrize("strategy,stage", [("ddp", 2), ("fsdp", 0), ("fsdp", 2)])
def test_two_cpu_ranks_end_with_identical_weights(cache, tmp_path, strategy, stage):
    from oawam_lite import checkpoint as ckpt

    r0, r1 = _launch(cache, tmp_path, strategy, stage)
    assert r0.keys() == r1.keys()
    for k in r0:
        assert torch.equal(r0[k], r1[k]), k
    meta = ckpt.read_meta(tmp_path / "ckpt")
    assert meta["world_size"] == 2 and meta["strategy"] == strategy and meta["step"] == STEPS
    live = ckpt.load_train_state(tmp_path / "ckpt")["model"]  # what rank 0 saved is what both ranks hold
    assert all(torch.equal(live[k], r0[k]) for k in r0)
    if stage == 2:  # the policy: the EMA with LoRA merged in (under FSDP from the gathered state), plain keys
        policy, _ = ckpt.load_weights(tmp_path / "ckpt")
        assert not any("lora_" in k or "base_layer" in k for k in policy)
    torch.manual_seed(0 + stage)  # and the weights did train (the loop's initial-weight seed)
    from oawam_lite.config import get_config
    from oawam_lite.model import OAWAM

    init = OAWAM(get_config("debug", stage=stage)).state_dict()
    moved = [k for k in init if k in r0 and not torch.equal(init[k], r0[k])]
    assert moved, "no weight changed"


if __name__ == "__main__" and "--plan" in sys.argv:
    i = sys.argv.index("--plan")
    _plan_worker(*sys.argv[i + 1:i + 3])
elif __name__ == "__main__" and "--worker" in sys.argv:
    i = sys.argv.index("--worker")
    _worker(*sys.argv[i + 1:i + 4], int(sys.argv[i + 4]))
