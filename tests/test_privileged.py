"""The privileged-perception switches (cfg.pose_source, slot_source, roles_from; perception.py docstring,
docs/design.md "Privileged perception switches"): the defaults give exactly today's tensors, and each
non-privileged setting gives what a real perception stack would find."""

import copy
import dataclasses
import importlib.util
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from oawam_lite.config import TRAINING_FIELDS, get_config
from oawam_lite.dataset import fake_episode, perceive_episode
from oawam_lite.language import LabelEncoder, instruction_roles, parse_instruction, without_goal
from oawam_lite.perception import EpisodePerception, backproject, camera_position, normalize_camera_position
from oawam_lite.vq import LiteVQ

ROOT = Path(__file__).resolve().parents[1]
BEFORE = "a1621b4"  # the last commit before the switches: its perception.py is today's default path
SWITCHES = {"pose_source": ("sim", "camera"), "slot_source": ("sim", "visible"), "roles_from": ("bddl", "instruction")}


@pytest.fixture(scope="module")
def parts():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg = get_config("debug")
    return cfg, LiteVQ(cfg).eval(), LabelEncoder(cfg, backend="learned")


def _per(parts, **switches):
    cfg, vq, lab = parts
    return EpisodePerception(dataclasses.replace(cfg, **switches), vq, lab)


def _old_perception():
    """perception.py as it was before the switches (from git), imported inside the package."""
    try:
        src = subprocess.run(["git", "show", f"{BEFORE}:oawam_lite/perception.py"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip(f"git history with commit {BEFORE} is not available")
    name = "oawam_lite._perception_before_switches"
    spec = importlib.util.spec_from_loader(name, loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "oawam_lite"
    sys.modules[name] = mod
    exec(compile(src.replace("_register_exercises()\n", ""), f"{BEFORE}:perception.py", "exec"), mod.__dict__)
    return mod


def _assert_same(new: dict, old: dict, where: str) -> None:
    assert set(new) == set(old), where
    for k in new:
        a, b = np.asarray(new[k]), np.asarray(old[k])
        assert a.dtype == b.dtype and a.shape == b.shape, f"{where} '{k}': {a.dtype}{a.shape} vs {b.dtype}{b.shape}"
        assert np.array_equal(a, b), f"{where} '{k}': not bit-identical to the code before the switches"


# ---- config -------------------------------------------------------------------------------------
def test_config_defaults_validation_and_not_training_only():
    for name in ("debug", "lite", "paper"):
        c = get_config(name)
        assert (c.pose_source, c.slot_source, c.roles_from) == ("sim", "sim", "bddl")
    for field, valid in SWITCHES.items():
        assert field not in TRAINING_FIELDS  # they change what the model sees: a checkpoint difference warns
        for v in valid:
            assert getattr(get_config("debug", **{field: v}), field) == v
        with pytest.raises(ValueError, match=f"config field '{field}'.*'{valid[0]}' or '{valid[1]}'.*'bogus'"):
            get_config("debug", **{field: "bogus"})


# ---- the defaults are today's tensors -----------------------------------------------------------
@pytest.mark.parametrize("preset", ["debug", "lite"])
def test_defaults_are_bit_identical_to_before(preset):
    old = _old_perception()
    torch.manual_seed(0)
    cfg = get_config(preset)
    vq, lab = LiteVQ(cfg).eval(), LabelEncoder(cfg, backend="learned")  # the label backend is not what changed
    ep = fake_episode(cfg, n_frames=6, seed=1, n_objects=5)
    ep["obs"][0]["seg"][ep["obs"][0]["seg"] == 3] = 0  # one object unseen at t=0: the default keeps its slot
    new = perceive_episode(EpisodePerception(cfg, vq, lab), ep["obs"], bddl=ep["bddl"])
    ref = perceive_episode(old.EpisodePerception(cfg, vq, lab), ep["obs"], bddl=ep["bddl"])
    _assert_same(new, ref, preset)
    # a depth in the obs (a camera-mode env's) changes nothing in the default setting
    deep = fake_episode(cfg, n_frames=6, seed=1, n_objects=5, depth=True)
    for a, b in zip(deep["obs"], ep["obs"], strict=True):
        a["seg"] = b["seg"]
    _assert_same(perceive_episode(EpisodePerception(cfg, vq, lab), deep["obs"], bddl=ep["bddl"]), ref, preset + " +depth")


def test_fake_episode_without_depth_is_unchanged(parts):
    cfg = parts[0]
    a, b = fake_episode(cfg, seed=3), fake_episode(cfg, seed=3, depth=True)
    for oa, ob in zip(a["obs"], b["obs"], strict=True):
        assert "agentview_depth" not in oa and set(ob) - set(oa) == {"agentview_depth", "agentview_intrinsics"}
        assert all(np.array_equal(np.asarray(oa[k]), np.asarray(ob[k])) for k in ("agentview_rgb", "seg", "state"))
    np.testing.assert_array_equal(a["actions"], b["actions"])


def test_default_env_builds_no_depth():
    from types import SimpleNamespace

    from oawam_lite.sim.env import LiberoEnv

    me = SimpleNamespace(camera_size=64, bddl_file="x.bddl", cameras=True, wrist=False, depth=False,
                         env_extra={})
    assert "camera_depths" not in LiberoEnv.env_kwargs(me)
    me.depth = True
    assert LiberoEnv.env_kwargs(me)["camera_depths"] == [True]


# ---- pose_source ---------------------------------------------------------------------------------
def test_backprojection_and_camera_box():
    K = np.array([[64.0, 0, 32], [0, 64.0, 32], [0, 0, 1]])
    depth = np.full((64, 64), 2.0)
    pts = backproject(depth, K)
    np.testing.assert_allclose(pts[31:33, 31:33].reshape(-1, 3).mean(0), [0, 0, 2.0], atol=1e-12)  # optical axis
    m = np.zeros((64, 64), bool)
    m[10:14, 40:44] = True  # centre at pixel (12, 42): x = (42 - 32) / 64 * 2, y = (12 - 32) / 64 * 2
    np.testing.assert_allclose(camera_position(pts, m), [0.3125, -0.625, 2.0])
    assert camera_position(pts, np.zeros((64, 64), bool)) is None
    np.testing.assert_allclose(normalize_camera_position([0.0, 0.0, 1.2]), [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(normalize_camera_position([9.0, -9.0, 0.0]), [1, -1, -1])


def test_camera_poses_on_a_fake_episode(parts):
    cfg = parts[0]
    ep = fake_episode(cfg, n_frames=4, seed=0, depth=True)
    per = _per(parts, pose_source="camera")
    f = per.reset(ep["obs"][0], bddl=ep["bddl"])
    sim = _per(parts).reset(ep["obs"][0], bddl=ep["bddl"])
    torch.testing.assert_close(f["pose"][0], sim["pose"][0])  # the robot slot: proprioception, as before
    for k in (1, 2):  # the virtual camera looks down from 1 m: camera x = world y, camera y = world x
        name = per.slot_names[k]
        xyz = ep["obs"][0]["object_poses"][name][:3]
        want = normalize_camera_position([0.95 * xyz[1], 0.95 * xyz[0], 0.95])
        np.testing.assert_allclose(f["pose"][k, :3].numpy(), want, atol=0.05)
        assert torch.all(f["pose"][k, 3:] == 0)  # no orientation estimate
    # an object whose mask empties gets the zero pose (no estimate), flagged not visible
    obs = copy.deepcopy(ep["obs"][1])
    obs["seg"][obs["seg"] == ep["obs"][1]["seg_names"].index(per.slot_names[2])] = 0
    g = per.frame(obs)
    assert not g["visible"][2] and torch.all(g["pose"][2] == 0) and g["visible"][1]
    # without the depth render, a clear error
    with pytest.raises(ValueError, match="pose_source='camera' needs 'agentview_depth'"):
        _per(parts, pose_source="camera").reset(fake_episode(cfg, n_frames=1)["obs"][0], bddl=ep["bddl"])


# ---- slot_source ---------------------------------------------------------------------------------
def test_visible_slots_drop_an_object_unseen_in_the_first_frame(parts):
    cfg = parts[0]
    ep = fake_episode(cfg, n_frames=3, seed=0, n_objects=4)
    obs = copy.deepcopy(ep["obs"])
    names = obs[0]["seg_names"]
    hidden = "milk_1"  # a distractor
    obs[0]["seg"][obs[0]["seg"] == names.index(hidden)] = 0
    sim, vis = _per(parts), _per(parts, slot_source="visible")
    fs = sim.reset(obs[0], bddl=ep["bddl"])
    vis.reset(obs[0], bddl=ep["bddl"])
    assert hidden in sim.slot_names and not fs["visible"][sim.slot_names.index(hidden)]
    assert hidden not in vis.slot_names and vis.valid.sum() == sim.valid.sum() - 1
    assert vis.slot_names[1:3] == sim.slot_names[1:3] and list(vis.role_target) == list(sim.role_target)
    # it stays without a slot when it shows up later (slots are fixed at t=0)
    assert hidden not in vis.slot_names and vis.frame(obs[1])["valid"].sum() == vis.valid.sum()
    # a named object unseen at t=0: its phrase names nothing the segmenter found -> the unknown label
    obs0 = copy.deepcopy(ep["obs"][0])
    obs0["seg"][obs0["seg"] == names.index("basket_1")] = 0
    with pytest.warns(UserWarning, match="basket"):
        _per(parts, slot_source="visible").reset(obs0, bddl=ep["bddl"])
    p = _per(parts, slot_source="visible")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p.reset(obs0, bddl=ep["bddl"])
    assert "basket_1" not in p.slot_names and p.role_target[1] == -1


# ---- roles_from ----------------------------------------------------------------------------------
def test_instruction_roles_equal_the_bddl_roles_on_libero_object():
    pytest.importorskip("libero")
    from oawam_lite.language import task_info

    for k in range(10):
        info = task_info("libero_object", k)
        bddl = parse_instruction(info.language, info)
        instr = parse_instruction(info.language, without_goal(info))
        assert bddl["reference"] == "basket" and instruction_roles(instr) == (bddl["target"], bddl["reference"])
        assert instr["goal_relations"] == [] and not any(v for p, v in instr["instances"].items()
                                                          if len(instr["candidates"][p]) > 1)


def test_instruction_roles_where_the_instruction_is_ambiguous():
    objects = {"akita_black_bowl_1": "akita_black_bowl", "wooden_cabinet_1": "wooden_cabinet",
               "flat_stove_1": "flat_stove", "moka_pot_1": "moka_pot", "plate_1": "plate",
               "cookies_1": "cookies"}
    vocab = {"objects": objects, "obj_of_interest": (), "goal": ()}

    def roles(text):
        return instruction_roles(parse_instruction(text, vocab))

    assert roles("pick up the black bowl on the cookie box and place it on the plate") == ("black bowl", "plate")
    # the placement is in words the parser reads as no relation: the order of mention decides
    assert roles("open the top drawer and put the bowl inside") == ("top drawer", "bowl")
    assert roles("turn on the stove and put the moka pot on it") == ("stove", "moka pot")
    assert roles("turn on the stove") == ("stove", None)
    # against the BDDL goal, which says which is the target
    goal = {"objects": objects, "obj_of_interest": ("akita_black_bowl_1", "wooden_cabinet_1"),
            "goal": (("open", "wooden_cabinet_1_top_region"), ("in", "akita_black_bowl_1", "wooden_cabinet_1_top_region"))}
    p = parse_instruction("open the top drawer and put the bowl inside", goal)
    assert (p["target"], p["reference"]) == ("bowl", "top drawer")


def test_instruction_roles_in_perception(parts):
    cfg = parts[0]
    ep = fake_episode(cfg, n_frames=2, seed=0, n_objects=4)
    bd, ins = _per(parts), _per(parts, roles_from="instruction")
    bd.reset(ep["obs"][0], bddl=ep["bddl"])
    ins.reset(ep["obs"][0], bddl=ep["bddl"])
    assert ins.slot_names == bd.slot_names and list(ins.role_target) == list(bd.role_target) == [1, 2]
    assert ins.parse["goal_relations"] == [] and bd.parse["goal_relations"]
    # an instruction naming the basket first: the BDDL goal still makes the ketchup the target, the
    # instruction alone makes the basket it (order of mention), the ketchup the reference
    text = "next to the basket pick up the ketchup"
    bd.reset(ep["obs"][0], bddl=ep["bddl"], instruction=text)
    ins.reset(ep["obs"][0], bddl=ep["bddl"], instruction=text)
    assert bd.slot_names[1:3] == ["ketchup_1", "basket_1"] and ins.slot_names[1:3] == ["basket_1", "ketchup_1"]
    # two candidates and no relation: the first one, with a warning (the BDDL would have pinned it)
    two = copy.deepcopy(ep["bddl"])
    two["objects"] = {**two["objects"], "ketchup_2": "ketchup"}
    obs = copy.deepcopy(ep["obs"][0])
    obs["object_poses"]["ketchup_2"] = obs["object_poses"]["milk_1"]
    obs["seg_names"] = [n if n != "milk_1" else "ketchup_2" for n in obs["seg_names"]]
    with pytest.warns(UserWarning, match="ambiguous"):
        ins.reset(obs, bddl=two, instruction="pick up the ketchup")
    assert ins.slot_names[1] == "ketchup_1" and ins.role_target[1] == -1


# ---- train / serve parity of the new settings ----------------------------------------------------
@pytest.mark.parametrize("switches", [{"pose_source": "camera"}, {"slot_source": "visible"},
                                      {"roles_from": "instruction"},
                                      {"pose_source": "camera", "slot_source": "visible", "roles_from": "instruction"}])
def test_online_path_replays_into_training_samples(parts, switches):
    """tests/test_policy.py's no-skew test with the non-privileged settings: the online path and the cache
    read the same switch, so a replayed demo gives its training samples' model inputs."""
    from oawam_lite.dataset import collate, fit_stats, make_sample, normalize_action
    from oawam_lite.language import TextTokenizer
    from oawam_lite.model import OAWAM
    from oawam_lite.policy import OAWAMPolicy

    torch.manual_seed(0)
    cfg = dataclasses.replace(parts[0], label_encoder="learned", **switches)
    ep = fake_episode(cfg, n_frames=8, seed=2, n_objects=4, depth=True)
    ep["obs"][0]["seg"][ep["obs"][0]["seg"] == ep["obs"][0]["seg_names"].index("milk_1")] = 0
    stats = fit_stats([ep["actions"]], [np.stack([o["state"] for o in ep["obs"]])])
    per = EpisodePerception(cfg, LiteVQ(cfg).eval(), parts[2])
    cached = perceive_episode(per, ep["obs"], bddl=ep["bddl"], instruction=ep["instruction"])
    cached["actions"] = ep["actions"]
    if "slot_source" in switches:
        assert cached["valid"].sum() == 4  # robot, ketchup, basket, butter: the milk was unseen at t=0
    text_ids = TextTokenizer(cfg).encode(ep["instruction"])
    reset = per.reset
    per.reset = lambda obs, suite, task_id: reset(obs, bddl=ep["bddl"])
    pol = OAWAMPolicy(OAWAM(cfg), cfg, stats, per, replan=1)
    pol.reset(ep["obs"][0], "libero_object", 0)
    demo_norm = normalize_action(ep["actions"], stats)
    for t, obs in enumerate(ep["obs"]):
        pol.select_action(obs)
        pol.act_window[-1] = demo_norm[t]
    keys = ("input_ids", "slot_raw", "slot_addr_in", "slot_valid", "slot_role", "slot_pose", "role_target",
            "distractor_mask")
    for rec in pol.records:
        want = collate([make_sample(cfg, cached, rec["t"], stats, text_ids)], cfg)
        for k in keys:
            got, exp = rec["batch"][k], want[k]
            if got.dtype.is_floating_point:
                assert float((got - exp).abs().max()) <= 1e-5, (rec["t"], k)
            else:
                assert torch.equal(got, exp), (rec["t"], k)


# ---- the simulator -------------------------------------------------------------------------------
@pytest.mark.sim
def test_libero_camera_poses_move_with_the_camera_sim_poses_do_not(parts):
    """One libero_object env with depth: the default perception of a real frame is today's (bit-identical),
    replayed states give the live depth (the cache's path), the camera estimate back-projects onto the object, moves under a camera perturbation while the
    simulator pose stays, and the instruction roles equal the BDDL roles."""
    from oawam_lite.dataset import render_depths
    from oawam_lite.sim import perturb
    from oawam_lite.sim.env import LiberoEnv

    old = _old_perception()
    cfg, vq, lab = parts
    env = LiberoEnv("libero_object", 0, cfg, wrist=False, depth=True)
    try:
        obs0 = env.reset(init_state=0)
        K0, pose0 = obs0["agentview_intrinsics"], env.camera_pose()
        # the cache's depth of a demo (replayed recorded states) is the live env's
        D, K = render_depths(env, env.get_flat_state()[None], obs0["seg"][None])
        np.testing.assert_array_equal(D[0], obs0["agentview_depth"])
        np.testing.assert_array_equal(K, K0)
        perturb.apply(env, "camera", 3, seed=0)
        obs1 = env.reset(init_state=0)
        pose1 = env.camera_pose()
    finally:
        env.close()
    assert obs0["agentview_depth"].shape == (cfg.camera_size,) * 2 and np.isfinite(obs0["agentview_depth"]).all()
    np.testing.assert_array_equal(obs1["agentview_intrinsics"], K0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # more objects than the debug preset's N_max: distractors dropped
        _assert_same(EpisodePerception(cfg, vq, lab).reset(obs0, "libero_object", 0),
                     old.EpisodePerception(cfg, vq, lab).reset(obs0, "libero_object", 0), "libero frame")
        out = {}
        for src in ("sim", "camera"):
            for name, obs in (("before", obs0), ("after", obs1)):
                p = _per(parts, pose_source=src)
                f = p.reset(obs, "libero_object", 0)
                out[src, name] = (p.slot_names, f)
        ins = _per(parts, roles_from="instruction")
        ins.reset(obs0, "libero_object", 0)
    names, f = out["camera", "before"]
    assert names == out["sim", "before"][0] and names[1:3] == ["alphabet_soup_1", "basket_1"]
    assert ins.slot_names == names and list(ins.role_target) == [1, 2]
    # the estimate is on the object: back to the world with the true camera pose, within a few cm
    pts = backproject(obs0["agentview_depth"], K0)
    seg_id = obs0["seg_names"].index("alphabet_soup_1")
    world = pose0[:3, :3] @ camera_position(pts, obs0["seg"] == seg_id) + pose0[:3, 3]
    assert np.linalg.norm(world - obs0["object_poses"]["alphabet_soup_1"][:3]) < 0.05
    # the camera moved: camera poses move, simulator poses do not
    assert not np.allclose(pose0, pose1)
    names1, f1 = out["camera", "after"]  # (the distractors kept may differ: the camera estimates rank them)
    assert names1[1:3] == names[1:3]
    both = [(k, names1.index(n)) for k, n in enumerate(names) if k and n in names1 and bool(f["visible"][k])
            and bool(f1["visible"][names1.index(n)])]
    assert len(both) >= 2, both
    moved = torch.stack([(f1["pose"][j, :3] - f["pose"][k, :3]).norm() for k, j in both])
    assert (moved > 0.05).all(), moved
    torch.testing.assert_close(out["sim", "after"][1]["pose"], out["sim", "before"][1]["pose"], atol=1e-6, rtol=0)


# ---- same_inputs: which episodes a switch acting at reset changes ---------------------------------------------
def test_same_inputs_state_differs_only_where_the_switch_acts(parts):
    from oawam_lite.same_inputs import differences, episode_state

    cfg = parts[0]
    ep = fake_episode(cfg, n_frames=2, seed=1, n_objects=4)
    obs = copy.deepcopy(ep["obs"][0])
    sim, vis = _per(parts), _per(parts, slot_source="visible")
    sim.reset(obs, bddl=ep["bddl"])
    vis.reset(obs, bddl=ep["bddl"])
    assert differences(episode_state(sim), episode_state(vis)) == []  # every object seen: the same episode state
    names = obs["seg_names"]
    obs["seg"][obs["seg"] == names.index("milk_1")] = 0
    sim.reset(obs, bddl=ep["bddl"])
    vis.reset(obs, bddl=ep["bddl"])
    assert "slot_names" in differences(episode_state(sim), episode_state(vis))
    state = episode_state(sim)
    other = dict(state, addr_in=state["addr_in"] + 1)
    assert differences(state, other) == ["addr_in"]


def _inputs_csv(tmp_path, differs):
    import pandas as pd

    from oawam_lite.same_inputs import COLUMNS

    rows = [dict(setting="slot_source=visible", against="privileged", where="demo", suite="libero_object", task=0, axis="none", level=0,
                 episode=f"t0:{i}", differs=d, unseen="", warning="") for i, d in enumerate(differs)]
    rows.append(dict(setting="slot_source=visible", against="privileged", where="eval", suite="libero_object", task=0, axis="camera", level=3,
                     episode=0, differs="slot_names", unseen="butter_1", warning=""))
    path = tmp_path / "inputs.csv"
    pd.DataFrame(rows, columns=COLUMNS).to_csv(path, index=False)
    return path


def test_relabel_ships_privileged_weights_only_where_no_training_demo_differs(tmp_path):
    from oawam_lite import checkpoint as ckpt
    from oawam_lite.model import OAWAM
    from oawam_lite.same_inputs import relabel

    cfg = get_config("debug", stage=2)
    torch.manual_seed(0)
    meta = {"preset": "debug", "variant": "V0", "stage": 2, "step": 1, "config": dataclasses.asdict(cfg)}
    src = ckpt.save(tmp_path / "priv", OAWAM(cfg).state_dict(), meta)
    switch = {"slot_source": "visible"}
    with pytest.raises(ValueError, match="1 of 2 training demos read other inputs under slot_source=visible than "
                                         "under privileged"):
        relabel(src, tmp_path / "bad", switch, _inputs_csv(tmp_path, ["", "slot_names"]))
    assert not (tmp_path / "bad").exists()
    dst = relabel(src, tmp_path / "vis", switch, _inputs_csv(tmp_path, ["", ""]))
    new, old = ckpt.read_meta(dst), ckpt.read_meta(src)
    assert new["weights_sha256"] == old["weights_sha256"] and ckpt._sha256(dst / ckpt.WEIGHTS) == old["weights_sha256"]
    assert new["config"]["slot_source"] == "visible" and old["config"]["slot_source"] == "sim"
    assert new["relabeled"]["demos"] == 2 and new["relabeled"]["from"] == str(src)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loaded, _ = ckpt.load_model(dst)
    assert loaded.cfg.slot_source == "visible"  # the evaluation perceives with the switch
    with pytest.raises(FileExistsError):
        relabel(src, dst, switch, _inputs_csv(tmp_path, ["", ""]))
    with pytest.raises(ValueError, match="already trained with slot_source=visible"):
        relabel(dst, tmp_path / "again", switch, _inputs_csv(tmp_path, ["", ""]))


def test_matches_counts_only_unchanged_episodes(tmp_path):
    import pandas as pd

    from oawam_lite.same_inputs import matches

    inputs = pd.read_csv(_inputs_csv(tmp_path, [""]), keep_default_na=False)
    inputs = pd.concat([inputs, inputs.iloc[[-1]].assign(episode=1, differs="", unseen="")], ignore_index=True)
    key = dict(task=0, axis="camera", level=3)
    ref = pd.DataFrame([dict(key, init_state=0, success=True, steps=150), dict(key, init_state=1, success=False,
                                                                               steps=280)])
    got = pd.DataFrame([dict(key, init_state=0, success=False, steps=280), dict(key, init_state=1, success=False,
                                                                                steps=280)])
    assert matches(got, ref, inputs) == {"same": 1, "exact": 1, "of": 1, "differ": []}  # init 0's inputs changed
    got.loc[1, "steps"] = 279  # a step later: the same success, not the same steps
    assert matches(got, ref, inputs) == {"same": 1, "exact": 0, "of": 1, "differ": []}
    got.loc[1, "success"] = True
    assert matches(got, ref, inputs)["differ"] == [dict(key, init_state=1)]


def test_same_inputs_rerun_replaces_only_its_own_suite_and_group(tmp_path, monkeypatch):
    """`oawam same-inputs --out F` run for another suite keeps the rows of the suites checked before; a rerun of the
    same (setting, base, suite, demos / episodes) replaces them."""
    import pandas as pd

    from oawam_lite import cli
    from oawam_lite import same_inputs as si

    path = _inputs_csv(tmp_path, ["", "slot_names"])  # libero_object: 2 demo rows + 1 eval row

    def fake_check(preset, switch, suite="libero_object", tasks=range(10), evals=True, base=None):
        return pd.DataFrame([dict(setting="slot_source=visible", against="privileged", where="demo", suite=suite,
                                  task=3, axis="none", level=0, episode=f"t3:{i}", differs="", unseen="", warning="")
                             for i in range(3)], columns=si.COLUMNS)

    monkeypatch.setattr(si, "check", fake_check)
    args = ["same-inputs", "--preset", "debug", "--set", "slot_source=visible", "--demos-only", "--out", str(path)]
    cli.main(args + ["--suite", "libero_goal"])
    got = pd.read_csv(path, keep_default_na=False)
    assert sorted(got.groupby(["suite", "where"]).size().items()) == [
        (("libero_goal", "demo"), 3), (("libero_object", "demo"), 2), (("libero_object", "eval"), 1)]
    cli.main(args + ["--suite", "libero_object"])  # libero_object's demo rows replaced, its eval row kept
    got = pd.read_csv(path, keep_default_na=False)
    assert sorted(got.groupby(["suite", "where"]).size().items()) == [
        (("libero_goal", "demo"), 3), (("libero_object", "demo"), 3), (("libero_object", "eval"), 1)]
    assert not list(tmp_path.glob("*.tmp"))
