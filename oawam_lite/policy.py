"""The closed-loop policy around an OA-WAM model (paper App. A Alg. 1 "inference step", App. D Eq. 7).

The model (`model.OAWAM`, an `nn.Module`) is kept apart from the policy that drives it in an episode, as
lerobot's ACT policy does. `OAWAMPolicy`:

- `reset(obs, suite, task_id)` starts an episode: perception is reset on the first observation (noun
  phrases, t=0 slot assignment, labels) and the episode's addresses addr_k = f_addr([l_k | f_k^(0)]) are
  computed once from frame 0 and cached (Alg. 1 line "if t = 0"); every later query passes them in the batch
  as `slot_addr`, so the model never recomputes them (docs/interfaces.md).
- `select_action(obs)` keeps the last T observations (left-padded with the first frame at the episode start,
  as training samples are, App. B "Frame sampling") and the actions executed after them; every `replan`
  steps (default cfg.chunk = 16, the paper's "chunk every 16 simulator steps") it queries the model, decodes
  the H-step chunk with `cfg.euler_steps`-step forward Euler (`model.sample_actions`'s head), un-normalizes it
  with the dataset statistics stored in the checkpoint, and queues the first `replan` actions.

Dimension letters: B batch (1 here), T history frames, S slots, H chunk, R role queries.
"""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path

import numpy as np
import torch

from .config import Config


class OAWAMPolicy:
    """reset / select_action around an `OAWAM` model (see the module docstring).

    Args:
        model: an `OAWAM` in eval mode.
        cfg: its config (preset + variant).
        stats: the dataset statistics the model was trained with (the checkpoint's `data_stats`).
        perception: an `EpisodePerception` (frozen perception of one episode at a time).
        replan: model queries happen every `replan` steps (1..cfg.chunk; default cfg.chunk).
        euler_steps: Euler steps of the action head (default cfg.euler_steps = 4).
        variant: the variant name written into result rows.
    """

    def __init__(self, model, cfg: Config, stats: dict | None, perception, replan: int | None = None,
                 euler_steps: int | None = None, variant: str = "V0") -> None:
        self.model, self.cfg, self.stats, self.perception = model.eval(), cfg, stats, perception
        self.replan = int(replan or cfg.chunk)
        if not 1 <= self.replan <= cfg.chunk:
            raise ValueError(f"replan must be in 1..cfg.chunk={cfg.chunk}, got {replan}")
        self.euler_steps = int(euler_steps or cfg.euler_steps)
        self.noise_scale = float(cfg.flow_noise)  # the action head's A^0 ~ N(0, noise_scale^2 I) (the config's flow_noise: 1 = the paper's, 0 in the lite preset)
        self.variant = variant
        # does the model read instance masks after the first frame? Only through its slot rows: the holistic
        # baseline (cfg.use_slots False) reads the images' VQ codes, so its evaluation renders no segmentation
        # after the first frame (evaluate.run_episode; perception's reset reads the scene from the first)
        self.reads_masks = bool(cfg.use_slots)
        self.generator = torch.Generator().manual_seed(0)
        self._episode = False

    # ---- episode --------------------------------------------------------------------------------------------
    def reset(self, obs: dict, suite: str, task_id: int, seed: int = 0) -> None:
        """Start an episode on its first observation: perception reset, address cache, empty queue."""
        first = self.perception.reset(obs, suite, task_id)
        self.generator.manual_seed(int(seed))
        self.t = 0  # steps taken in this episode
        self.obs_window: deque = deque(maxlen=self.cfg.history)  # (step index, obs) of the last T steps
        self.act_window: deque = deque(maxlen=self.cfg.history)  # normalized actions executed after them
        self.queue: deque = deque()
        self.records: list[dict] = []  # one per model query: alpha, role target, valid slots
        self.target_lost = False
        self._frame_cache: dict[int, dict] = {0: first}
        self.obs_window.append((0, obs))
        self.instruction = str(obs.get("instruction", ""))
        self.instruction_override: str | None = None
        self.addr = None
        if self.cfg.use_slots:
            batch = self.build_batch()
            with torch.no_grad():
                self.addr = self.model.compute_addresses(
                    {k: v for k, v in batch.items() if k != "slot_addr"}).detach().clone()  # (1, S, a)
        self._episode = True

    def swap_addresses(self, i: int, j: int) -> None:
        """A2: exchange the cached addresses of slots i and j for the rest of the episode."""
        if self.addr is None:
            raise ValueError("swap_addresses: this policy has no slot addresses (holistic variant)")
        S = self.addr.shape[1]
        if not (0 < i < S and 0 < j < S) or i == j:
            raise ValueError(f"swap_addresses: need two different object slots in 1..{S - 1}, got {i}, {j}")
        self.addr[:, [i, j]] = self.addr[:, [j, i]]

    def swap_partner(self, seed: int = 0) -> int:
        """A2's partner slot for the target: a distractor (valid object slot that is neither target nor
        reference) drawn with `seed`, else the reference; -1 if the scene has no other object."""
        p = self.perception
        cand = [k for k, d in enumerate(p.distractor_mask) if d]
        if not cand and p.role_target[1] >= 1:
            cand = [int(p.role_target[1])]
        if not cand:
            return -1
        return int(cand[np.random.default_rng(seed).integers(len(cand))])

    def swap_target(self, j: int) -> str:
        """A2: rebind the language-bound target to slot j for the rest of the episode; returns the intervention.

        Slot models: the target's and slot j's cached addresses are exchanged ('address'). The holistic
        baseline has no addresses; its nearest equivalent is to name slot j's object in the instruction in
        place of the target's phrase ('instruction'), the only handle on object identity it has."""
        p = self.perception
        i = int(p.role_target[0])
        if self.cfg.use_slots:
            self.swap_addresses(i, j)
            return "address"
        from .language import UNKNOWN

        old = p.slot_phrases[i]
        new = p.slot_phrases[j] if p.slot_phrases[j] not in ("", UNKNOWN) else _phrase_of(p.slot_names[j])
        text = self.instruction_override or self.instruction
        if old.lower() not in text.lower():
            return "instruction (target phrase not in the text: unchanged)"
        k = text.lower().index(old.lower())
        self.instruction_override = text[:k] + new + text[k + len(old):]
        return "instruction"

    def needs_frame(self, step: int) -> bool:
        """Will the observation after `step` steps be one of the T frames of a model query? (Queries happen at
        steps 0, replan, 2 replan, ...; each reads the frames step-T+1..step.) The env renders only those."""
        if step <= 0:
            return True
        q = -(-step // self.replan) * self.replan  # the next query step at or after `step`
        return q - step <= self.cfg.history - 1

    def select_action(self, obs: dict) -> np.ndarray:
        """The next (7,) env action: from the queue, refilled by one model query every `replan` steps."""
        if not self._episode:
            raise RuntimeError("select_action before reset(): call policy.reset(obs, suite, task_id) first")
        if self.t > 0:
            self.obs_window.append((self.t, obs))
        if not self.queue:
            chunk = self.query()  # (H, 7) normalized
            for a in chunk[: self.replan]:
                self.queue.append(a)
        a_norm = self.queue.popleft()
        self.act_window.append(a_norm)
        self.t += 1
        return self.unnormalize(a_norm)

    # ---- one model query ------------------------------------------------------------------------------------
    def _frames(self, win: list[tuple[int, dict]]) -> list[dict]:
        """Perception of the window's observations; each step index is processed once (batched)."""
        todo = [(s, o) for s, o in win if s not in self._frame_cache]
        todo = list({s: (s, o) for s, o in todo}.values())
        if todo:
            fr = self.perception.frames([o for _, o in todo])
            for i, (s, _) in enumerate(todo):
                self._frame_cache[s] = {k: v[i] for k, v in fr.items()}
        keep = {s for s, _ in win}
        self._frame_cache = {s: f for s, f in self._frame_cache.items() if s in keep}
        return [self._frame_cache[s] for s, _ in win]

    def history(self) -> dict:
        """The last T frames (oldest first, left-padded with the first one) and the T-1 actions between them.

        frames: T perception frame dicts; frame_index: their episode step indices; past_actions (T-1, 7):
        the normalized actions executed after frames 0..T-2 (zeros where the episode had not started);
        state (7,): the newest proprioception; addr_in (S, addr_in_dim), role_target (2,),
        distractor_mask (S,): the episode's t=0 facts from perception."""
        T = self.cfg.history
        win = list(self.obs_window)
        win = [win[0]] * (T - len(win)) + win
        acts = list(self.act_window)[-(T - 1):] if T > 1 else []
        acts = [np.zeros(self.cfg.action_dim, dtype=np.float32)] * (T - 1 - len(acts)) + acts
        p = self.perception
        return dict(frames=self._frames(win), frame_index=[s for s, _ in win],
                    past_actions=np.stack(acts).astype(np.float32) if T > 1 else
                    np.zeros((0, self.cfg.action_dim), np.float32),
                    state=np.asarray(win[-1][1]["state"], dtype=np.float64), instruction=self.instruction_override or self.instruction,
                    addr_in=p.addr_in, role_target=p.role_target, distractor_mask=p.distractor_mask, t=self.t)

    def build_batch(self) -> dict:
        """The model's batch (B = 1) for the current history, with the cached addresses as `slot_addr`."""
        from .dataset import online_batch

        batch = online_batch(self.cfg, self.history(), self.stats)
        if self.addr is not None:
            batch["slot_addr"] = self.addr
        return batch

    def query(self) -> np.ndarray:
        """One model call: batch -> trunk -> H-step chunk (normalized), recording alpha for the diagnostics."""
        batch = self.build_batch()
        with torch.no_grad():
            out = self.model.encode(batch)
            head = self.model.action_head
            a0 = self.noise_scale * torch.randn(1, head.horizon, head.action_dim, generator=self.generator,
                                                dtype=out["cond"].dtype)
            chunk = head.sample(out["cond"], self.euler_steps, noise=a0)  # (1, H, 7)
        rec = {"t": self.t, "batch": batch, "role_target": [int(x) for x in self.perception.role_target]}
        if "alpha" in out:
            rec["alpha"] = out["alpha"][0].numpy()  # (R, S)
        newest = self._frame_cache[self.obs_window[-1][0]]
        tgt = rec["role_target"][0]
        if self.cfg.use_slots and tgt >= 1 and not bool(newest["visible"][tgt]):
            self.target_lost = True  # the target's mask is empty in this frame: charged to perception
        self.records.append(rec)
        return chunk[0].numpy()

    # ---- actions --------------------------------------------------------------------------------------------
    def unnormalize(self, a_norm: np.ndarray) -> np.ndarray:
        """Normalized [-1, 1] action -> env action with the dataset statistics (App. B "Action normalization")."""
        from .dataset import unnormalize_action

        return np.asarray(unnormalize_action(np.asarray(a_norm, dtype=np.float32), self.stats), dtype=np.float64)

    # ---- per-episode summary ---------------------------------------------------------------------------------
    def episode_info(self) -> dict:
        """{target_lost, target_attn (mean alpha mass of r_1 on the target over the queries), queries}."""
        masses = [r["alpha"][0, r["role_target"][0]] for r in self.records
                  if "alpha" in r and r["role_target"][0] >= 1]
        return dict(target_lost=self.target_lost, queries=len(self.records),
                    target_attn=float(np.mean(masses)) if masses else float("nan"))


def _phrase_of(instance: str) -> str:
    """'alphabet_soup_1' -> 'alphabet soup' (a readable phrase for an object no instruction phrase names)."""
    parts = instance.split("_")
    if parts and parts[-1].isdigit():
        parts = parts[:-1]
    return " ".join(parts)


def n_queries(max_steps: int, replan: int) -> int:
    """Model queries in an episode that runs `max_steps` steps with one query every `replan` steps."""
    return math.ceil(max_steps / replan)


def find_vq(checkpoint_path: Path | str, cfg: Config, meta: dict) -> Path:
    """The frozen tokenizer a checkpoint was trained with: meta['vq_path'] if recorded, else
    `vq_<preset>.safetensors` beside the checkpoint folder, else the preset's default path (vq.default_path)."""
    from .checkpoint import resolve
    from .vq import default_path

    folder = resolve(checkpoint_path)
    cands = [Path(meta["vq_path"])] if meta.get("vq_path") else []
    cands += [folder.parent / f"vq_{cfg.name}.safetensors", default_path(cfg)]
    for c in cands:
        if c.is_file():
            return c
    raise FileNotFoundError(f"no VQ tokenizer for checkpoint '{folder}' (preset '{cfg.name}'): looked at "
                            f"{[str(c) for c in cands]}; train one with `oawam vq --preset {cfg.name}`")


def load_policy(checkpoint_path: Path | str, replan: int | None = None, euler_steps: int | None = None) -> OAWAMPolicy:
    """The policy of a checkpoint: its model (the config it was trained with, rebuilt from meta.json by
    `checkpoint.load_model`; a `ConfigDriftWarning` names the fields that differ from today's preset), its
    data statistics, and the preset's perception (the frozen VQ tokenizer it was trained with, see `find_vq`, and the label
    encoder)."""
    from .checkpoint import load_model
    from .perception import EpisodePerception
    from .vq import load_vq

    model, meta = load_model(checkpoint_path)
    cfg = model.cfg
    if meta.get("data_stats") is None:
        raise ValueError(f"checkpoint '{checkpoint_path}' has no data_stats in meta.json: the policy cannot "
                         f"un-normalize its actions")
    perception = EpisodePerception(cfg, load_vq(cfg, find_vq(checkpoint_path, cfg, meta)))
    return OAWAMPolicy(model, cfg, meta["data_stats"], perception, replan, euler_steps,
                       variant=str(meta.get("variant", "V0")))


# ---- exercise checkers for notebook 06 (expected answers computed here) ------------------------------------------
def _register_exercises() -> None:
    from .config import SUITE_MAX_STEPS, get_config, preset_from_env
    from .exercises import exercise

    @exercise("06.n_queries", "How many model queries does an episode make that runs libero_object's full step "
              "limit with one query every cfg.chunk steps (the notebook's preset)?")
    def _q() -> int:
        return n_queries(SUITE_MAX_STEPS["libero_object"], get_config(preset_from_env()).chunk)

    @exercise("06.rendered_per_chunk", "With T history frames and a query every H steps, how many of the H "
              "observations between two queries does the env have to render (the notebook's preset)?")
    def _r() -> int:
        c = get_config(preset_from_env())
        return min(c.history, c.chunk)


_register_exercises()
