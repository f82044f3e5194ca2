"""Tests of path T1 (noun phrases + relation graph), label embeddings and path T2 (text tokens)."""

import warnings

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


def test_instruction_naming_no_object_raises():
    # (was test_instruction_naming_absent_object_raises: "the banana" raised; it now gets the unknown label,
    # see test_phrase_naming_nothing_gets_unknown_label)
    with pytest.raises(LanguageError, match="no object"):
        parse_instruction("do something", parse_bddl(BDDL))
    with pytest.raises(LanguageError, match="empty instruction"):
        parse_instruction("  ", parse_bddl(BDDL))
    with pytest.warns(UserWarning, match="banana"), pytest.raises(LanguageError, match="unknown phrases"):
        parse_instruction("fetch the banana", parse_bddl(BDDL))  # the only phrase names nothing: no target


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
    # a phrase whose instances are all absent from the scene gets the unknown label (it used to raise)
    with pytest.warns(UserWarning, match="'plate'.*none of which is in the scene"):
        d = disambiguate(p, {k: v for k, v in pos.items() if k != "plate_1"})
    assert "plate" not in d and p["unknown"] == {"plate": UNKNOWN} and "plate" not in p["noun_phrases"]
    assert (p["target"], p["reference"]) == ("black bowl", "ramekin") and d["black bowl"]["method"] == "relation"
    with pytest.raises(LanguageError, match="none is in the scene"):  # nothing of the instruction is there
        disambiguate(p, {"plate_1": pos["plate_1"]})


def test_side_adjectives_pick_by_image_column():
    """libero_10 task 4 without its BDDL goal: "the left plate" and "the right plate" share one head noun. The
    parser alone cannot tell them apart; the first image can (the viewer's left and right)."""
    text = "put the white mug on the left plate and put the yellow and white mug on the right plate"
    p = parse_instruction(text, MUGS)
    assert p["instances"]["left plate"] is None and p["instances"]["right plate"] is None
    cols = {"plate_1": 12.0, "plate_2": 50.0, "porcelain_mug_1": 30.0, "white_yellow_mug_1": 20.0}
    d = disambiguate(p, MUG_POS, image_x=cols)
    assert d["left plate"] == {"instance": "plate_1", "method": "side"}
    assert d["right plate"] == {"instance": "plate_2", "method": "side"}
    cols["plate_1"], cols["plate_2"] = 55.0, 3.0  # swap the plates in the picture: the choice follows
    d = disambiguate(p, MUG_POS, image_x=cols)
    assert (d["left plate"]["instance"], d["right plate"]["instance"]) == ("plate_2", "plate_1")
    # one plate unseen at t=0: the image cannot rank them, so the old fallback warns
    with pytest.warns(UserWarning) as rec:
        disambiguate(p, MUG_POS, image_x={"plate_1": 12.0})
    said = " ".join(str(w.message) for w in rec)
    assert "'left plate' is ambiguous" in said and "'right plate' is ambiguous" in said
    # a BDDL pin still wins over the picture
    q = parse_instruction(text, task_info("libero_10", 4))
    assert q["instances"]["left plate"] == "plate_1"
    assert disambiguate(q, MUG_POS, image_x={"plate_1": 60.0, "plate_2": 1.0})["left plate"]["instance"] == "plate_1"


# ---- unseen wordings (none of them from the language perturbation's templates) -------------------
POS = {"akita_black_bowl_1": np.array([0.3, 0.0, 0.9]), "akita_black_bowl_2": np.array([-0.1, 0.2, 0.9]),
       "glazed_rim_porcelain_ramekin_1": np.array([-0.12, 0.25, 0.9]), "plate_1": np.array([0.0, -0.2, 0.9]),
       "flat_stove_1": np.array([0.4, 0.3, 0.9])}
MUGS = {"objects": {"porcelain_mug_1": "porcelain_mug", "red_coffee_mug_1": "red_coffee_mug",
                    "white_yellow_mug_1": "white_yellow_mug", "plate_1": "plate", "plate_2": "plate"},
        "obj_of_interest": (), "goal": ()}
MUG_POS = {"porcelain_mug_1": np.array([0.1, 0.1, 0.9]), "red_coffee_mug_1": np.array([-0.1, 0.1, 0.9]),
           "white_yellow_mug_1": np.array([0.0, -0.1, 0.9]), "plate_1": np.array([0.2, -0.2, 0.9]),
           "plate_2": np.array([-0.2, -0.2, 0.9])}


def _free_bddl():
    """The test BDDL without obj_of_interest and goal: only the instruction and the scene decide."""
    b = parse_bddl(BDDL)
    b["obj_of_interest"], b["goal"] = (), ()
    return b


def _grounded(instruction, bddl, positions=POS):
    """(parse, target instance, reference instance) at t=0, as EpisodePerception.reset grounds them.
    An unknown-label warning fails the test: a wording that names scene objects names no unknown phrase."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="phrase .* is ambiguous")  # two plates, no BDDL goal: fine
        warnings.filterwarnings("error", message=".*'<unknown>' label")
        p = parse_instruction(instruction, bddl)
        d = disambiguate(p, positions)
    ref = d[p["reference"]]["instance"] if p["reference"] else None
    return p, d[p["target"]]["instance"], ref


def test_unseen_colour_and_position_adjectives_ground_by_head_noun():
    p, target, ref = _grounded("lift the crimson bowl next to the ramekin and rest it on the plate", _free_bddl())
    assert p["noun_phrases"] == ["crimson bowl", "ramekin", "plate"]
    assert p["relations"][0] == "next_to(crimson bowl, ramekin)"
    assert target == "akita_black_bowl_2"  # the bowl beside the ramekin (no BDDL goal: the relation decides)
    p, target, ref = _grounded("lift the rearmost bowl next to the stove and rest it on the plate", _free_bddl())
    assert p["target"] == "rearmost bowl" and target == "akita_black_bowl_1"  # the bowl beside the stove
    p, target, ref = _grounded("set the red mug down on the leftmost plate", MUGS, MUG_POS)
    assert (p["target"], p["reference"]) == ("red mug", "leftmost plate")
    assert p["candidates"]["red mug"] == ["red_coffee_mug_1"] and target == "red_coffee_mug_1"


def test_counted_plurals_ground_by_head_noun():
    p, target, ref = _grounded("of the two bowls, move one onto the plate", parse_bddl(BDDL))
    assert p["noun_phrases"] == ["bowls", "plate"]
    assert p["candidates"]["bowls"] == ["akita_black_bowl_1", "akita_black_bowl_2"]
    assert (target, ref) == ("akita_black_bowl_1", "plate_1")  # the BDDL's goal object
    p, target, ref = _grounded("carry the red mug over to the 2 plates", MUGS, MUG_POS)
    assert p["noun_phrases"] == ["red mug", "plates"] and p["candidates"]["plates"] == ["plate_1", "plate_2"]
    assert target == "red_coffee_mug_1"


def test_compound_colours_ground_by_head_noun():
    p, target, ref = _grounded("put the dark-blue bowl on the blue-green plate", parse_bddl(BDDL))
    assert p["noun_phrases"] == ["dark-blue bowl", "blue-green plate"]
    assert p["goal_relations"] == ["on(dark-blue bowl, blue-green plate)"]
    assert (target, ref) == ("akita_black_bowl_1", "plate_1")
    p, target, _ = _grounded("place the yellow-white mug on a plate", MUGS, MUG_POS)
    assert p["candidates"]["yellow-white mug"] == ["white_yellow_mug_1"]  # not the "white mug" (porcelain)
    assert target == "white_yellow_mug_1"


def test_possessives_ground_by_head_noun():
    p, target, ref = _grounded("grab the robot's nearest bowl and drop it on the chef's plate", parse_bddl(BDDL))
    assert p["noun_phrases"] == ["nearest bowl", "plate"]  # the possessors name no slot
    assert (target, ref) == ("akita_black_bowl_1", "plate_1") and p["unknown"] == {}


def test_extra_words_around_the_request_are_no_objects():
    p, target, ref = _grounded("when you have a moment, kindly pick the black bowl and put it on the plate",
                               parse_bddl(BDDL))
    assert p["noun_phrases"] == ["black bowl", "plate"] and (target, ref) == ("akita_black_bowl_1", "plate_1")
    with pytest.warns(UserWarning, match="'kitchen'"):  # a setting noun the parser does not know: a warning only
        p = parse_instruction("honestly, the kitchen looks messy; still, put the black bowl on the plate",
                              parse_bddl(BDDL))
    assert p["unknown"] == {"kitchen": UNKNOWN}
    assert disambiguate(p, POS)[p["target"]]["instance"] == "akita_black_bowl_1"


def test_phrase_naming_nothing_gets_unknown_label():
    with pytest.warns(UserWarning, match=r"'purple teapot' names no object.*'<unknown>' label"):
        p = parse_instruction("pick up the purple teapot and place it on the plate", parse_bddl(BDDL))
    assert p["unknown"] == {"purple teapot": UNKNOWN}
    assert p["noun_phrases"] == ["plate"] and "purple teapot" not in p["candidates"]
    assert (p["target"], p["reference"]) == ("plate", None)  # the episode still has a target slot
    assert disambiguate(p, POS) == {"plate": {"instance": "plate_1", "method": "unique"}}
    with pytest.warns(UserWarning, match="'banana'"):
        p = parse_instruction("put the bowl next to the banana and then on the plate", parse_bddl(BDDL))
    assert p["noun_phrases"] == ["bowl", "plate"] and p["unknown"] == {"banana": UNKNOWN}
    assert (p["instances"][p["target"]], p["instances"][p["reference"]]) == ("akita_black_bowl_1", "plate_1")


def test_every_language_perturbation_parses():
    """Every template of every level of the language axis, on every task's instructions (the benchmark's
    and the BDDL's, which the env reports), parses without an exception and grounds the same objects."""
    from oawam_lite.sim import perturb

    n = 0
    for suite in SUITES:  # libero_object and the three other suites
        for i in range(10):
            info = task_info(suite, i)
            for source in dict.fromkeys([info.language, info.bddl_language]):
                base = parse_instruction(source, info)
                texts = set()
                for level in perturb.LEVELS["language"]:
                    texts |= {perturb.paraphrase(source, level, seed) for seed in range(8)}
                    if level in perturb.PREFIX:  # all prefix x suffix templates, around the level's verb synonyms
                        core = perturb.paraphrase(source, 1 if level == 3 else 2, 0)
                        texts |= {pre + core + suf for pre in perturb.PREFIX[level] for suf in perturb.SUFFIX[level]}
                for text in sorted(texts):
                    p = parse_instruction(text, info)
                    assert p["noun_phrases"] == base["noun_phrases"], (suite, i, text)
                    assert p["instances"][p["target"]] == base["instances"][base["target"]], (suite, i, text)
                    assert p["reference"] == base["reference"], (suite, i, text)
                    n += 1
    assert n > 40 * 20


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


def test_label_embedding_depends_on_the_phrase_alone():
    """Not on the other phrases embedded with it or before it (an episode's labels must not depend on the
    tasks a worker ran earlier: the reproduction check re-runs episodes one by one)."""
    torch.set_num_threads(1)
    cfg = get_config("debug")
    alone = LabelEncoder(cfg)(["alphabet soup"])[0]
    crowded = LabelEncoder(cfg)(["the cream cheese box on the left of the basket", "alphabet soup", "bbq sauce"])[1]
    assert torch.equal(alone, crowded)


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
