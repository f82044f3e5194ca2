"""Distributed helpers of the training loop (`oawam_lite.train`): torchrun's environment and the process
group (`setup_distributed`: NCCL on GPU, gloo on CPU), wrapping the model for DDP or FSDP2 (`wrap`),
gathering full (unsharded) state dicts of the model and optimizer for rank 0 to save (`full_state`,
`optim_state`; `load_optim_state` for resume), and all-reducing / gathering what the ranks log
(`allreduce_mean`, `gather_objects`). With one process (`Dist.world == 1`, strategy "single") every
helper is a pass-through and nothing here touches `torch.distributed`.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import torch
import torch.nn as nn

from .config import Config


@dataclasses.dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device("cpu"))
    strategy: str = "single"  # "single", "ddp" or "fsdp"

    @property
    def main(self) -> bool:
        return self.rank == 0


def launched_rank() -> int:
    """This process's rank as torchrun set it (`RANK`; 0 in a plain process), readable before any process group."""
    return int(os.environ.get("RANK", "0"))


def setup_distributed(cfg: Config, strategy: str | None = None) -> Dist:
    """Read torchrun's environment; init the process group (NCCL on GPU, gloo on CPU) if world > 1."""
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = launched_rank(), int(os.environ.get("LOCAL_RANK", "0"))
    cuda = torch.cuda.is_available()
    device = torch.device(f"cuda:{local}" if cuda else "cpu")
    if cuda:
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if cuda else "gloo")
    if strategy is None:
        strategy = "single" if world == 1 else ("fsdp" if cfg.name == "paper" else "ddp")
    if strategy not in ("single", "ddp", "fsdp"):
        # imported here, only when needed: train imports this module (and under `python -m oawam_lite.train`
        # an import at the top of this function would load train.py a second time on every run)
        from .train import TrainError

        raise TrainError(f"strategy must be 'single', 'ddp' or 'fsdp', got {strategy!r}")
    return Dist(rank, world, local, device, strategy)


def teardown() -> None:
    """Destroy the process group if one was initialised (end of a torchrun process)."""
    import torch.distributed as dist

    if dist.is_initialized():
        dist.destroy_process_group()


# ---------------------------------------------------------------------------------------------------
# the model under DDP / FSDP2
# ---------------------------------------------------------------------------------------------------
def unwrap(model: nn.Module) -> nn.Module:
    """The plain model inside a DDP wrapper (FSDP2 shards in place, so its model is the model itself)."""
    return model.module if hasattr(model, "module") and isinstance(model.module, nn.Module) else model


def wrap(model: nn.Module, d: Dist) -> nn.Module:
    """DDP, or FSDP2 (one unit per trunk decoder block, then the root; bf16 compute on GPU), or as is."""
    if d.strategy == "ddp":
        from torch.nn.parallel import DistributedDataParallel as DDP

        # find_unused_parameters: a stage's groups may hold parameters a batch does not reach
        # (e.g. role_attn when the variant has no role loss), which plain DDP would wait for forever.
        return DDP(model, device_ids=[d.local_rank] if d.device.type == "cuda" else None,
                   find_unused_parameters=True)
    if d.strategy == "fsdp":
        from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

        mp = (MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32)
              if d.device.type == "cuda" else MixedPrecisionPolicy())
        layers = getattr(model.trunk, "layers", [])
        for layer in layers:  # one FSDP unit per decoder block (the paper's 32 blocks), then the root
            fully_shard(layer, mp_policy=mp)
        fully_shard(model, mp_policy=mp)
        return model
    return model


# ---------------------------------------------------------------------------------------------------
# full state for saving (collective under FSDP: every rank must call these)
# ---------------------------------------------------------------------------------------------------
def full_tensor(t: torch.Tensor) -> torch.Tensor:
    """A DTensor (FSDP shard) -> the full tensor; plain tensors pass through."""
    return t.full_tensor() if hasattr(t, "full_tensor") else t


def full_state(model: nn.Module, d: Dist) -> dict[str, torch.Tensor]:
    """The full (unsharded) state dict on CPU; under FSDP gathered from all ranks (only rank 0 gets it)."""
    if d.strategy == "fsdp":
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

        return get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    return {k: v.detach().cpu() for k, v in unwrap(model).state_dict().items()}


def optim_state(opt: torch.optim.Optimizer, model: nn.Module, d: Dist) -> dict:
    """The optimizer's state dict; under FSDP the full one, gathered from all ranks."""
    if d.strategy == "fsdp":
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_optimizer_state_dict

        return get_optimizer_state_dict(model, opt, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    return opt.state_dict()


def load_optim_state(opt: torch.optim.Optimizer, model: nn.Module, state: dict, d: Dist) -> None:
    """Load what `optim_state` saved; under FSDP each rank keeps its shard of the full state."""
    if d.strategy == "fsdp":
        from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

        set_optimizer_state_dict(model, opt, state, options=StateDictOptions(full_state_dict=True))
    else:
        opt.load_state_dict(state)


# ---------------------------------------------------------------------------------------------------
# logged values across ranks
# ---------------------------------------------------------------------------------------------------
def allreduce_mean(values: dict[str, float], d: Dist) -> dict[str, float]:
    """The mean over ranks of each value (one all-reduce for all of them)."""
    if d.world == 1:
        return values
    import torch.distributed as dist

    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=d.device)
    dist.all_reduce(t)
    return {k: float(v) / d.world for k, v in zip(keys, t.tolist(), strict=True)}


def gather_objects(obj: Any, d: Dist) -> list:
    """`obj` of every rank, in rank order, on every rank (`[obj]` with one process)."""
    if d.world == 1:
        return [obj]
    import torch.distributed as dist

    gathered: list = [None] * d.world
    dist.all_gather_object(gathered, obj)
    return gathered


def rank_share(n: int) -> int:
    """This process's share of a count given for all ranks together (`cfg.compose_samples`): n / world size under
    torchrun (train() checks that it divides), n itself in a single process."""
    import torch.distributed as dist

    return n // dist.get_world_size() if dist.is_available() and dist.is_initialized() else n


def barrier(d: Dist) -> None:
    """Wait for every rank (nothing with one process)."""
    if d.world > 1:
        import torch.distributed as dist

        dist.barrier()
