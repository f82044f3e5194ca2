"""Tests of checkpoints: round trip (fp32 and fp16), preset and shape mismatch messages, corrupted and
truncated files, atomic writes, data-statistics check, the config rebuilt from meta.json."""

import dataclasses
import json
import warnings

import pytest
import torch

from oawam_lite import checkpoint as ckpt
from oawam_lite.config import TRAINING_FIELDS, Config, get_config, variant
from oawam_lite.model import OAWAM

META = {"preset": "debug", "variant": "V0", "stage": 1, "step": 3, "data_stats": {"action_p01": [0.1, -0.2]}}


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return OAWAM(get_config("debug"))


@pytest.fixture
def saved(model, tmp_path):
    return ckpt.save(tmp_path / "ck", model.state_dict(), META, train_state={"step": 3})


def test_round_trip_fp32_is_exact(model, saved):
    other = OAWAM(get_config("debug"))
    meta = ckpt.load_into(other, saved, get_config("debug"))
    assert all(torch.equal(v, other.state_dict()[k]) for k, v in model.state_dict().items())
    assert meta["preset"] == "debug" and meta["stage"] == 1 and meta["step"] == 3
    assert meta["dtype"] == "float32" and meta["git"]["commit"] and len(meta["weights_sha256"]) == 64
    assert meta["shapes"]["lm_head.weight"] == list(model.lm_head.weight.shape)
    assert ckpt.load_train_state(saved) == {"step": 3}
    with pytest.warns(ckpt.ConfigDriftWarning, match="records no config"):  # META has no 'config'
        loaded, m2 = ckpt.load_model(saved / ckpt.WEIGHTS)  # a file inside the folder is accepted too
    assert not loaded.training and m2 == meta


def test_fp16_shipping_halves_the_file_and_loads_back_as_fp32(model, saved, tmp_path):
    half = ckpt.save(tmp_path / "half", model.state_dict(), META, half=True)
    assert (half / ckpt.WEIGHTS).stat().st_size < 0.55 * (saved / ckpt.WEIGHTS).stat().st_size
    other = OAWAM(get_config("debug"))
    assert ckpt.load_into(other, half)["dtype"] == "float16"
    for k, v in model.state_dict().items():
        w = other.state_dict()[k]
        assert w.dtype == v.dtype
        if v.is_floating_point():
            assert torch.allclose(w, v, rtol=1e-3, atol=1e-4), k


def test_preset_mismatch_is_refused_by_name(saved):
    lite = get_config("lite")
    with pytest.raises(ckpt.CheckpointError, match="preset 'debug' but the config is preset 'lite'"):
        ckpt.load_into(OAWAM(get_config("debug")), saved, lite)


def test_shape_mismatch_names_the_tensors(saved):
    narrow = get_config("debug", hidden=32, ffn=86)
    with pytest.raises(ckpt.CheckpointError, match=r"tensor shape\(s\) differ, e\.g\. .*checkpoint \[.*\] vs model \["):
        ckpt.load_into(OAWAM(narrow), saved)
    holistic = variant(get_config("debug"), "holistic")  # no slot stream, world head, role attention
    with pytest.raises(ckpt.CheckpointError, match=r"does not fit the model: \d+ unexpected key\(s\), e\.g\. \["):
        ckpt.load_into(OAWAM(holistic), saved)


def test_corrupted_and_truncated_files_give_clear_errors(saved):
    w = saved / ckpt.WEIGHTS
    good = w.read_bytes()
    flipped = bytearray(good)
    flipped[-10] ^= 0x01
    w.write_bytes(bytes(flipped))
    with pytest.raises(ckpt.CheckpointError, match="corrupted or were replaced: sha256 differs"):
        ckpt.load_weights(saved)
    w.write_bytes(good[: len(good) // 3])  # truncated, and the checksum check skipped: safetensors' own error
    with pytest.raises(ckpt.CheckpointError, match="cannot be read \\(corrupted or truncated\\?\\)"):
        ckpt.load_weights(saved, verify=False)
    w.write_bytes(good)
    (saved / ckpt.META).write_text('{"preset": "deb')
    with pytest.raises(ckpt.CheckpointError, match="meta.json' is corrupted"):
        ckpt.read_meta(saved)
    (saved / ckpt.META).write_text(json.dumps({"preset": "debug"}))
    with pytest.raises(ckpt.CheckpointError, match="lacks the key 'variant'"):
        ckpt.read_meta(saved)
    (saved / ckpt.STATE).write_bytes(b"not a torch file")
    with pytest.raises(ckpt.CheckpointError, match="resume state .* cannot be read"):
        ckpt.load_train_state(saved)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ckpt.read_meta(saved / "nope")
    (saved / ckpt.META).unlink()
    with pytest.raises(FileNotFoundError, match=r"incomplete: missing \['meta.json'\]"):
        ckpt.read_meta(saved)


def test_atomic_write_never_leaves_a_half_file(saved):
    before = (saved / ckpt.WEIGHTS).read_bytes()

    def crash(tmp):
        tmp.write_bytes(b"partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        ckpt.atomic_write(saved / ckpt.WEIGHTS, crash)
    assert (saved / ckpt.WEIGHTS).read_bytes() == before
    assert not [p for p in saved.iterdir() if p.name.endswith(".tmp")]


def test_data_statistics_check(saved):
    meta = ckpt.read_meta(saved)
    ckpt.check_data_stats(meta, {"action_p01": [0.1, -0.2]})  # equal: fine
    with pytest.raises(ckpt.CheckpointError, match=r"first difference: action_p01\[1\] \(-0.2 vs -0.3\)"):
        ckpt.check_data_stats(meta, {"action_p01": [0.1, -0.3]})
    with pytest.raises(ckpt.CheckpointError, match="action_p99 \\(present in only one\\)"):
        ckpt.check_data_stats(meta, {"action_p01": [0.1, -0.2], "action_p99": [1.0]})


# ---- the config rebuilt from meta.json -----------------------------------------------------------------
def _save_with_config(tmp_path, cfg, name="ck", edit=None):
    """A checkpoint of a model of `cfg` whose meta records `cfg` as training does (`edit` changes the dict)."""
    torch.manual_seed(0)
    config = dataclasses.asdict(cfg)
    if edit:
        edit(config)
    meta = dict(META, stage=cfg.stage, config=config)
    return ckpt.save(tmp_path / name, OAWAM(cfg).state_dict(), meta)


def test_inference_switches_come_from_the_checkpoint_and_warn(tmp_path):
    """key_mask, euler_steps and head_pool change no tensor shape: the checkpoint's values are used, and the
    warning names each field with both values."""
    trained = get_config("debug", stage=1, key_mask=False, euler_steps=2, head_pool="mean")
    folder = _save_with_config(tmp_path, trained)
    with pytest.warns(ckpt.ConfigDriftWarning) as rec:
        model, _ = ckpt.load_model(folder)
    assert len(rec) == 1  # one warning per load
    msg = str(rec[0].message)
    assert (model.cfg.key_mask, model.cfg.euler_steps, model.cfg.head_pool) == (False, 2, "mean")
    assert model.trunk.cfg.key_mask is False and model.cfg == trained
    for part in ("key_mask: checkpoint False vs preset True", "euler_steps: checkpoint 2 vs preset 4",
                 "head_pool: checkpoint 'mean' vs preset 'role'", str(folder)):
        assert part in msg, msg
    assert "steps:" not in msg.replace("euler_steps:", "")


def test_training_only_differences_are_used_silently(tmp_path):
    trained = get_config("debug", stage=2, steps=(1, 2, 3), lr=(1e-3, 1e-3, 1e-3), flow_draws=8, compose_samples=2,
                         demo_noise=0.1, demos_per_task=7, batch_size=3, stage2_trunk="full", seed=5)
    folder = _save_with_config(tmp_path, trained)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model, _ = ckpt.load_model(folder)
    assert model.cfg == trained and model.cfg.steps == (1, 2, 3) and isinstance(model.cfg.lr, tuple)


def test_old_meta_without_config_loads_with_the_preset(saved):
    with pytest.warns(ckpt.ConfigDriftWarning, match="records no config: the model is built from today's preset"):
        model, meta = ckpt.load_model(saved)
    assert "config" not in meta and model.cfg == variant(get_config("debug", stage=1), "V0")


def test_unknown_and_unrecorded_fields(tmp_path):
    def edit(c):
        c["retired_switch"] = 3  # a field today's Config no longer has
        del c["n_max"]  # an inference field an old meta did not record (the debug preset's differs from the default)
        del c["euler_steps"], c["pose_source"]  # fields at their Config default: the behaviour before they existed
        del c["flow_draws"], c["stage2_trunk"]  # training-only fields an old meta did not record

    folder = _save_with_config(tmp_path, get_config("debug", stage=1), edit=edit)
    with pytest.warns(ckpt.ConfigDriftWarning) as rec:
        model, _ = ckpt.load_model(folder)
    msg = str(rec[0].message)
    assert "does not know are ignored: ['retired_switch']" in msg
    assert "did not record keep today's preset value: ['n_max']" in msg
    assert "flow_draws" not in msg and "stage2_trunk" not in msg and "differ" not in msg
    assert model.cfg == get_config("debug", stage=1)

    def quiet(c):
        del c["flow_draws"], c["compose_samples"], c["demo_noise"], c["stage2_trunk"]  # the shipped lite metas

    folder = _save_with_config(tmp_path, get_config("debug", stage=1), "old", edit=quiet)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ckpt.load_model(folder)


def test_variant_and_stage_come_from_meta_and_a_bad_config_is_refused(tmp_path):
    v3 = variant(get_config("debug", stage=1), "V3")
    folder = _save_with_config(tmp_path, v3)
    meta = json.loads((folder / ckpt.META).read_text())
    meta["variant"] = "V3"
    (folder / ckpt.META).write_text(json.dumps(meta))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # V3's reset_hook=False is the variant's own value: no warning
        model, _ = ckpt.load_model(folder)
    assert model.cfg.reset_hook is False and model.cfg.stage == 1
    meta["config"]["head_pool"] = "max"
    (folder / ckpt.META).write_text(json.dumps(meta))
    with pytest.raises(ckpt.CheckpointError, match="records a config that today's Config refuses.*head_pool"):
        ckpt.load_model(folder)


def test_training_fields_are_config_fields():
    assert TRAINING_FIELDS <= {f.name for f in dataclasses.fields(Config)}
    assert not TRAINING_FIELDS & {"key_mask", "reset_hook", "se3_bias", "head_pool", "euler_steps", "role_attention",
                                  "chunk", "history", "use_slots", "use_world", "use_compose", "name"}


def test_a_field_added_later_loads_at_the_value_from_before_it_existed(tmp_path, monkeypatch):
    """An old meta.json lacks `past_action_tokens`: the checkpoint was trained with the past-action tokens, so it
    runs with them even where today's preset turns them off, and the warning says so."""
    from oawam_lite import config as config_mod

    folder = _save_with_config(tmp_path, get_config("debug", stage=1), edit=lambda c: c.pop("past_action_tokens"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model, _ = ckpt.load_model(folder)  # today's preset has them on too: nothing to say
    assert model.cfg.past_action_tokens is True
    monkeypatch.setitem(config_mod.PRESETS, "debug",
                        dataclasses.replace(config_mod.PRESETS["debug"], past_action_tokens=False))
    with pytest.warns(ckpt.ConfigDriftWarning, match="past_action_tokens: checkpoint True vs preset False"):
        model, _ = ckpt.load_model(folder)
    assert model.cfg.past_action_tokens is True


def test_set_inference_changes_the_sampler_not_the_weights(tmp_path):
    """A shipped checkpoint's action-head noise can change after training: meta.json records the new value and
    the change (old, new, why), the weights and their sha256 stay, the loaded model uses it; nothing else can."""
    folder = _save_with_config(tmp_path, get_config("debug", stage=2))
    before = json.loads((folder / ckpt.META).read_text())
    weights = (folder / ckpt.WEIGHTS).read_bytes()
    meta = ckpt.set_inference(folder, "measured better from A^0 = 0", flow_noise=0.0)
    assert (folder / ckpt.WEIGHTS).read_bytes() == weights
    assert meta["weights_sha256"] == before["weights_sha256"] and meta["config"]["flow_noise"] == 0.0
    change = meta["inference_changes"][-1]
    assert (change["field"], change["old"], change["new"]) == ("flow_noise", 1.0, 0.0)
    assert change["why"] == "measured better from A^0 = 0"
    with pytest.warns(ckpt.ConfigDriftWarning, match="flow_noise: checkpoint 0.0 vs preset 1.0"):
        model, _ = ckpt.load_model(folder)
    assert model.cfg.flow_noise == 0.0
    for bad, match in (({"key_mask": False}, "only the inference fields"), ({}, "only the inference fields"),
                       ({"flow_noise": 2.0}, "'flow_noise'")):
        with pytest.raises(ValueError, match=match):
            ckpt.set_inference(folder, "why", **bad)
    with pytest.raises(ValueError, match="needs a reason"):
        ckpt.set_inference(folder, " ", flow_noise=0.5)
    assert json.loads((folder / ckpt.META).read_text())["config"]["flow_noise"] == 0.0  # the refusals wrote nothing
    assert len(json.loads((folder / ckpt.META).read_text())["inference_changes"]) == 1
