"""Tests of checkpoints: round trip (fp32 and fp16), preset and shape mismatch messages, corrupted and
truncated files, atomic writes, data-statistics check."""

import json

import pytest
import torch

from oawam_lite import checkpoint as ckpt
from oawam_lite.config import get_config, variant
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
