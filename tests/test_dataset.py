"""Tests of App. B data handling: normalization fitted on train only, samples with padding masks, the batch."""

import json

import numpy as np
import pytest
import torch

from oawam_lite.config import get_config
from oawam_lite.dataset import (
    BATCH_KEYS,
    SampleDataset,
    collate,
    fake_episode,
    fit_stats,
    make_sample,
    normalize_action,
    normalize_state,
    online_batch,
    perceive_episode,
    split_episodes,
    unnormalize_action,
    write_cache,
)
from oawam_lite.language import LabelEncoder
from oawam_lite.perception import EpisodePerception
from oawam_lite.vocab import vocab_layout
from oawam_lite.vq import LiteVQ

N_EP, N_FR = 10, 9


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg = get_config("debug")
    per = EpisodePerception(cfg, LiteVQ(cfg).eval(), LabelEncoder(cfg, backend="learned"))
    eps = []
    for s in range(N_EP):
        fe = fake_episode(cfg, N_FR, seed=s)
        ep = perceive_episode(per, fe["obs"], bddl=fe["bddl"])
        acts = fe["actions"].copy()
        acts[:, :6] += 0.1 * s  # episodes differ, so the split matters for the statistics
        ep.update(actions=acts, instruction=fe["instruction"], key=f"fake_{s:02d}")
        eps.append(ep)
    root = write_cache(cfg, eps, tmp_path_factory.mktemp("cache"))
    return cfg, root, eps


def test_split_by_episode_and_stats_fitted_on_train_only(cache):
    cfg, root, eps = cache
    index = json.loads((root / "index.json").read_text())
    split = {e["key"]: e["split"] for e in index["episodes"]}
    assert list(split.values()).count("val") == 1 and split == split_episodes([e["key"] for e in eps], cfg.seed)
    stats = json.loads((root / "stats.json").read_text())
    train = [e for e in eps if split[e["key"]] == "train"]
    expect = fit_stats([e["actions"] for e in train], [e["state"] for e in train])
    assert np.allclose(stats["action_p01"], expect["action_p01"]) and np.allclose(stats["action_p99"], expect["action_p99"])
    everything = fit_stats([e["actions"] for e in eps], [e["state"] for e in eps])
    assert not np.allclose(stats["action_p99"], everything["action_p99"])  # the val episode did not leak in
    assert sorted(stats["episodes"]) == sorted(e["key"] for e in train) and stats["fitted_on"] == "train"
    tr, va = SampleDataset(cfg, "train", root), SampleDataset(cfg, "val", root)
    assert len(tr) == (N_EP - 1) * N_FR and len(va) == N_FR and va.stats == tr.stats


def test_action_normalization_app_b():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 1, (2000, 7))
    st = fit_stats([a], [a])
    n = normalize_action(a, st)
    assert n.min() >= -1 and n.max() <= 1
    assert set(np.unique(n[:, 6]).tolist()) == {-1.0, 1.0}  # gripper binarized
    lo, hi = np.array(st["action_p01"]), np.array(st["action_p99"])
    assert np.isclose((n[:, :6] == 1).mean(), 0.01, atol=0.005)  # the top 1% is clipped
    inside = ((a[:, :6] >= lo) & (a[:, :6] <= hi)).all(1)
    back = unnormalize_action(n, st)
    assert np.allclose(back[inside, :6], a[inside, :6], atol=1e-5)
    assert np.array_equal(back[:, 6], np.where(a[:, 6] >= 0, 1.0, -1.0))
    assert normalize_state(a[:3], st).shape == (3, 7)
    with pytest.raises(ValueError, match="NaN"):
        normalize_action(np.full((1, 7), np.nan), st)
    with pytest.raises(ValueError, match="missing"):
        normalize_action(a, None)


def test_left_padding_at_episode_start(cache):
    cfg, root, _ = cache
    ds = SampleDataset(cfg, "train", root)
    s = ds[0]  # pivot t = 0
    T = cfg.history
    assert s["frame_index"].tolist() == [0] * T
    assert s["vq_mask"].tolist() == [False] * (T - 1) + [True]  # padded groups carry no world / VQ loss
    assert not s["world_mask"][: T - 1].any() and s["world_mask"][-1].sum() == s["slot_valid"][1:].sum()
    assert not s["world_mask"][:, 0].any()  # the robot slot is never a world target
    assert (s["past_actions"] == 0).all()
    assert np.array_equal(s["slot_raw"][0], s["slot_raw"][-1])  # padded with the first frame
    s2 = ds[2]
    assert s2["frame_index"].tolist() == [0, 0, 1, 2] and s2["vq_mask"].tolist() == [False, True, True, True]
    ep = ds.episodes[0]
    acts = normalize_action(ep["actions"], ds.stats)
    assert np.allclose(s2["past_actions"], [np.zeros(7), acts[0], acts[1]])


def test_right_padding_of_the_chunk(cache):
    cfg, root, _ = cache
    ds = SampleDataset(cfg, "train", root)
    t = N_FR - 3
    s = ds[t]
    H = cfg.chunk
    assert s["action_mask"].tolist() == [True] * 3 + [False] * (H - 3)
    acts = normalize_action(ds.episodes[0]["actions"], ds.stats)
    assert np.allclose(s["actions"][:3], acts[t:]) and np.allclose(s["actions"][3:], acts[-1])  # terminal action
    last = ds[N_FR - 1]
    assert not last["vq_mask"][-1] and not last["world_mask"][-1].any()  # no next frame after the last one
    assert np.array_equal(last["vq_target"][-2], ds.episodes[0]["vq"][N_FR - 1])


def test_collate_matches_the_batch_contract(cache):
    cfg, root, _ = cache
    ds = SampleDataset(cfg, "train", root)
    b = collate([ds[i] for i in (0, 5, 11)])
    assert set(b) == set(BATCH_KEYS)
    B, T, S, L, K, H = 3, cfg.history, cfg.n_slots, b["input_ids"].shape[1], cfg.n_codes, cfg.chunk
    spec = {"input_ids": ((B, L), torch.long), "token_type": ((B, L), torch.long), "position_ids": ((B, L), torch.long),
            "attn_mask": ((B, L, L), torch.bool), "slot_raw": ((B, T, S, cfg.raw_dim), torch.float32),
            "slot_addr_in": ((B, S, cfg.addr_in_dim), torch.float32), "slot_valid": ((B, S), torch.bool),
            "slot_role": ((B, S), torch.long), "slot_pose": ((B, T, S, 9), torch.float32),
            "frame_index": ((B, T), torch.long), "world_cnt": ((B, T, S, cfg.cnt_dim), torch.float32),
            "world_pose": ((B, T, S, 9), torch.float32), "world_mask": ((B, T, S), torch.bool),
            "vq_target": ((B, T, K), torch.long), "vq_mask": ((B, T), torch.bool), "actions": ((B, H, 7), torch.float32),
            "action_mask": ((B, H), torch.bool), "role_target": ((B, 2), torch.long),
            "distractor_mask": ((B, S), torch.bool)}
    for k, (shape, dtype) in spec.items():
        assert tuple(b[k].shape) == shape and b[k].dtype == dtype, k
    assert b["slot_valid"][:, 0].all()
    # padded slots are masked as keys in the attention mask
    vl = vocab_layout(cfg)
    n_slot_rows = int((b["input_ids"][0] == vl.slot).sum())
    assert n_slot_rows == T * S


def test_online_batch_equals_training_batch(cache):
    cfg, root, _ = cache
    ds = SampleDataset(cfg, "train", root)
    k, t = 0, 5
    ep = ds.episodes[k]
    s = make_sample(cfg, ep, t, ds.stats, ep["text_ids"])
    acts = normalize_action(ep["actions"], ds.stats)
    fidx = s["frame_index"].tolist()
    frames = [{"raw": ep["raw"][i].astype(np.float32), "pose": ep["pose"][i], "valid": ep["valid"], "role": ep["role"],
               "vq": ep["vq"][i]} for i in fidx]
    hist = {"frames": frames, "frame_index": fidx, "past_actions": acts[t - 3:t], "state": ep["state"][t],
            "instruction": "pick up the ketchup and place it in the basket", "addr_in": ep["addr_in"],
            "role_target": ep["role_target"], "distractor_mask": ep["distractor_mask"]}
    live = online_batch(cfg, hist, ds.stats)
    train = collate([s], cfg)
    for key in ("input_ids", "token_type", "position_ids", "attn_mask", "slot_raw", "slot_addr_in", "slot_valid",
                "slot_role", "slot_pose", "frame_index", "role_target", "distractor_mask"):
        assert torch.equal(live[key], train[key]), key
    assert not live["action_mask"].any() and not live["world_mask"].any()
    with pytest.raises(ValueError, match="frames"):
        online_batch(cfg, {**hist, "frames": frames[:2]}, ds.stats)


def test_model_consumes_the_batch(cache):
    from oawam_lite.model import OAWAM

    cfg, root, _ = cache
    ds = SampleDataset(cfg, "train", root)
    torch.manual_seed(0)
    _, losses = OAWAM(cfg)(collate([ds[i] for i in (1, 7)]))
    assert torch.isfinite(losses["total"])


def test_fake_episode_obs_format():
    cfg = get_config("debug")
    ep = fake_episode(cfg, 3, seed=0)
    o = ep["obs"][0]
    C = cfg.camera_size
    assert o["agentview_rgb"].shape == (C, C, 3) and o["agentview_rgb"].dtype == np.uint8
    assert o["seg"].shape == (C, C) and o["seg"].max() < len(o["seg_names"])
    assert o["state"].shape == (7,) and all(p.shape == (7,) for p in o["object_poses"].values())
    assert ep["actions"].shape == (3, 7)


def _demo_episode(cfg, seed):
    """fake_episode in LIBERO's hdf5 episode layout (data.write_demo_file)."""
    fe = fake_episode(cfg, 6, seed=seed, n_objects=3)  # ketchup, basket, milk: all in libero_object task 4
    obs = fe["obs"]
    names = list(obs[0]["object_poses"])
    n = len(obs)
    st = np.stack([o["state"] for o in obs])
    return dict(actions=fe["actions"].astype(np.float64), states=np.zeros((n, 10)), robot_states=np.zeros((n, 9)),
                rewards=np.zeros(n, np.uint8), dones=np.eye(n, dtype=np.uint8)[-1],
                obs=dict(agentview_rgb=np.stack([o["agentview_rgb"] for o in obs]),
                         eye_in_hand_rgb=np.stack([o["eye_in_hand_rgb"] for o in obs]),
                         ee_states=st[:, :6], gripper_states=np.stack([st[:, 6], np.zeros(n)], 1),
                         joint_states=np.zeros((n, 7)), agentview_seg=np.stack([o["seg"] for o in obs]),
                         object_poses=np.stack([[o["object_poses"][k] for k in names] for o in obs])),
                attrs=dict(object_names=names, seg_names=obs[0]["seg_names"], seed=seed))


def test_build_cache_and_vq_frames_from_demo_files(tmp_path, monkeypatch):
    from oawam_lite.data import write_demo_file
    from oawam_lite.dataset import build_cache
    from oawam_lite.paths import demos_dir
    from oawam_lite.vq import demo_frames

    monkeypatch.setenv("OAWAM_DATA", str(tmp_path))
    cfg = get_config("debug")
    task = "pick_up_the_ketchup_and_place_it_in_the_basket"
    write_demo_file(demos_dir(cfg.name, "libero_object") / f"{task}_demo.hdf5", [_demo_episode(cfg, s) for s in range(3)],
                    dict(macros_image_convention="upright", suite="libero_object", task_name=task,
                         instruction="pick up the ketchup and place it in the basket"))
    frames, eps = demo_frames(cfg, stride=2)
    assert frames.shape == (9, cfg.camera_size, cfg.camera_size, 3) and sorted(set(eps.tolist())) == [0, 1, 2]
    torch.manual_seed(0)
    root = build_cache(cfg, vq=LiteVQ(cfg).eval(), labels=LabelEncoder(cfg, backend="learned"))
    index = json.loads((root / "index.json").read_text())
    assert [e["task_id"] for e in index["episodes"]] == [4, 4, 4] and "SAM 3" in index["backend"]["masks"]
    ds = SampleDataset(cfg, "train", root)
    assert len(ds) == 2 * 6 and ds.episodes[0]["valid"].sum() == 4  # robot + 3 objects
    b = collate([ds[0], ds[7]])
    assert b["role_target"].tolist() == [[1, 2], [1, 2]]


def test_train_demos_keeps_the_first_k_training_demos_of_each_task(tmp_path):
    import dataclasses

    cfg = get_config("debug")
    per = EpisodePerception(cfg, LiteVQ(cfg).eval(), LabelEncoder(cfg, backend="learned"))
    eps = []
    for task in (0, 1):
        for d in range(6):
            fe = fake_episode(cfg, 3 + d, seed=10 * task + d)  # lengths tell the demos apart
            ep = perceive_episode(per, fe["obs"], bddl=fe["bddl"])
            ep.update(actions=fe["actions"], instruction=fe["instruction"], key=f"libero_object__t{task}__x__d{d}",
                      suite="libero_object", task_id=task)
            eps.append(ep)
    root = write_cache(cfg, eps, tmp_path / "cache")
    index = json.loads((root / "index.json").read_text())["episodes"]
    every = SampleDataset(cfg, "train", root)
    two = SampleDataset(dataclasses.replace(cfg, train_demos=2), "train", root)
    val_all = SampleDataset(cfg, "val", root)
    val_two = SampleDataset(dataclasses.replace(cfg, train_demos=2), "val", root)
    want = []
    for task in (0, 1):
        demos = sorted(int(e["key"].rsplit("__d", 1)[1]) for e in index
                       if e["split"] == "train" and e["task_id"] == task)
        want += [f"libero_object__t{task}__x__d{d}" for d in demos[:2]]
    assert sorted(e["key"] for e in two.episodes) == sorted(want)
    assert len(two) == sum(3 + int(k.rsplit("__d", 1)[1]) for k in want) < len(every)
    assert len(val_two) == len(val_all)  # the validation split is never cut


def test_a_cache_serves_only_the_perception_inputs_it_was_built_with(cache, tmp_path, monkeypatch):
    """Slots computed with the privileged inputs must not train a non-privileged model (or the reverse): the cache
    records its setting, reading it with another is refused naming both, and each setting has its own folder."""
    import dataclasses

    from oawam_lite.dataset import cache_inputs, default_cache

    cfg, root, eps = cache
    cam = dataclasses.replace(cfg, pose_source="camera")
    with pytest.raises(ValueError, match=r"built with \{'pose_source': 'sim'.*asks for \{'pose_source': 'camera'"):
        SampleDataset(cam, "train", root)
    # a cache written under the non-privileged setting says so and serves only that setting
    root_cam = write_cache(cam, eps, tmp_path / "cache_cam")
    index = json.loads((root_cam / "index.json").read_text())
    assert cache_inputs(index) == {"pose_source": "camera", "slot_source": "sim", "roles_from": "bddl"}
    assert len(SampleDataset(cam, "train", root_cam)) == len(SampleDataset(cfg, "train", root))
    with pytest.raises(ValueError, match="oawam cache --preset debug`"):
        SampleDataset(cfg, "train", root_cam)
    # the default folders of the two settings differ, so building one never overwrites the other
    monkeypatch.setenv("OAWAM_DATA", str(tmp_path / "data"))
    assert default_cache(cfg) == tmp_path / "data" / "cache" / "debug"
    assert default_cache(dataclasses.replace(cam, slot_source="visible")) == (
        tmp_path / "data" / "cache" / "debug__pose_source-camera__slot_source-visible")
    with pytest.raises(FileNotFoundError, match="oawam cache --preset debug --set pose_source=camera`"):
        SampleDataset(cam, "train")


@pytest.mark.parametrize("attr,value,wanted", [("suite", "libero_goal", "libero_object"), ("preset", "lite", "debug")])
def test_build_cache_refuses_a_demo_file_of_another_suite_or_preset(tmp_path, monkeypatch, attr, value, wanted):
    from oawam_lite.data import DatasetError, write_demo_file
    from oawam_lite.dataset import build_cache
    from oawam_lite.paths import demos_dir

    monkeypatch.setenv("OAWAM_DATA", str(tmp_path))
    cfg = get_config("debug")
    task = "pick_up_the_ketchup_and_place_it_in_the_basket"
    attrs = dict(macros_image_convention="upright", suite="libero_object", preset=cfg.name, task_name=task,
                 instruction="pick up the ketchup and place it in the basket")
    attrs[attr] = value  # written for another suite / preset, then copied into this preset's libero_object folder
    write_demo_file(demos_dir(cfg.name, "libero_object") / f"{task}_demo.hdf5", [_demo_episode(cfg, 0)], attrs)
    with pytest.raises(DatasetError) as err:
        build_cache(cfg, vq=LiteVQ(cfg).eval(), labels=LabelEncoder(cfg, backend="learned"))
    assert value in str(err.value) and wanted in str(err.value) and f"{task}_demo.hdf5" in str(err.value)
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").rglob("index.json"))  # nothing half-written


def test_a_preset_that_reads_anothers_demos_caches_them_into_its_own_folder(tmp_path, monkeypatch):
    """lite4 reads lite's demos (config.demo_preset): here a 'debug4' that reads debug's. Its VQ frames and cache come
    from debug's demo folder (whose files say preset 'debug'), its cache lands in its own folder; a file of debug's
    folder written for yet another preset is still refused."""
    import dataclasses

    from oawam_lite import config as config_mod
    from oawam_lite.data import DatasetError, write_demo_file
    from oawam_lite.dataset import build_cache
    from oawam_lite.paths import demos_dir
    from oawam_lite.vq import demo_frames

    monkeypatch.setenv("OAWAM_DATA", str(tmp_path))
    monkeypatch.setitem(config_mod.PRESETS, "debug4",
                        dataclasses.replace(config_mod.PRESETS["debug"], name="debug4", demo_preset="debug"))
    cfg = get_config("debug4")
    task = "pick_up_the_ketchup_and_place_it_in_the_basket"
    path = demos_dir("debug", "libero_object") / f"{task}_demo.hdf5"
    attrs = dict(macros_image_convention="upright", suite="libero_object", preset="debug", task_name=task,
                 instruction="pick up the ketchup and place it in the basket")
    write_demo_file(path, [_demo_episode(cfg, s) for s in range(2)], attrs)
    assert not demos_dir("debug4", "libero_object").exists()
    frames, _ = demo_frames(cfg, stride=2)
    assert len(frames) == 6
    root = build_cache(cfg, vq=LiteVQ(cfg).eval(), labels=LabelEncoder(cfg, backend="learned"))
    assert root == tmp_path / "cache" / "debug4" and json.loads((root / "index.json").read_text())["preset"] == "debug4"
    path.unlink()
    write_demo_file(path, [_demo_episode(cfg, 0)], dict(attrs, preset="lite"))
    with pytest.raises(DatasetError, match="'lite'.*'debug'"):
        build_cache(cfg, vq=LiteVQ(cfg).eval(), labels=LabelEncoder(cfg, backend="learned"), out=tmp_path / "c2")
