"""Tests of path I-B: raw slot pieces, slot order and tracking, padding, and the bad-input behaviours."""

import copy
import warnings

import numpy as np
import pytest
import torch

from oawam_lite.config import get_config
from oawam_lite.dataset import fake_episode
from oawam_lite.language import LabelEncoder, LanguageError
from oawam_lite.perception import (
    ROLE_PAD,
    ROLE_ROBOT,
    EpisodePerception,
    axisangle_to_matrix,
    normalize_position,
    quat_wxyz_to_matrix,
    raw_slot_layout,
    rot6d,
    rot6d_to_matrix,
    shape_descriptor,
)
from oawam_lite.vq import LiteVQ


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg = get_config("debug")
    return cfg, LiteVQ(cfg).eval(), LabelEncoder(cfg, backend="learned")


def _per(setup, cfg=None):
    c, vq, lab = setup
    return EpisodePerception(cfg or c, vq, lab)


def test_paper_slot_widths():
    cfg = get_config("paper")
    assert cfg.slot_dim == 320 and cfg.raw_dim == 540 and cfg.addr_in_dim == 512
    lay = raw_slot_layout(cfg)
    widths = {k: s.stop - s.start for k, s in lay.items()}
    assert widths == {"feature": 256, "pose": 9, "label": 256, "shape": 15, "flags": 4}
    assert cfg.addr_dim + cfg.cnt_dim + cfg.time_dim + cfg.role_dim == 32 + 256 + 16 + 16


def test_rotation_6d_round_trip():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(20, 4))
    R = quat_wxyz_to_matrix(q)
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-9)
    assert np.allclose(rot6d_to_matrix(rot6d(R)), R, atol=1e-9)
    assert np.allclose(quat_wxyz_to_matrix(np.array([1.0, 0, 0, 0])), np.eye(3))
    v = np.array([0.0, 0.0, np.pi / 2])
    assert np.allclose(axisangle_to_matrix(v) @ [1, 0, 0], [0, 1, 0], atol=1e-9)
    assert np.allclose(normalize_position([0.5, -0.5, 0.9 + 0.5], surface_z=0.9), [1, -1, 1])
    assert np.allclose(normalize_position([9, 9, 9], 0.0), [1, 1, 1])  # clipped


def test_shape_descriptor():
    m = np.zeros((16, 16), bool)
    m[4:8, 2:10] = True  # rows 4-7, columns 2-9
    d = shape_descriptor(m)
    assert d.shape == (15,)
    assert np.allclose(d[:2], [(6 / 16) * 2 - 1, (6 / 16) * 2 - 1], atol=1e-6)  # centroid x (cols), y (rows)
    assert np.allclose(d[2:6], [2 / 8 - 1, 4 / 8 - 1, 10 / 8 - 1, 8 / 8 - 1])  # bbox
    assert d[6] > d[7] and abs(d[8]) < 1e-6  # wider than tall, axis-aligned
    assert d[13] == pytest.approx(32 / 256) and d[14] == pytest.approx(1.0)  # area, convexity of a rectangle
    L = np.zeros((16, 16), bool)
    L[0:12, 0:3] = True
    L[9:12, 0:12] = True
    assert shape_descriptor(L)[14] == pytest.approx(63 / 103.5)  # hull (0,0) (3,0) (12,9) (12,12) (0,12)
    assert not shape_descriptor(np.zeros((16, 16), bool)).any()


def test_slot_order_roles_padding_and_raw_pieces(setup):
    cfg = setup[0]
    ep = fake_episode(cfg, 4, seed=0, n_objects=3)
    per = _per(setup)
    f = per.reset(ep["obs"][0], bddl=ep["bddl"])
    S = cfg.n_slots
    assert per.slot_names == ["robot", "ketchup_1", "basket_1", "milk_1", "", ""]
    assert per.role_target.tolist() == [1, 2] and per.distractor_mask.tolist() == [False] * 3 + [True, False, False]
    assert f["role"].tolist() == [ROLE_ROBOT, 1, 1, 1, ROLE_PAD, ROLE_PAD]
    assert f["valid"].tolist() == [True] * 4 + [False] * 2
    assert f["raw"].shape == (S, cfg.raw_dim) and f["vq"].shape == (cfg.n_codes,)
    assert (f["raw"][4:] == 0).all() and (f["feat"][4:] == 0).all()
    lay = raw_slot_layout(cfg)
    assert torch.equal(f["raw"][:, lay["feature"]], f["feat"]) and torch.equal(f["raw"][:, lay["pose"]], f["pose"])
    flags = f["raw"][:, lay["flags"]]  # valid, visible, robot, named
    assert flags[0].tolist() == [1, 1, 1, 0] and flags[1].tolist() == [1, 1, 0, 1] and flags[3].tolist() == [1, 1, 0, 0]
    labels = f["raw"][:, lay["label"]]
    assert torch.equal(labels[1], per.labels(["ketchup"])[0]) and torch.equal(labels[3], per.labels(["<unknown>"])[0])
    assert torch.equal(per.addr_in, torch.cat([per.label, f["feat"]], -1)) and per.addr_in.shape == (S, cfg.addr_in_dim)
    # the robot's pose is the end effector's
    st = ep["obs"][0]["state"]
    assert torch.allclose(f["pose"][0, :3], torch.tensor(normalize_position(st[:3], per.surface_z), dtype=torch.float32))
    assert "stand-in" in per.backend["masks"] and "stand-in" in per.backend["features"]


def test_identity_tracked_by_instance_across_frames(setup):
    cfg = setup[0]
    ep = fake_episode(cfg, 3, seed=1, n_objects=3)
    per = _per(setup)
    per.reset(ep["obs"][0], bddl=ep["bddl"])
    o = ep["obs"][2]
    ref = per.frame(o)
    # renumber the instance ids (and reorder seg_names) in a later frame: the slots must not change
    perm = [0, 3, 1, 2, 5, 4]
    o2 = copy.deepcopy(o)
    o2["seg_names"] = [o["seg_names"][perm.index(i)] for i in range(len(perm))]
    o2["seg"] = np.vectorize(lambda i: perm[i])(o["seg"]).astype(np.int32)
    got = per.frame(o2)
    for k in ("raw", "pose", "feat", "valid"):
        assert torch.equal(ref[k], got[k]), k
    assert not torch.equal(ref["pose"], per.frame(ep["obs"][0])["pose"])  # the ketchup moved


def test_more_objects_than_nmax_drops_farthest_distractors(setup):
    cfg = setup[0]  # n_max = 5
    ep = fake_episode(cfg, 2, seed=2, n_objects=8)
    per = _per(setup)
    with pytest.warns(UserWarning, match="N_max"):
        per.reset(ep["obs"][0], bddl=ep["bddl"])
    kept = per.slot_names[1:]
    assert len(kept) == cfg.n_max and kept[:2] == ["ketchup_1", "basket_1"]
    poses = ep["obs"][0]["object_poses"]
    d = {n: np.linalg.norm(poses[n][:2] - poses["ketchup_1"][:2]) for n in poses if n not in ("ketchup_1", "basket_1")}
    dropped = set(d) - set(kept)
    assert len(dropped) == 3 and min(d[n] for n in dropped) >= max(d[n] for n in kept[2:])
    with pytest.raises(ValueError, match="N_max=1"):
        _per(setup, get_config("debug", n_max=1)).reset(ep["obs"][0], bddl=ep["bddl"])


def test_empty_mask_of_named_object_is_flagged(setup):
    cfg = setup[0]
    ep = fake_episode(cfg, 2, seed=3, n_objects=3)
    per = _per(setup)
    per.reset(ep["obs"][0], bddl=ep["bddl"])
    o = copy.deepcopy(ep["obs"][1])
    o["seg"][o["seg"] == o["seg_names"].index("ketchup_1")] = 0  # the target is fully occluded
    f = per.frame(o)
    lay = raw_slot_layout(cfg)
    assert bool(f["valid"][1]) and not bool(f["visible"][1])
    assert (f["feat"][1] == 0).all() and (f["raw"][1, lay["shape"]] == 0).all()
    assert f["raw"][1, lay["flags"]].tolist() == [1, 0, 0, 1]
    assert f["pose"][1].abs().sum() > 0  # the simulator pose is still known


def test_bad_input_errors(setup):
    cfg = setup[0]
    ep = fake_episode(cfg, 2, seed=4, n_objects=2)  # ketchup and basket only
    per = _per(setup)
    # a phrase naming nothing in the scene is labelled unknown with a warning, and the episode runs
    # (the language perturbation axis must never kill an evaluation job)
    with pytest.warns(UserWarning, match="milk"):
        per.reset(ep["obs"][0], bddl=ep["bddl"], instruction="pick up the milk and place it in the basket")
    with pytest.warns(UserWarning, match="banana"):
        per.reset(ep["obs"][0], bddl=ep["bddl"], instruction="pick up the banana and place it in the basket")
    with pytest.raises(LanguageError):  # an instruction in which nothing grounds is still an error
        per.reset(ep["obs"][0], bddl=ep["bddl"], instruction="do something")
    bad = copy.deepcopy(ep["obs"][0])
    bad["object_poses"]["ketchup_1"][0] = np.nan
    with pytest.raises(ValueError, match="ketchup_1"):
        per.reset(bad, bddl=ep["bddl"])
    per.reset(ep["obs"][0], bddl=ep["bddl"])
    with pytest.raises(ValueError, match="ketchup_1"):
        per.frame(bad)
    small = copy.deepcopy(ep["obs"][1])
    small["agentview_rgb"] = small["agentview_rgb"][::2, ::2]
    with pytest.raises(ValueError, match="agentview_rgb"):
        per.frame(small)
    noseg = copy.deepcopy(ep["obs"][1])
    noseg["seg"] = noseg["seg"][:, :-1]
    with pytest.raises(ValueError, match="'seg'"):
        per.frame(noseg)
    with pytest.raises(RuntimeError, match="reset"):
        _per(setup).frame(ep["obs"][0])


@pytest.mark.sim
def test_real_libero_frame(setup):
    from oawam_lite.sim.env import LiberoEnv

    cfg = setup[0]
    env = LiberoEnv("libero_spatial", 1, cfg)
    try:
        obs = env.reset(seed=0)
        for _ in range(5):
            obs, *_ = env.step(np.zeros(7))
    finally:
        env.close()
    per = _per(setup)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # 7 objects > N_max = 5: distractors dropped
        f = per.reset(obs, "libero_spatial", 1)
    assert per.grounding["akita black bowl"] == {"instance": "akita_black_bowl_1", "method": "relation"}
    assert per.slot_names[1:3] == ["akita_black_bowl_1", "plate_1"]
    assert f["visible"][:3].all()  # robot, bowl and plate are in view
    assert (f["pose"][:, :3].abs() <= 1).all()
