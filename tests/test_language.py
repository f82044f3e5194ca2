"""Tests of path T1 (noun phrases + relation graph), label embeddings and path T2 (text tokens)."""

import numpy as np
import pytest
import torch

from oawam_lite.config import SUITES, get_config
from oawam_lite.language import (
    UNKNOWN,
    LabelEncoder,
    LanguageError,
    TextTokenizer,
    disambiguate,
    noun_phrases,
    parse_bddl,
    parse_instruction,
    parse_relation,
    task_info,
)
from oawam_lite.vocab import vocab_layout

BDDL = """(define (problem t)
  (:language Pick the akita black bowl next to the ramekin and place it on the plate)
  (:fixtures
    main_table - table
    flat_stove_1 - flat_stove
  )
  (:objects
    akita_black_bowl_1 akita_black_bowl_2 - akita_black_bowl
    glazed_rim_porcelain_ramekin_1 - glazed_rim_porcelain_ramekin
    plate_1 - plate
  )
  (:obj_of_interest
    akita_black_bowl_1
    plate_1
  )
  (:goal
    (And (On akita_black_bowl_1 plate_1))
  )
)"""


def test_parse_bddl():
    b = parse_bddl(BDDL)
    assert b["objects"]["akita_black_bowl_2"] == "akita_black_bowl" and b["objects"]["main_table"] == "table"
    assert b["obj_of_interest"] == ("akita_black_bowl_1", "plate_1")
    assert b["goal"] == (("on", "akita_black_bowl_1", "plate_1"),)


def test_parse_instruction_json():
    p = parse_instruction("pick up the black bowl next to the ramekin and place it on the plate", parse_bddl(BDDL))
    assert p["noun_phrases"] == ["black bowl", "ramekin", "plate"]
    assert p["relations"] == ["next_to(black bowl, ramekin)", "on(black bowl, plate)"]
    assert p["goal_relations"] == ["on(black bowl, plate)"]
    assert (p["target"], p["reference"]) == ("black bowl", "plate")
    assert p["candidates"]["black bowl"] == ["akita_black_bowl_1", "akita_black_bowl_2"]
    assert p["instances"]["black bowl"] == "akita_black_bowl_1"  # pinned by obj_of_interest / goal
    assert "Qwen3-VL" in p["backend"]
    assert parse_relation("between(a b, c, d)") == ("between", ["a b", "c", "d"])


def test_instruction_naming_absent_object_raises():
    with pytest.raises(LanguageError, match="banana"):
        parse_instruction("pick up the banana and place it on the plate", parse_bddl(BDDL))
    with pytest.raises(LanguageError, match="no object"):
        parse_instruction("do something", parse_bddl(BDDL))


def test_disambiguate_at_t0_by_relation():
    b = parse_bddl(BDDL)
    b["obj_of_interest"], b["goal"] = (), ()  # without BDDL help the relation graph must decide
    p = parse_instruction("pick up the black bowl next to the ramekin and place it on the plate", b)
    assert p["instances"]["black bowl"] is None
    pos = {"akita_black_bowl_1": np.array([0.3, 0.0, 0.9]), "akita_black_bowl_2": np.array([-0.1, 0.2, 0.9]),
           "glazed_rim_porcelain_ramekin_1": np.array([-0.12, 0.25, 0.9]), "plate_1": np.array([0.0, -0.2, 0.9])}
    d = disambiguate(p, pos)
    assert d["black bowl"] == {"instance": "akita_black_bowl_2", "method": "relation"}
    assert d["ramekin"]["method"] == "unique"
    pos["glazed_rim_porcelain_ramekin_1"] = np.array([0.32, 0.02, 0.9])  # move the anchor: the choice follows
    assert disambiguate(p, pos)["black bowl"]["instance"] == "akita_black_bowl_1"
    with pytest.raises(LanguageError, match="none is in the scene"):
        disambiguate(p, {k: v for k, v in pos.items() if k != "plate_1"})


def test_all_libero_tasks_parse_and_ground_the_goal():
    for suite in SUITES:
        for i in range(10):
            info = task_info(suite, i)
            p = noun_phrases(suite, i)
            assert p["target"] in p["noun_phrases"], (suite, i)
            for ph in p["noun_phrases"]:
                assert set(p["candidates"][ph]) <= set(info.objects), (suite, i, ph)
            two = [g for g in info.goal if len(g) == 3]
            if two and p["instances"][p["target"]] is not None:  # the target names a goal predicate's object
                assert any(p["instances"][p["target"]] == g[1] for g in two), (suite, i)
    p = noun_phrases("libero_10", 4)  # left / right plate resolved through the goal predicates
    assert p["instances"]["left plate"] == "plate_1" and p["instances"]["right plate"] == "plate_2"
    assert noun_phrases("libero_spatial", 0)["relations"][0] == "between(black bowl, plate, ramekin)"


@pytest.fixture(scope="module")
def minilm():
    torch.set_num_threads(1)
    return LabelEncoder(get_config("debug"))


def test_minilm_label_embeddings(minilm):
    cfg = get_config("debug")
    assert "MiniLM" in minilm.backend
    e = minilm(["black bowl", "bowl", "ketchup", UNKNOWN])
    assert e.shape == (4, cfg.label_dim) and torch.isfinite(e).all()
    cos = torch.nn.functional.cosine_similarity
    assert cos(e[0], e[1], 0) > cos(e[0], e[2], 0)  # a real text encoder: related phrases are closer
    assert torch.equal(minilm(["bowl"])[0], e[1])  # cached, deterministic
    assert minilm([]).shape == (0, cfg.label_dim)


def test_other_label_backends():
    cfg = get_config("debug")
    le = LabelEncoder(cfg, backend="learned")
    assert torch.equal(le(["plate"]), LabelEncoder(cfg, backend="learned")(["plate"]))
    assert not torch.equal(le(["plate"]), le(["bowl"]))
    with pytest.raises(RuntimeError, match="t5"):
        LabelEncoder(cfg, backend="t5")


def test_text_tokenizer():
    cfg = get_config("debug")
    vl = vocab_layout(cfg)
    tok = TextTokenizer(cfg)
    ids = tok.encode("pick up the black bowl next to the banana")
    assert ids.shape == (cfg.text_max_len,) and ids.dtype == torch.long
    real = ids[ids != vl.pad]
    assert len(real) == 9 and ((real >= vl.text_start) & (real < vl.text_start + vl.n_text)).all()
    assert (ids[9:] == vl.pad).all()
    assert real[-1] == vl.text_start  # UNK
    assert tok.decode(tok.encode("put the bowl on the plate")) == "put the bowl on the plate"
    env_text = task_info("libero_spatial", 1).bddl_language  # the env's wording: "Pick the akita black bowl ..."
    assert "akita" in env_text and tok.encode(env_text).ne(vl.text_start).all()  # no UNK
    with pytest.warns(UserWarning, match="text_max_len"):
        tok.encode(" ".join(["bowl"] * (cfg.text_max_len + 3)))
    with pytest.raises(RuntimeError, match="chameleon"):
        TextTokenizer(cfg, backend="chameleon")
