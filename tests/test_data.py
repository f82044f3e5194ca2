"""LIBERO-layout hdf5: atomic writes, validation errors naming file and key (no simulator)."""

import h5py
import numpy as np
import pytest

from oawam_lite.data import DatasetError, demo_files, list_demos, merge_demo_files, read_demo, write_demo_file


def fake_episode(n=5, c=8, m=3, seed=0):
    r = np.random.default_rng(seed)
    seg = r.integers(0, m + 2, size=(n, c, c)).astype(np.int32)
    return dict(
        actions=r.uniform(-1, 1, (n, 7)), states=r.normal(size=(n, 20)), robot_states=r.normal(size=(n, 9)),
        rewards=np.zeros(n, np.uint8), dones=np.eye(n, dtype=np.uint8)[-1],
        obs=dict(agentview_rgb=r.integers(0, 255, (n, c, c, 3), dtype=np.uint8),
                 eye_in_hand_rgb=r.integers(0, 255, (n, c, c, 3), dtype=np.uint8),
                 ee_states=r.normal(size=(n, 6)), gripper_states=r.normal(size=(n, 2)),
                 joint_states=r.normal(size=(n, 7)), agentview_seg=seg, object_poses=r.normal(size=(n, m, 7))),
        attrs=dict(object_names=[f"obj_{k}" for k in range(m)],
                   seg_names=["background"] + [f"obj_{k}" for k in range(m + 1)], seed=seed),
    )


ATTRS = dict(env_name="Libero_Floor_Manipulation", macros_image_convention="upright", suite="libero_object",
             task_name="fake_task", instruction="pick the fake and place it in the basket")


def test_roundtrip_keys_and_shapes(tmp_path):
    eps = [fake_episode(5, seed=0), fake_episode(7, seed=1)]
    p = write_demo_file(tmp_path / "fake_task_demo.hdf5", eps, ATTRS)
    assert not list(tmp_path.glob("*.partial"))
    with h5py.File(p, "r") as f:  # LIBERO's own keys, readable with plain h5py
        g = f["data/demo_1"]
        for k in ("actions", "states", "robot_states", "rewards", "dones"):
            assert g[k].shape[0] == 7
        for k in ("agentview_rgb", "eye_in_hand_rgb", "ee_states", "gripper_states", "joint_states"):
            assert k in g["obs"]
        assert f["data"].attrs["num_demos"] == 2 and f["data"].attrs["total"] == 12
    d = read_demo(p, 1)
    np.testing.assert_array_equal(d["agentview_rgb"], eps[1]["obs"]["agentview_rgb"])  # upright file: no flip
    np.testing.assert_allclose(d["actions"], eps[1]["actions"])
    assert d["object_names"] == ["obj_0", "obj_1", "obj_2"] and d["instruction"].startswith("pick the fake")
    assert list_demos(tmp_path) == [(p, 0), (p, 1)]


def test_opengl_convention_is_flipped_back(tmp_path):
    ep = fake_episode(3)
    flipped = dict(ep, obs={k: (v[:, ::-1] if k in ("agentview_rgb", "eye_in_hand_rgb", "agentview_seg") else v)
                            for k, v in ep["obs"].items()})
    p = write_demo_file(tmp_path / "a_demo.hdf5", [flipped], dict(ATTRS, macros_image_convention="opengl"))
    d = read_demo(p, 0)
    np.testing.assert_array_equal(d["agentview_rgb"], ep["obs"]["agentview_rgb"])
    np.testing.assert_array_equal(d["agentview_seg"], ep["obs"]["agentview_seg"])


def test_missing_key_names_file_and_key(tmp_path):
    p = write_demo_file(tmp_path / "b_demo.hdf5", [fake_episode()], ATTRS)
    with h5py.File(p, "a") as f:
        del f["data/demo_0/obs/joint_states"]
    with pytest.raises(DatasetError, match=r"b_demo.hdf5.*data/demo_0/obs/joint_states.*missing"):
        read_demo(p, 0)
    with pytest.raises(DatasetError, match="demo_5"):
        read_demo(p, 5)


def test_bad_shape_names_key(tmp_path):
    ep = fake_episode()
    ep["obs"]["object_poses"] = ep["obs"]["object_poses"][:, :2]  # 2 poses for 3 names
    p = write_demo_file(tmp_path / "c_demo.hdf5", [ep], ATTRS)
    with pytest.raises(DatasetError, match="object_poses"):
        read_demo(p, 0)


def test_truncated_file_is_a_clear_error(tmp_path):
    p = write_demo_file(tmp_path / "d_demo.hdf5", [fake_episode(20, c=16)], ATTRS)
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 3])
    with pytest.raises(DatasetError, match=r"d_demo.hdf5.*(truncated|corrupt)"):
        read_demo(p, 0)
    with pytest.raises(DatasetError, match="d_demo.hdf5"):
        list_demos(tmp_path)


def test_failed_write_keeps_earlier_files(tmp_path, monkeypatch):
    good = write_demo_file(tmp_path / "e_demo.hdf5", [fake_episode()], ATTRS)
    before = good.read_bytes()
    import oawam_lite.data as data

    def boom(g, ep, compress=True):  # the disk fills up in the middle of an episode
        g.create_dataset("actions", data=ep["actions"])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(data, "_write_episode", boom)
    with pytest.raises(OSError, match=r"f_demo.hdf5.*No space left"):
        write_demo_file(tmp_path / "f_demo.hdf5", [fake_episode()], ATTRS)
    with pytest.raises(OSError, match="e_demo.hdf5"):  # overwriting fails too: old content must survive
        write_demo_file(good, [fake_episode()], ATTRS)
    assert good.read_bytes() == before and not (tmp_path / "f_demo.hdf5").exists()
    assert not list(tmp_path.glob("*.partial")) and demo_files(tmp_path) == [good]


def test_merge_parts(tmp_path):
    parts = [write_demo_file(tmp_path / "parts" / f"demo_{i}.hdf5", [fake_episode(4 + i, seed=i)], ATTRS)
             for i in range(3)]
    out = merge_demo_files(parts, tmp_path / "g_demo.hdf5", ATTRS)
    assert [len(read_demo(out, i)["actions"]) for i in range(3)] == [4, 5, 6]


def test_half_written_file_is_never_listed(tmp_path):
    good = write_demo_file(tmp_path / "h_demo.hdf5", [fake_episode()], ATTRS)
    (tmp_path / "i_demo.hdf5.partial").write_bytes(good.read_bytes()[:100])  # a run killed mid-write
    assert demo_files(tmp_path) == [good] and list_demos(tmp_path) == [(good, 0)]
    with pytest.raises(FileNotFoundError, match="does not exist"):
        demo_files(tmp_path / "nope")
