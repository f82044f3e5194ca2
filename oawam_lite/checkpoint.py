"""Checkpoints of the three training stages (paper App. G: ckpt-stage0 -> Stage I -> Stage II).

A checkpoint is a folder::

    <out_dir>/
      model.safetensors   the policy's weights (Stage II: the EMA weights, LoRA merged), fp32 or fp16
      meta.json           preset, variant, stage, step, data statistics, config, git commit, sha256 of
                          the weights, tensor shapes
      train_state.pt      what exact resume needs: the live (un-merged) trainable state, optimizer,
                          EMA shadow, RNG and sampler states (not needed to run the policy; not shipped)
      train_log.csv       one row per step with every named loss (`RunLog`, written by `oawam_lite.train`;
                          `read_log` reads it)

Every file is written to a temporary name in the same folder and then renamed
(`os.replace` is atomic on POSIX), so an existing checkpoint is never
overwritten by a half-written file. `meta.json` is renamed last and carries the
sha256 of `model.safetensors`, so a crash between the two renames, a truncated
file or a flipped bit are all caught on load with a message naming the file.

Loading refuses a checkpoint whose preset or tensor shapes do not match the
model it is loaded into, and says which (`CheckpointError`, a `ValueError`, so
the CLI prints it as one line). `load_model` rebuilds the config from the
checkpoint's own `meta.json` (`config_from_meta`), not from today's preset, so a
switch that changes no tensor shape (key_mask, reset_hook, head_pool,
euler_steps, ...) keeps the value the checkpoint was trained with; where that
differs from today's preset + variant it warns (`ConfigDriftWarning`).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import subprocess
import time
import warnings
from pathlib import Path
from typing import Any

import torch

from .util import atomic_write  # noqa: F401  (re-exported: callers and tests use checkpoint.atomic_write)

WEIGHTS = "model.safetensors"
META = "meta.json"
STATE = "train_state.pt"
LOG = "train_log.csv"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that is missing, corrupted, or does not fit the model / config / dataset."""


class ConfigDriftWarning(UserWarning):
    """A checkpoint's recorded config differs from today's preset + variant where it matters at inference."""


# ---------------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------------
def git_commit(repo: Path | None = None) -> dict:
    """The repository's HEAD commit and whether the work tree had uncommitted changes."""
    repo = repo or Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True,
                                timeout=10).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo,
                                    capture_output=True, text=True, timeout=10).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit or None, "dirty": dirty}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def jsonable(x: Any) -> Any:
    """Numbers, tensors, arrays, tuples and dataclasses -> plain JSON values (lists, floats, dicts)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return jsonable(dataclasses.asdict(x))
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().tolist()
    if hasattr(x, "tolist") and not isinstance(x, (str, bytes)):  # numpy arrays and scalars
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    return x


def resolve(path: Path | str, need_weights: bool = True) -> Path:
    """A checkpoint folder, or any file inside it -> the folder; clear error if it is not there.

    need_weights=False accepts a folder with meta.json only (the shipped earlier stages keep meta and log).
    """
    p = Path(path)
    if p.is_file():
        p = p.parent
    if not p.is_dir():
        raise FileNotFoundError(f"checkpoint '{path}' does not exist")
    missing = [n for n in ((WEIGHTS, META) if need_weights else (META,)) if not (p / n).is_file()]
    if missing:
        raise FileNotFoundError(f"checkpoint folder '{p}' is incomplete: missing {missing}")
    return p


# ---------------------------------------------------------------------------------------------------
# save
# ---------------------------------------------------------------------------------------------------
def save(out_dir: Path | str, state_dict: dict[str, torch.Tensor], meta: dict, train_state: dict | None = None,
         half: bool = False) -> Path:
    """Write weights (+ optional resume state) and meta.json into `out_dir`; returns the folder.

    `half=True` stores floating tensors as fp16 (shipping size); loading casts back to the model's dtype.
    Order: weights, train state, then meta (which names the weights' sha256) -- each atomically.
    """
    from safetensors.torch import save_file

    out_dir = Path(out_dir)
    tensors = {}
    for k, v in state_dict.items():
        v = v.detach().to("cpu")
        if half and v.is_floating_point():
            v = v.to(torch.float16)
        tensors[k] = v.contiguous().clone()  # clone: safetensors refuses tensors that share memory
    atomic_write(out_dir / WEIGHTS, lambda tmp: save_file(tensors, str(tmp)))
    if train_state is not None:
        atomic_write(out_dir / STATE, lambda tmp: torch.save(train_state, tmp))
    full_meta = {
        "format_version": FORMAT_VERSION,
        **jsonable(meta),
        "dtype": "float16" if half else "float32",
        "shapes": {k: list(v.shape) for k, v in tensors.items()},
        "weights_sha256": _sha256(out_dir / WEIGHTS),
        "has_train_state": train_state is not None,
        "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    full_meta.setdefault("git", git_commit())
    text = json.dumps(full_meta, indent=1, sort_keys=False)
    atomic_write(out_dir / META, lambda tmp: tmp.write_text(text))
    return out_dir


# ---------------------------------------------------------------------------------------------------
# load
# ---------------------------------------------------------------------------------------------------
def read_meta(path: Path | str) -> dict:
    """meta.json of a checkpoint; a corrupted JSON raises CheckpointError naming the file."""
    p = resolve(path, need_weights=False) / META
    try:
        meta = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint meta '{p}' is corrupted (not valid JSON: {e})") from None
    for key in ("preset", "variant", "stage", "step", "shapes"):
        if key not in meta:
            raise CheckpointError(f"checkpoint meta '{p}' lacks the key '{key}'")
    return meta


# Fields that act only at inference and that a shipped checkpoint may change after training, weights untouched.
INFERENCE_FIELDS = frozenset({"flow_noise"})


def set_inference(path: Path | str, why: str, **fields) -> dict:
    """Record a new value of an inference-only field (`INFERENCE_FIELDS`) in a checkpoint's meta.json.

    The weights and their sha256 stay as they are; meta['config'][field] takes the new value and
    meta['inference_changes'] gets one entry per call (field, old value, new value, why, when), so a row run
    before the change can be told from one run after it. `why` must say why (it is shipped). Returns the new meta.
    """
    from .config import BEFORE_FIELD_EXISTED, get_config

    bad = sorted(set(fields) - INFERENCE_FIELDS)
    if bad or not fields:
        raise ValueError(f"set_inference changes only the inference fields {sorted(INFERENCE_FIELDS)}, got "
                         f"{bad or 'none'}")
    if not str(why).strip():
        raise ValueError("set_inference needs a reason (why=...): it is written into meta.json")
    folder = resolve(path, need_weights=False)
    meta = read_meta(folder)
    stored = meta.get("config")
    if not isinstance(stored, dict):
        raise CheckpointError(f"checkpoint '{folder}' records no config in meta.json: nothing to change")
    for k, v in fields.items():
        get_config(meta["preset"], **{k: v})  # validates the value (ValueError naming the field)
    changes = list(meta.get("inference_changes") or [])
    for k, v in fields.items():
        old = stored.get(k, BEFORE_FIELD_EXISTED.get(k))
        stored[k] = v
        changes.append({"field": k, "old": old, "new": v, "why": str(why),
                        "at": time.strftime("%Y-%m-%dT%H:%M:%S")})
    meta["inference_changes"] = changes  # meta["config"] is `stored`, changed in place
    text = json.dumps(meta, indent=1, sort_keys=False)
    atomic_write(folder / META, lambda tmp: tmp.write_text(text))
    return meta


def load_weights(path: Path | str, verify: bool = True) -> tuple[dict[str, torch.Tensor], dict]:
    """(state_dict, meta) of a checkpoint. `verify` checks the sha256 recorded in meta.json."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    folder = resolve(path)
    meta = read_meta(folder)
    wpath = folder / WEIGHTS
    if verify and meta.get("weights_sha256") and _sha256(wpath) != meta["weights_sha256"]:
        raise CheckpointError(f"checkpoint weights '{wpath}' are corrupted or were replaced: sha256 differs "
                              f"from the one recorded in {META}")
    try:
        sd = load_file(str(wpath))
    except (SafetensorError, OSError, RuntimeError, ValueError) as e:
        raise CheckpointError(f"checkpoint weights '{wpath}' cannot be read (corrupted or truncated?): {e}") from None
    return sd, meta


def check_preset(meta: dict, cfg, where: str = "") -> None:
    """Refuse a checkpoint trained with another preset than `cfg.name`."""
    if meta["preset"] != cfg.name:
        raise CheckpointError(f"checkpoint {where}was trained with preset '{meta['preset']}' but the config "
                              f"is preset '{cfg.name}': build the model with get_config('{meta['preset']}')")


# Weights a checkpoint written before they existed may lack; they start at their init (zeros), which is
# what those checkpoints computed: `act_query` (the trainable [ACT_Q] query added to its embedding row).
OPTIONAL_KEYS: tuple[str, ...] = ("act_query",)


def check_shapes(state_dict: dict[str, torch.Tensor], model: torch.nn.Module, where: str = "",
                 allow_missing: tuple[str, ...] = ()) -> None:
    """Refuse weights whose keys or shapes differ from `model`'s, naming the first few that differ.

    `allow_missing`: key substrings that may be absent from the checkpoint (e.g. 'lora_' when a Stage-I
    checkpoint initialises a Stage-II model).
    """
    own = model.state_dict()
    bad = [f"{k}: checkpoint {list(v.shape)} vs model {list(own[k].shape)}"
           for k, v in state_dict.items() if k in own and tuple(v.shape) != tuple(own[k].shape)]
    unexpected = [k for k in state_dict if k not in own]
    allow_missing = tuple(allow_missing) + OPTIONAL_KEYS
    missing = [k for k in own if k not in state_dict and not any(s in k for s in allow_missing)]
    if bad or unexpected or missing:
        parts = []
        if bad:
            parts.append(f"{len(bad)} tensor shape(s) differ, e.g. " + "; ".join(bad[:3]))
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected key(s), e.g. {unexpected[:3]}")
        if missing:
            parts.append(f"{len(missing)} missing key(s), e.g. {missing[:3]}")
        raise CheckpointError(f"checkpoint {where}does not fit the model: " + "; ".join(parts))


def load_into(model: torch.nn.Module, path: Path | str, cfg=None, allow_missing: tuple[str, ...] = (),
              verify: bool = True) -> dict:
    """Load a checkpoint's weights into `model` after the preset and shape checks; returns its meta."""
    sd, meta = load_weights(path, verify=verify)
    where = f"'{resolve(path)}' "
    if cfg is not None:
        check_preset(meta, cfg, where)
    check_shapes(sd, model, where, allow_missing)
    own = model.state_dict()
    sd = {k: v.to(own[k].dtype) for k, v in sd.items()}
    model.load_state_dict(sd, strict=False)  # strictness checked above (allow_missing)
    return meta


def load_train_state(path: Path | str) -> dict:
    """The resume state (optimizer, EMA, RNG, sampler) saved beside the weights."""
    folder = resolve(path)
    p = folder / STATE
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint '{folder}' has no {STATE}: it cannot be resumed exactly "
                                f"(use --init to start a new run from its weights)")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for corrupt pickles / zips
        raise CheckpointError(f"resume state '{p}' cannot be read (corrupted or truncated?): {e}") from None


# ---------------------------------------------------------------------------------------------------
# the run log (train_log.csv)
# ---------------------------------------------------------------------------------------------------
class RunLog:
    """Every named loss per step: rows in memory, streamed as JSON lines to `train_log.csv.partial` while
    training (for `tail -f`), written atomically to `train_log.csv` with each checkpoint."""

    def __init__(self, out_dir: Path, rows: list[dict] | None = None, enabled: bool = True):
        self.out_dir, self.rows, self.enabled = out_dir, list(rows or []), enabled
        self._partial = out_dir / (LOG + ".partial")
        if enabled:
            out_dir.mkdir(parents=True, exist_ok=True)
            self._f = open(self._partial, "w")
            for r in self.rows:
                self._f.write(json.dumps(r) + "\n")

    def add(self, row: dict) -> None:
        self.rows.append(row)
        if self.enabled:
            self._f.write(json.dumps(row) + "\n")
            self._f.flush()

    def columns(self) -> list[str]:
        cols: list[str] = []
        for r in self.rows:
            cols.extend(k for k in r if k not in cols)
        return cols

    def write(self) -> Path:
        cols = self.columns()

        def w(tmp: Path) -> None:
            with open(tmp, "w", newline="") as f:
                wr = csv.DictWriter(f, fieldnames=cols, restval="")
                wr.writeheader()
                wr.writerows(self.rows)

        return atomic_write(self.out_dir / LOG, w)

    def close(self) -> None:
        if self.enabled and not self._f.closed:
            self._f.close()
            self._partial.unlink(missing_ok=True)


def read_log(path: Path | str) -> list[dict]:
    """Rows of a train_log.csv (numbers parsed), for plots and for resuming."""
    p = Path(path)
    p = p / LOG if p.is_dir() else p
    with open(p, newline="") as f:
        rows = list(csv.DictReader(f))

    def num(v: str):
        if v == "":
            return None
        try:
            f = float(v)
        except ValueError:
            return v
        return int(f) if f.is_integer() and "." not in v and "e" not in v.lower() else f

    return [{k: num(v) for k, v in r.items()} for r in rows]


def ckpt_log_rows(out_dir: Path) -> list[dict]:
    """The rows of the checkpoint folder's train_log.csv, or [] if it has none."""
    p = Path(out_dir) / LOG
    return read_log(p) if p.is_file() else []


def stats_close(a: Any, b: Any, atol: float = 1e-6, path: str = "") -> str | None:
    """None if two data-statistics structures agree; else the first key path that differs, e.g.
    ``"action.low[3] (0.1 vs 0.2)"``."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            p = f"{path}.{k}" if path else str(k)
            if k not in a or k not in b:
                return f"{p} (present in only one)"
            d = stats_close(a[k], b[k], atol, p)
            if d:
                return d
        return None
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return f"{path} (length {len(a)} vs {len(b)})"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = stats_close(x, y, atol, f"{path}[{i}]")
            if d:
                return d
        return None
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return None if abs(float(a) - float(b)) <= atol * max(1.0, abs(float(a))) else f"{path} ({a} vs {b})"
    return None if a == b else f"{path} ({a!r} vs {b!r})"


def check_data_stats(meta: dict, stats: dict | None, where: str = "") -> None:
    """Refuse a dataset whose action-normalization statistics differ from the checkpoint's."""
    saved = meta.get("data_stats")
    if saved is None or stats is None:
        return
    diff = stats_close(saved, jsonable(stats))
    if diff:
        raise CheckpointError(f"dataset statistics do not match checkpoint {where}(first difference: "
                              f"{diff}): the checkpoint was trained on other data or another "
                              f"normalization; rebuild the cache or use the matching checkpoint")


def _from_json(value: Any, like: Any) -> Any:
    """A JSON value of meta['config'] back to the Python type of the field's current value `like`."""
    if isinstance(like, tuple) and isinstance(value, list):
        return tuple(value)
    if isinstance(like, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def config_drift(meta: dict, where: str = ""):
    """(cfg, differences, unknown, unrecorded) of a checkpoint's meta.json.

    cfg: today's preset (meta['preset'], stage meta['stage']) with the variant meta['variant'], then every field
    recorded in meta['config'] that today's Config knows set to the checkpoint's value. differences: (field,
    checkpoint value, preset value) for the fields outside `config.TRAINING_FIELDS` where the two differ.
    unknown: recorded fields today's Config lacks (ignored). A field of `config.BEFORE_FIELD_EXISTED` that
    meta['config'] lacks gets the value from before it existed (a difference if today's preset has another).
    unrecorded: the other fields outside TRAINING_FIELDS that meta['config'] lacks (they keep the preset's value) and whose preset value is not the Config class default (a
    field added later defaults to the behaviour from before it existed); all of them (`None` in place of the list) when the
    meta has no config at all. A recorded config that fails today's validation raises CheckpointError.
    """
    from .config import BEFORE_FIELD_EXISTED, TRAINING_FIELDS, Config, get_config, variant

    ref = variant(get_config(meta["preset"], stage=int(meta["stage"])), meta["variant"])
    stored = meta.get("config")
    if not isinstance(stored, dict):
        return ref, [], [], None
    fields = [f.name for f in dataclasses.fields(Config)]
    own = set(fields) - {"name", "stage"}  # the preset is checked by name; the stage comes from meta['stage']
    unknown = sorted(k for k in stored if k not in fields)
    over = {k: _from_json(v, getattr(ref, k)) for k, v in stored.items() if k in own}
    # a field added after the checkpoint was saved: the value that gives the behaviour from before it existed
    over.update({k: v for k, v in BEFORE_FIELD_EXISTED.items() if k in own and k not in stored})
    try:
        cfg = dataclasses.replace(ref, **over)
    except (ValueError, TypeError) as e:
        raise CheckpointError(f"checkpoint {where}records a config that today's Config refuses: {e}") from None
    watched = [k for k in fields if k in own and k not in TRAINING_FIELDS]
    diffs = [(k, getattr(cfg, k), getattr(ref, k)) for k in watched if getattr(cfg, k) != getattr(ref, k)]
    # a field added to Config after the checkpoint was saved keeps the behaviour from before it existed as its
    # class default (e.g. pose_source='sim'): where today's preset still has that default, nothing to warn about
    defaults = {f.name: f.default for f in dataclasses.fields(Config) if f.default is not dataclasses.MISSING}
    unrecorded = [k for k in watched if k not in stored and k not in BEFORE_FIELD_EXISTED
                  and not (k in defaults and getattr(ref, k) == defaults[k])]
    return cfg, diffs, unknown, unrecorded


def config_from_meta(meta: dict, where: str = "", warn: bool = True, stacklevel: int = 2):
    """The Config a checkpoint was trained with, rebuilt from its meta.json (see `config_drift`).

    With `warn`, one `ConfigDriftWarning` per call lists each field outside `config.TRAINING_FIELDS` where the
    checkpoint's value (the one used) differs from today's preset + variant, the recorded fields today's Config
    does not know (ignored), and the fields outside TRAINING_FIELDS the checkpoint did not record (today's
    preset value used). Training-only fields are taken from the checkpoint silently.
    """
    cfg, diffs, unknown, unrecorded = config_drift(meta, where)
    if warn:
        parts = []
        if diffs:
            parts.append("the checkpoint's values are used where they differ from today's preset + variant: "
                         + "; ".join(f"{k}: checkpoint {c!r} vs preset {r!r}" for k, c, r in diffs))
        if unknown:
            parts.append(f"recorded fields today's Config does not know are ignored: {unknown}")
        if unrecorded is None:
            parts.append("meta.json records no config: the model is built from today's preset + variant, "
                         "which may differ from what it was trained with")
        elif unrecorded:
            parts.append(f"fields the checkpoint did not record keep today's preset value: {unrecorded}")
        if parts:
            warnings.warn(f"checkpoint {where}(preset '{meta['preset']}', variant '{meta['variant']}'): "
                          + "; ".join(parts), ConfigDriftWarning, stacklevel=stacklevel)
    return cfg


def load_model(path: Path | str, cfg=None, device: str | torch.device = "cpu"):
    """(OAWAM model with the checkpoint's weights, meta). The config is rebuilt from the checkpoint's own
    meta.json (`config_from_meta`: its preset and variant, then its recorded config; warns where that differs
    from today's preset outside the training-only fields) unless `cfg` is given (then its preset must match)."""
    from .model import OAWAM

    meta = read_meta(path)
    if cfg is None:
        cfg = config_from_meta(meta, where=f"'{resolve(path, need_weights=False)}' ", stacklevel=3)
    model = OAWAM(cfg)
    load_into(model, path, cfg)
    return model.to(device).eval(), meta
