"""Presets: the paper's dimensions, validation, did-you-mean, variants, the env-var reduced mode."""

import dataclasses

import pytest

from oawam_lite.config import PRESETS, get_config, preset_from_env, variant
from oawam_lite.vocab import TokenType, vocab_layout


def test_paper_dimensions():
    c = get_config("paper")
    assert (c.n_layers, c.hidden, c.n_heads, c.ffn, c.vocab_size) == (32, 4096, 32, 11008, 65536)
    assert (c.n_max, c.n_slots, c.history, c.chunk) == (16, 17, 4, 16)
    assert (c.slot_dim, c.raw_dim, c.addr_in_dim, c.n_codes, c.vq_codebook) == (320, 540, 512, 256, 8192)


def test_stage_batches_are_the_papers_global_batches():
    """App. G's global batch per stage (Stage 0 1024, Stage I 256, Stage II 128) in the paper preset; a preset without
    stage_batch takes batch_size in every stage; a bad value names the field."""
    paper = get_config("paper")
    assert [paper.batch_for(s) for s in (0, 1, 2)] == [1024, 256, 128]
    assert get_config("paper", stage=1).batch_for() == 256
    lite = get_config("lite")
    assert [lite.batch_for(s) for s in (0, 1, 2)] == [lite.batch_size] * 3
    assert get_config("lite", stage_batch=(0, 8, 0)).batch_for(1) == 8
    for bad in ((0, -1, 0), (0, 0), (1.5, 0, 0)):
        with pytest.raises(ValueError, match="stage_batch"):
            get_config("lite", stage_batch=bad)


def test_unknown_preset_suggests_closest():
    with pytest.raises(ValueError, match="Did you mean 'lite'"):
        get_config("lit")


def test_unknown_field_and_bad_values_name_the_field():
    with pytest.raises(ValueError, match="hiden"):
        get_config("lite", hiden=3)
    with pytest.raises(ValueError, match="'n_heads'"):
        get_config("lite", n_heads=5)
    with pytest.raises(ValueError, match="'stage'"):
        get_config("lite", stage=3)
    with pytest.raises(ValueError, match="'suites'"):
        get_config("lite", suites=("libero_99",))
    with pytest.raises(ValueError, match="'addr_dim'"):
        get_config("debug", addr_dim=64)
    with pytest.raises(ValueError, match="'flow_noise'"):
        get_config("lite", flow_noise=-0.5)


def test_action_head_noise_paper_and_lite():
    """The paper and debug presets integrate from App. D's A^0 ~ N(0, I); the lite preset from A^0 = 0 (a stated
    departure, docs/training.md); a checkpoint that does not record the field was measured with the paper's."""
    from oawam_lite.config import BEFORE_FIELD_EXISTED

    assert get_config("paper").flow_noise == 1.0 and get_config("debug").flow_noise == 1.0
    assert get_config("lite").flow_noise == 0.0 and BEFORE_FIELD_EXISTED["flow_noise"] == 1.0
    assert get_config("lite", flow_noise=0.5).flow_noise == 0.5


def test_presets_are_frozen_and_variants_derive():
    c = get_config("lite")
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.hidden = 1
    assert variant(c, "V1").key_mask is False and variant(c, "V1").reset_hook is True
    assert variant(c, "V2").key_mask is False and variant(c, "V2").reset_hook is False
    assert variant(c, "V3").key_mask is True and variant(c, "V3").reset_hook is False
    assert variant(c, "holistic").use_slots is False
    assert c.key_mask and c.reset_hook  # the preset itself is untouched
    with pytest.raises(ValueError, match="Did you mean 'V1'"):
        variant(c, "V11")


def test_preset_from_env(monkeypatch):
    monkeypatch.setenv("OAWAM_PRESET", "debug")
    assert preset_from_env() == "debug"
    monkeypatch.setenv("OAWAM_PRESET", "papr")
    with pytest.raises(ValueError, match="paper"):
        preset_from_env()


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_vocab_ranges_do_not_overlap(name):
    v = vocab_layout(get_config(name))
    ranges = [range(0, 3), v.vq_range, v.text_range, v.state_range, v.action_range, range(v.slot, v.act_q + 1)]
    ids = [i for r in ranges for i in r]
    assert len(ids) == len(set(ids)), "token ranges overlap"
    assert max(ids) < v.size
    assert len(TokenType) == 6


def test_paper_vocab_uses_chameleon_vq_range():
    # the real tokenizer's IMGIMG ids 4-8195 (the paper writes 3-8194; oawam_lite/vocab.py, tests/test_vocab.py)
    v = vocab_layout(get_config("paper"))
    assert (v.vq_range.start, v.vq_range.stop - 1, v.size) == (4, 8195, 65536)


def test_a_stage_batch_that_does_not_split_among_ranks_is_named(monkeypatch):
    """The divisibility check reads the stage's own batch: with stage_batch set, a count that does not split among
    the ranks is refused naming stage_batch[stage] (not batch_size, which that stage does not use)."""
    from oawam_lite import train as T

    class TwoRanks:
        world, rank, device, strategy = 2, 0, "cpu", "ddp"

    monkeypatch.setattr(T, "setup_distributed", lambda cfg, strategy: TwoRanks())
    cfg = get_config("debug", stage=1, stage_batch=(0, 5, 0))
    with pytest.raises(T.TrainError, match=r"stage_batch\[1\] = 5 .*stage_batch=\(0,4,0\)"):
        T.train(cfg, "V0", steps=1, dataset=[{"x": 0}] * 8)


def test_lite4_trains_lites_recipe_on_the_four_suites_from_lites_demos():
    from oawam_lite.config import SUITES, demo_source

    lite, lite4 = get_config("lite"), get_config("lite4")
    assert lite4.suites == SUITES and demo_source(lite4) == "lite" and demo_source(lite) == "lite"
    differ = {f.name for f in dataclasses.fields(lite) if getattr(lite, f.name) != getattr(lite4, f.name)}
    assert differ == {"name", "suites", "demo_preset"}  # the same model and updates: only what it trains on


def test_demo_preset_that_records_differently_or_does_not_exist_is_named():
    from oawam_lite.config import demo_source

    with pytest.raises(ValueError, match=r"demo_noise is 0.0 here and 0.15 in 'lite'"):
        demo_source(get_config("lite4", demo_noise=0.0))
    with pytest.raises(ValueError, match="Did you mean 'lite'"):
        demo_source(get_config("lite4", demo_preset="lit"))
