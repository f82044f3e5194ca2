"""Per-module parameter accounting (paper App. D "Per-module parameter accounting"; App. G LoRA route).

`module_counts(model)` counts each module of an `OAWAM`; `lora_count(cfg)` counts the LoRA parameters
`peft` adds to the trunk's seven projections (q, k, v, o, gate, up, down; r = cfg.lora_r, alpha =
cfg.lora_alpha); `parameter_table(cfg)` puts the measured numbers next to the paper's
(`data/paper_tables/parameters.csv`, labelled as the paper's). The `paper` preset is built on the
meta device, so nothing is allocated: `parameter_table(get_config('paper'))` runs in seconds.
"""

from __future__ import annotations

import pandas as pd
import torch
import torch.nn as nn

from .config import Config
from .paths import paper_tables_dir

LORA_TARGETS = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]


def n_params(module: nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def build_meta(cfg: Config):
    """The OAWAM of `cfg` on the meta device (shapes only, no memory)."""
    from .model import OAWAM

    with torch.device("meta"):
        return OAWAM(cfg)


def add_lora(model, cfg: Config, adapter_name: str = "default"):
    """Inject LoRA (r, alpha, dropout of `cfg`) into the trunk's seven projections with `peft`, in place.
    Returns the model; the LoRA weights are the parameters whose name contains 'lora_'."""
    from peft import LoraConfig, inject_adapter_in_model

    lc = LoraConfig(r=cfg.lora_r, lora_alpha=cfg.lora_alpha, lora_dropout=cfg.lora_dropout,
                    target_modules=LORA_TARGETS, bias="none")
    model.trunk = inject_adapter_in_model(lc, model.trunk, adapter_name=adapter_name)
    return model


def lora_count(cfg: Config) -> int:
    """LoRA parameters on a meta-device copy of the trunk of `cfg`."""
    from .trunk import Trunk
    from .vocab import vocab_layout

    with torch.device("meta"):
        holder = nn.Module()
        holder.trunk = Trunk(cfg, vocab_layout(cfg).size)
        add_lora(holder, cfg)
    return sum(p.numel() for n, p in holder.named_parameters() if "lora_" in n)


def module_counts(model, cfg: Config | None = None) -> dict[str, int]:
    """Parameters per module of an OAWAM (LoRA from `lora_count(cfg)` when cfg is given)."""
    s = model.slots
    geo = n_params(model.trunk.geo_bias)
    out = {
        "trunk": n_params(model.trunk) - geo + n_params(model.lm_head),  # embed + 32 blocks + norm + lm_head
        "slot_adapter": n_params(s.adapter) if s is not None else 0,
        "f_addr_f_cnt": n_params(s.f_addr) + n_params(s.f_cnt) if s is not None else 0,
        "role_embedding": n_params(s.role) if s is not None else 0,
        "world_head": n_params(model.world_head),
        "action_head": n_params(model.action_head),
        "role_attention": n_params(model.role_attn),
        "se3_bias": geo,
    }
    if cfg is not None:
        out["lora"] = lora_count(cfg)
    return out


# rows of data/paper_tables/parameters.csv -> the measured key(s) they correspond to
_ROWS = {
    "Chameleon-7B trunk": ["trunk"],
    "slot adapter": ["slot_adapter"],
    "f_addr + f_cnt": ["f_addr_f_cnt"],
    "world head": ["world_head"],
    "flow-matching action head": ["action_head"],
    "optional role attention": ["role_attention"],
    "LoRA": ["lora"],
    "auxiliary VQ head": [],
    "OA mask + reset hook": [],
    "Stage II trainable total": ["slot_adapter", "f_addr_f_cnt", "role_embedding", "world_head", "action_head",
                                 "role_attention", "se3_bias", "lora"],
}


def parameter_table(cfg: Config) -> pd.DataFrame:
    """Measured parameters (millions) of `cfg` next to the paper's table (column `paper_M`, the paper's)."""
    path = paper_tables_dir() / "parameters.csv"
    if not path.exists():
        raise FileNotFoundError(f"parameter_table: paper table missing: {path}")
    paper = pd.read_csv(path)
    counts = module_counts(build_meta(cfg), cfg)
    rows = []
    for _, r in paper.iterrows():
        keys = next((v for k, v in _ROWS.items() if str(r["module"]).startswith(k)), None)
        if keys is None:
            raise ValueError(f"parameter_table: no measured counterpart for paper row '{r['module']}' in {path}")
        rows.append({"module": r["module"], "measured_M": round(sum(counts[k] for k in keys) / 1e6, 3),
                     "paper_M": r["params_millions"], "trained_at": r["trained_at"]})
    rows.insert(-1, {"module": "SE(3) geometry bias (App. C, 'about 2K per layer'; not in the paper's table)",
                     "measured_M": round(counts["se3_bias"] / 1e6, 3), "paper_M": float("nan"), "trained_at": ""})
    df = pd.DataFrame(rows)
    df.attrs["source"] = f"measured on preset '{cfg.name}' (meta device); paper_M: the paper's table ({path.name})"
    return df
