"""Tests of the one training loop (paper App. G): exact resume, per-stage trainable groups, schedules,
and bad input. Real `OAWAM` (debug preset) on a tiny synthetic perception cache (no simulator)."""

import dataclasses
import json
import math

import pytest
import torch

from oawam_lite import checkpoint as ckpt
from oawam_lite.config import get_config
from oawam_lite.dataset import SampleDataset, fake_episode, perceive_episode, write_cache
from oawam_lite.language import LabelEncoder
from oawam_lite.losses import loss_weights, mask_width
from oawam_lite.model import OAWAM
from oawam_lite.perception import EpisodePerception
from oawam_lite.train import STAGE_GROUPS, TrainError, ema_decay_at, lr_at, read_log, train
from oawam_lite.vq import LiteVQ


def fake_cache(cfg, root, n_episodes=3, n_frames=6, shift=0.0):
    """A perception cache of synthetic episodes (`dataset.fake_episode`) with a random frozen VQ."""
    torch.manual_seed(0)
    per = EpisodePerception(cfg, LiteVQ(cfg).eval(), LabelEncoder(cfg, backend="learned"))
    eps = []
    for s in range(n_episodes):
        fe = fake_episode(cfg, n_frames, seed=s)
        ep = perceive_episode(per, fe["obs"], bddl=fe["bddl"])
        acts = fe["actions"].copy()
        acts[:, :6] += shift  # `shift` changes the action statistics (a "different dataset")
        ep.update(actions=acts, instruction=fe["instruction"], key=f"fake_{s:02d}")
        eps.append(ep)
    return write_cache(cfg, eps, root)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    torch.set_num_threads(1)
    cfg = get_config("debug")
    return SampleDataset(cfg, "train", cache=fake_cache(cfg, tmp_path_factory.mktemp("cache")))


@pytest.fixture(scope="module")
def chain(ds, tmp_path_factory):
    """Stage 0 -> I checkpoints (2 steps each, fp32 weights) that later stages start from."""
    root = tmp_path_factory.mktemp("chain")
    s0 = train(get_config("debug", stage=0), steps=2, out_dir=root / "s0", dataset=ds, half=False, progress=False)
    s1 = train(get_config("debug", stage=1), steps=2, out_dir=root / "s1", init=s0, dataset=ds, half=False,
               progress=False)
    return s0, s1


def _files(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _log_without_time(folder):
    return [{k: v for k, v in r.items() if k not in ("sec", "cpu_sec")} for r in read_log(folder)]


# ---- exact resume ----------------------------------------------------------------------------------
@pytest.mark.parametrize("stage", [0, 2])
def test_resume_is_bitwise_exact(ds, chain, tmp_path, stage):
    cfg = get_config("debug", stage=stage)
    init = chain[1] if stage == 2 else None
    kw = dict(dataset=ds, init=init, progress=False)
    full = train(cfg, steps=4, out_dir=tmp_path / "full", **kw)
    part = train(cfg, steps=4, out_dir=tmp_path / "part", stop_after=2, **kw)
    assert ckpt.read_meta(part)["step"] == 2 and not ckpt.read_meta(part)["complete"]
    part = train(cfg, out_dir=tmp_path / "part", resume=True, dataset=ds, progress=False)
    a, b = ckpt.load_train_state(full), ckpt.load_train_state(part)
    assert a["step"] == b["step"] == 4
    for k in a["model"]:  # live weights, bitwise
        assert torch.equal(a["model"][k], b["model"][k]), k
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values(), strict=True):
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    wa, ma = ckpt.load_weights(full)
    wb, mb = ckpt.load_weights(part)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)  # the policy weights (EMA in stage II)
    assert ma["complete"] and mb["complete"] and ma["step"] == mb["step"] == 4
    assert _log_without_time(full) == _log_without_time(part)  # every logged loss, step by step
    if stage == 2:  # the policy is the EMA with LoRA merged: plain OAWAM keys, no peft needed to load
        assert not any("lora_" in k or "base_layer" in k for k in wa)
        assert all(torch.equal(a["ema"]["shadow"][k], b["ema"]["shadow"][k]) for k in a["ema"]["shadow"])
        model, meta = ckpt.load_model(full)
        assert isinstance(model, OAWAM) and meta["stage"] == 2


def test_the_one_lora_merge_reads_the_adapter_from_peft_and_takes_a_gathered_state():
    """policy_state_dict folds W + scaling * B @ A in from the model or from a gathered state dict (the FSDP
    path) alike, under plain OAWAM keys, whatever name the peft adapter has; the live weights stay as they are."""
    from oawam_lite.params import add_lora
    from oawam_lite.train import policy_state_dict

    cfg = get_config("debug", stage=2)
    torch.manual_seed(0)
    m = add_lora(OAWAM(cfg), cfg, adapter_name="policy")
    with torch.no_grad():
        for n, p in m.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.05)  # peft starts B at 0: make the merge do something
    live = {k: v.detach().clone() for k, v in m.state_dict().items()}
    merged, gathered = policy_state_dict(m), policy_state_dict(m, live)
    assert list(merged) == list(gathered) and set(merged) == set(OAWAM(cfg).state_dict())
    assert all(torch.equal(merged[k], gathered[k]) for k in merged)
    q = "trunk.layers.0.self_attn.q_proj"
    want = live[f"{q}.base_layer.weight"] + m.get_submodule(q).get_delta_weight("policy")
    assert torch.equal(merged[f"{q}.weight"], want) and not torch.equal(want, live[f"{q}.base_layer.weight"])
    assert all(torch.equal(v, live[k]) for k, v in m.state_dict().items())


class _Interrupting:
    """The dataset, raising KeyboardInterrupt (a user's Ctrl-C) at its `at`-th item."""

    def __init__(self, ds, at):
        self.ds, self.at, self.n = ds, at, 0
        self.stats = ds.stats

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        self.n += 1
        if self.n == self.at:
            raise KeyboardInterrupt
        return self.ds[i]


def test_ctrl_c_saves_a_checkpoint_that_resumes_exactly(ds, tmp_path):
    cfg = get_config("debug", stage=1)
    full = train(cfg, steps=4, out_dir=tmp_path / "full", dataset=ds, progress=False)
    with pytest.raises(KeyboardInterrupt):  # in the middle of update 2 (0-based): updates 0, 1 are done
        train(cfg, steps=4, out_dir=tmp_path / "cut", dataset=_Interrupting(ds, 2 * cfg.batch_size + 2),
              progress=False)
    assert ckpt.read_meta(tmp_path / "cut")["step"] == 2
    cut = train(cfg, out_dir=tmp_path / "cut", resume=True, dataset=ds, progress=False)
    a, b = ckpt.load_train_state(full)["model"], ckpt.load_train_state(cut)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert _log_without_time(full) == _log_without_time(cut)


def test_resume_of_a_finished_run_does_nothing(ds, tmp_path):
    out = train(get_config("debug", stage=1), steps=2, out_dir=tmp_path / "r", dataset=ds, progress=False)
    before = _files(out)
    train(get_config("debug", stage=1), out_dir=out, resume=True, dataset=ds, progress=False)
    assert _files(out) == before


# ---- each stage trains only its groups --------------------------------------------------------------
def _group(key):
    return key.split(".")[0]


@pytest.mark.parametrize("stage", [0, 1, 2])
def test_each_stage_trains_only_its_groups(ds, chain, tmp_path, stage):
    cfg = get_config("debug", stage=stage)
    if stage == 0:
        torch.manual_seed(cfg.seed + stage)  # the loop's initial-weight seed: same initial model
        before = OAWAM(cfg).state_dict()
        init = None
    else:
        init = chain[stage - 1]
        before, _ = ckpt.load_weights(init)
    out = train(cfg, steps=2, out_dir=tmp_path / "o", init=init, dataset=ds, half=False, progress=False)
    after = ckpt.load_train_state(out)["model"]
    changed = set()
    for k, v in after.items():
        base = k.replace(".base_layer", "")
        if "lora_" in k:
            assert stage == 2
            if "lora_B" in k:  # B starts at 0 (LoRA init), so any change is training
                changed.add("lora") if v.abs().sum() > 0 else None
            continue
        if not torch.equal(v, before[base]):
            changed.add(_group(k))
    allowed = set(STAGE_GROUPS[stage]) | ({"lora"} if stage == 2 else set())
    assert changed <= allowed, f"stage {stage} changed {changed - allowed}"
    # every group the stage trains and the loss reaches moved
    expect = {0: {"trunk", "lm_head", "slots", "world_head"}, 1: {"slots", "world_head"},
              2: {"lora", "slots", "world_head", "action_head", "role_attn", "act_query"}}[stage]
    assert changed == expect
    meta = ckpt.read_meta(out)
    assert meta["stage"] == stage and meta["trainable_params"] > 0
    if stage:
        assert meta["init"]["stage"] == stage - 1


def test_stage2_full_trunk_route_trains_the_trunk_without_lora(ds, chain, tmp_path):
    """stage2_trunk='full' (the paper's full-finetuning alternative, App. G): no LoRA, the trunk itself moves."""
    cfg = get_config("debug", stage=2, stage2_trunk="full")
    before, _ = ckpt.load_weights(chain[1])
    out = train(cfg, steps=2, out_dir=tmp_path / "f", init=chain[1], dataset=ds, half=False, progress=False)
    after = ckpt.load_train_state(out)["model"]
    assert not any("lora_" in k for k in after)
    changed = {_group(k) for k, v in after.items() if not torch.equal(v, before[k])}
    assert changed == {"trunk", "slots", "world_head", "action_head", "role_attn", "act_query"}
    meta = ckpt.read_meta(out)
    assert meta["lora"] is None and "trunk" in meta["trainable_groups"]


@pytest.mark.parametrize("bf16", [False, True])
def test_cpu_bf16_autocasts_the_training_forward_and_keeps_fp32_weights(ds, chain, tmp_path, bf16):
    """cpu_bf16: the trunk's matmuls run in bf16 on the CPU (as the paper trains, App. G), the optimiser's weights
    and the saved train state stay fp32, and the losses stay finite; off (the default), every matmul is fp32."""
    seen = []

    def build(c):
        m = OAWAM(c)
        lin = next(mod for mod in m.trunk.modules() if isinstance(mod, torch.nn.Linear))
        lin.register_forward_hook(lambda mod, inp, out: seen.append(out.dtype))
        return m

    cfg = get_config("debug", stage=2, cpu_bf16=bf16)
    out = train(cfg, steps=2, out_dir=tmp_path / "b", init=chain[1], dataset=ds, half=False, progress=False,
                model_fn=build)
    assert set(seen) == ({torch.bfloat16} if bf16 else {torch.float32})
    state = ckpt.load_train_state(out)["model"]
    assert {v.dtype for v in state.values() if v.is_floating_point()} == {torch.float32}
    assert all(math.isfinite(float(r["loss"])) for r in read_log(out))
    assert ckpt.read_meta(out)["config"]["cpu_bf16"] is bf16


# ---- schedules ---------------------------------------------------------------------------------------
def test_lr_schedule_warmup_then_cosine_to_min():
    total, peak, wf, mf = 105, 2e-3, 0.05, 0.1
    lrs = [lr_at(s, total, peak, wf, mf) for s in range(total)]
    w = round(wf * total)
    assert lrs[:w] == sorted(lrs[:w]) and math.isclose(lrs[w - 1], peak)  # linear warmup reaches the peak
    assert all(a >= b for a, b in zip(lrs[w:], lrs[w + 1:], strict=False))  # then decays monotonically
    assert math.isclose(lrs[-1], mf * peak) and min(lrs) >= mf * peak - 1e-15
    mid = w - 1 + (total - w) // 2  # halfway through the cosine: half-way between peak and min
    assert math.isclose(lrs[mid], mf * peak + (peak - mf * peak) / 2, rel_tol=1e-9)
    assert lr_at(0, 1, peak, wf, mf) == peak  # a one-step run still takes one full-LR step
    assert [round(lr_at(s, 10, 1.0, 0.2, 0.1), 3) for s in range(10)] == [  # the docstring's example
        0.5, 1.0, 0.966, 0.868, 0.722, 0.55, 0.378, 0.232, 0.134, 0.1]


def test_ema_warmup():
    assert ema_decay_at(0, 0.999) == pytest.approx(0.1)
    assert ema_decay_at(10**6, 0.999) == 0.999
    ds_ = [ema_decay_at(s, 0.999) for s in range(50)]
    assert ds_ == sorted(ds_)


def test_logged_schedules_follow_the_loss_module(ds, tmp_path):
    """The log's weights and mask width are those of `losses.loss_weights` / `losses.mask_width`."""
    cfg = dataclasses.replace(get_config("debug", stage=0), oa_anneal_frac=0.5)
    rows = read_log(train(cfg, steps=4, out_dir=tmp_path / "a", dataset=ds, progress=False))
    widths = [r["mask_width"] for r in rows]
    assert widths == [mask_width(cfg, s, 4) for s in range(4)] and widths[0] == cfg.hidden
    assert widths[-1] == cfg.addr_dim and widths == sorted(widths, reverse=True)
    assert all(r["loss_act"] == 0.0 or r["w_act"] == 0.0 for r in rows) and rows[0]["w_act"] == 0.0

    cfg2 = get_config("debug", stage=2)
    rows = read_log(train(cfg2, steps=10, out_dir=tmp_path / "b", dataset=ds, progress=False))
    for r in rows:
        w = loss_weights(cfg2, r["step"], 10)
        assert all(r[f"w_{k}"] == pytest.approx(v) for k, v in w.items())
        assert r["lr"] == pytest.approx(lr_at(r["step"], 10, cfg2.lr[2], cfg2.warmup_frac, cfg2.min_lr_frac))
        assert {f"loss_{k}" for k in w} <= set(r)  # every named loss, every step
    comp = [r["w_compose"] for r in rows]
    assert comp[0] == 0.0 and comp[-1] == pytest.approx(cfg2.lambda_compose) and comp == sorted(comp)
    assert [r["w_role"] > 0 for r in rows] == [s < 5 for s in range(10)]  # 0.05 for the first half


# ---- bad input ----------------------------------------------------------------------------------------
def test_bad_input_gives_clear_errors_and_leaves_checkpoints_untouched(ds, chain, tmp_path):
    cfg = get_config("debug", stage=2)
    existing = train(cfg, steps=2, out_dir=tmp_path / "ex", init=chain[1], dataset=ds, progress=False)
    before = _files(existing)

    with pytest.raises(TrainError, match="step count must be a positive int, got 0"):
        train(cfg, steps=0, out_dir=existing, dataset=ds, progress=False)
    with pytest.raises(TrainError, match="dataset is empty"):
        train(cfg, steps=2, out_dir=existing, dataset=[], progress=False)
    other = SampleDataset(get_config("debug"), "train", cache=fake_cache(get_config("debug"), tmp_path / "c2",
                                                                         shift=0.5))
    with pytest.raises(ckpt.CheckpointError, match="dataset statistics do not match checkpoint .*action_p01"):
        train(cfg, steps=2, out_dir=existing, init=chain[1], dataset=other, progress=False)
    with pytest.raises(ckpt.CheckpointError, match="dataset statistics do not match"):
        train(cfg, out_dir=existing, resume=True, dataset=other, progress=False)
    with pytest.raises(TrainError, match="would change its schedule"):
        train(cfg, steps=7, out_dir=existing, resume=True, dataset=ds, progress=False)
    with pytest.raises(TrainError, match="another recipe than this run: lr: checkpoint"):
        train(dataclasses.replace(cfg, lr=tuple(2 * x for x in cfg.lr)), out_dir=existing, resume=True, dataset=ds,
              progress=False)
    with pytest.raises(ckpt.CheckpointError, match="stage=2 but this run has stage=1"):
        train(get_config("debug", stage=1), out_dir=existing, resume=True, dataset=ds, progress=False)
    with pytest.raises(FileNotFoundError, match="no checkpoint to resume"):
        train(cfg, out_dir=tmp_path / "nothing", resume=True, dataset=ds, progress=False)

    bad = tmp_path / "corrupt"  # a corrupted --init checkpoint: clear error, nothing written
    bad.mkdir()
    for name, data in _files(chain[0]).items():
        (bad / name).write_bytes(data)
    raw = bytearray((bad / ckpt.WEIGHTS).read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (bad / ckpt.WEIGHTS).write_bytes(bytes(raw))
    with pytest.raises(ckpt.CheckpointError, match="corrupted"):
        train(get_config("debug", stage=1), steps=2, out_dir=existing, init=bad, dataset=ds, progress=False)
    lite = tmp_path / "lite_meta"  # a checkpoint of another preset
    lite.mkdir()
    for name, data in _files(chain[0]).items():
        (lite / name).write_bytes(data)
    meta = json.loads((lite / ckpt.META).read_text())
    (lite / ckpt.META).write_text(json.dumps(dict(meta, preset="lite")))
    with pytest.raises(ckpt.CheckpointError, match="preset 'lite' but the config is preset 'debug'"):
        train(get_config("debug", stage=1), steps=2, out_dir=existing, init=lite, dataset=ds, progress=False)

    assert _files(existing) == before
    assert not list(existing.glob("*.tmp")) and not list(existing.glob(".*.tmp"))


@pytest.mark.filterwarnings("ignore:--init checkpoint is variant")
def test_stage_without_any_loss_is_skipped_with_the_init_weights(ds, chain, tmp_path):
    """no-world in Stage I: its only loss (L_world) is off, so there is nothing to train."""
    with pytest.warns(UserWarning, match="no loss term weighted in .* for stage 1"):
        out = train(get_config("debug", stage=1), "no-world", steps=5, out_dir=tmp_path / "nw", init=chain[0],
                    dataset=ds, half=False, progress=False)
    meta = ckpt.read_meta(out)
    assert meta["skipped"] and meta["complete"] and meta["step"] == 5 and read_log(out) == []
    a, _ = ckpt.load_weights(out)
    b, _ = ckpt.load_weights(chain[0])
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.filterwarnings("ignore:--init checkpoint is stage")
def test_holistic_chain_trains_on_a_dataset_opened_with_slots(ds, tmp_path):
    """The batch layout follows the run's variant (no slot block for holistic), not the dataset's config."""
    s0 = train(get_config("debug", stage=0), "holistic", steps=1, out_dir=tmp_path / "h0", dataset=ds, progress=False)
    s2 = train(get_config("debug", stage=2), "holistic", steps=1, out_dir=tmp_path / "h2", init=s0, dataset=ds,
               progress=False)
    assert ckpt.read_meta(s0)["trainable_groups"] == ["trunk", "lm_head"]
    assert ckpt.read_meta(s2)["trainable_groups"] == ["action_head", "act_query", "lora"]
    model, meta = ckpt.load_model(s2)
    assert model.slots is None and meta["variant"] == "holistic"


def test_cli_reports_bad_step_count(capsys):
    from oawam_lite.cli import main

    assert main(["train", "--preset", "debug", "--stage", "1", "--steps", "0"]) == 2
    assert "step count must be a positive int, got 0 (--steps)" in capsys.readouterr().err
    assert main(["train", "--preset", "debug", "--stage", "2", "--lr", "0"]) == 2
    assert "--lr must be a positive learning rate, got 0.0" in capsys.readouterr().err


def test_train_all_runs_stage2_cycles_as_warm_restarts_and_skips_finished_runs(ds, tmp_path, capsys):
    from oawam_lite.plan import final, train_all

    kw = dict(root=tmp_path, dataset_fn=lambda cfg: ds, steps=(2, 2, 3), stage2_cycles=2)
    (out,) = train_all("debug", variants=("V0",), **kw)
    assert out == final(get_config("debug", stage2_cycles=2), "V0", tmp_path) == tmp_path / "debug_V0_stage2_x2"
    m1, m2 = ckpt.read_meta(tmp_path / "debug_V0_stage2"), ckpt.read_meta(out)
    assert m1["complete"] and m2["complete"] and m2["step"] == 3
    assert m2["init"]["path"].endswith("debug_V0_stage2") and m2["init"]["stage"] == 2  # cycle 2 starts from cycle 1
    assert m1["weights_sha256"] != m2["weights_sha256"]
    before = _files(out)
    train_all("debug", variants=("V0",), **kw)  # rerun: every run is done, nothing retrained
    assert _files(out) == before
    assert "V0_stage2_x2 (done)" in capsys.readouterr().out
    # V1 starts from V0's Stage 0 on purpose (the shared trunk of the A1 variants): no warning about it
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train_all("debug", variants=("V1",), **kw)
    assert ckpt.read_meta(tmp_path / "debug_V1_stage1")["init"]["path"].endswith("debug_V0_stage0")
    assert ckpt.read_meta(tmp_path / "debug_V1_stage2_x2")["complete"]
    assert not [w for w in caught if "--init checkpoint is variant" in str(w.message)]
    # a finished cycle 1 of another recipe (here: fewer updates recorded) is stale: refused, nothing written
    import json

    from oawam_lite.plan import PlanError

    meta_path = tmp_path / "debug_V0_stage2" / "meta.json"
    m = json.loads(meta_path.read_text())
    m["config"]["steps"] = [2, 2, 1]
    meta_path.write_text(json.dumps(m))
    with pytest.raises(PlanError, match=r"debug_V0_stage2: steps: checkpoint 1 vs plan 3"):
        train_all("debug", variants=("V0",), **kw)
    assert _files(out) == before


def test_cli_set_overrides_scalar_config_fields_and_refuses_bad_ones(capsys):
    from oawam_lite.cli import _parse_sets, main

    cfg = get_config("debug", stage=2)
    over = _parse_sets(cfg, ["past_action_tokens=false", "frame_time=window", "flow_draws=3"])
    assert over == {"past_action_tokens": False, "frame_time": "window", "flow_draws": 3}
    assert _parse_sets(cfg, []) == {}
    for bad, said in ((["--set", "no_such=1"], "expected KEY=VALUE with KEY a scalar config field"),
                      (["--set", "past_action_tokens=maybe"], "past_action_tokens is a bool"),
                      (["--set", "flow_draws=many"], "flow_draws needs a value of type int"),
                      (["--set", "frame_time=later"], "config field 'frame_time': must be 'episode' or 'window'"),
                      (["--set", "steps=5"], "expected KEY=VALUE")):
        assert main(["train", "--preset", "debug", "--stage", "2", *bad]) == 2
        assert said in capsys.readouterr().err, bad
    assert main(["train-all", "--preset", "debug", "--set", "train_demos=1"]) == 2
    assert "give it its own --root folder" in capsys.readouterr().err


def test_a_switch_added_after_a_checkpoint_counts_at_its_old_value_in_the_plan():
    """A meta.json from before `past_action_tokens` existed was trained with the tokens on: against a plan that
    turns them off it is another recipe (stale), against one that keeps them on it is not."""
    from oawam_lite.plan import recipe_drift

    cfg = get_config("debug", stage=2)
    import json

    recorded = json.loads(json.dumps(dataclasses.asdict(cfg)))  # as meta.json holds it
    meta = {"config": {k: v for k, v in recorded.items() if k != "past_action_tokens"}}
    assert recipe_drift(meta, cfg) == []
    off = dataclasses.replace(cfg, past_action_tokens=False)
    assert recipe_drift(meta, off) == ["past_action_tokens: checkpoint True vs plan False"]
    meta["config"]["past_action_tokens"] = False
    assert recipe_drift(meta, off) == [] and recipe_drift(meta, cfg) == ["past_action_tokens: checkpoint False vs plan True"]
    meta["config"]["frame_time"] = "window"
    assert "frame_time: checkpoint 'window' vs plan 'episode'" in recipe_drift(meta, off)
    # the action head's initial noise is read at inference only: a checkpoint from before `flow_noise` existed (the
    # paper's N(0, I)) chains onto a plan that samples from A^0 = 0 without being another recipe
    del meta["config"]["frame_time"], meta["config"]["flow_noise"]
    assert recipe_drift(meta, dataclasses.replace(off, flow_noise=0.0)) == []
