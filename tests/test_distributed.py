"""The training loop under torchrun: 2 CPU processes (gloo) for a few `debug` steps, with DDP and with
the FSDP2 path the `paper` preset uses (Stage 0, and Stage II with its LoRA merge of the gathered state);
both ranks must end with identical weights.

This file is also the worker that torchrun launches (`python -m torch.distributed.run ... this_file`).
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

STEPS = 3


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


def _launch(cache, out, strategy, stage):
    port = _free_port()  # other test runs may share this machine
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(port), __file__, "--worker", str(cache), str(out), strategy, str(stage)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return [torch.load(out / f"rank{i}.pt") for i in range(2)]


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


if __name__ == "__main__" and "--worker" in sys.argv:
    i = sys.argv.index("--worker")
    _worker(*sys.argv[i + 1:i + 4], int(sys.argv[i + 4]))
