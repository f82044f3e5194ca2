"""LiberoEnv: the obs contract of docs/interfaces.md on a real LIBERO task, bad input, memory."""

import contextlib
import json

import numpy as np
import pytest

from oawam_lite.config import get_config


def test_unknown_suite_and_task_list_valid_ones():
    from oawam_lite.sim.env import resolve_task

    with pytest.raises(ValueError, match=r"unknown suite 'libero_obj'.*libero_object"):
        resolve_task("libero_obj", 0)
    with pytest.raises(ValueError, match=r"out of range.*0\.\.9"):
        resolve_task("libero_object", 12)
    with pytest.raises(ValueError, match=r"unknown task 'pick the soup'.*Valid"):
        resolve_task("libero_object", "pick the soup")
    assert resolve_task("libero_object", 0)[1] == "pick_up_the_alphabet_soup_and_place_it_in_the_basket"


@pytest.mark.sim
def test_obs_contract_reset_step_close():
    from oawam_lite.sim.env import LiberoEnv

    cfg = get_config("debug")
    env = LiberoEnv("libero_object", 0, cfg)
    try:
        obs = env.reset(seed=0)
        c = cfg.camera_size
        assert obs["agentview_rgb"].shape == (c, c, 3) and obs["agentview_rgb"].dtype == np.uint8
        assert obs["eye_in_hand_rgb"].shape == (c, c, 3)
        assert obs["seg"].shape == (c, c) and obs["seg"].dtype == np.int32
        assert obs["seg_names"][0] == "background" and obs["seg"].max() < len(obs["seg_names"])
        assert obs["state"].shape == (7,) and obs["instruction"].startswith("pick")
        assert obs["success"] is False
        # the target object is visible in the agentview and its mask sits where its pose projects
        ids = set(np.unique(obs["seg"]).tolist())
        assert obs["seg_names"].index("alphabet_soup_1") in ids and obs["seg_names"].index("basket_1") in ids
        q = obs["object_poses"]["alphabet_soup_1"]
        assert q.shape == (7,) and abs(np.linalg.norm(q[3:]) - 1) < 1e-6
        # images are upright: the floor (bottom rows) is nearer the camera than the robot (top rows)
        robot_id = obs["seg_names"].index("PandaGripper0")
        rows = np.nonzero(obs["seg"] == robot_id)[0]
        assert rows.size == 0 or rows.mean() < c * 0.6
        # a sampled reset is reproducible by seed and differs across seeds
        def xy(o):
            return np.stack([p[:2] for p in o["object_poses"].values()])

        p0, p1, p2 = xy(env.reset(seed=3)), xy(env.reset(seed=3)), xy(env.reset(seed=4))
        np.testing.assert_allclose(p0, p1)
        assert np.abs(p0 - p2).max() > 1e-3
        # fixed init state
        obs = env.reset(init_state=0)
        z0 = obs["state"][2]
        for _ in range(5):
            obs, r, done, info = env.step(np.array([0, 0, 1, 0, 0, 0, -1.0]))
        assert obs["state"][2] > z0 + 0.01 and "success" in info
        with pytest.raises(ValueError, match="7 entries"):
            env.step(np.zeros(6))
    finally:
        env.close()


@pytest.mark.sim
def test_env_without_wrist_gives_the_same_agentview_and_masks():
    """Evaluation renders no wrist view (the policy does not read it): what the policy reads is unchanged."""
    from oawam_lite.sim.env import LiberoEnv

    cfg = get_config("debug")
    envs = [LiberoEnv("libero_object", 0, cfg), LiberoEnv("libero_object", 0, cfg, wrist=False)]
    try:
        a, b = (e.reset(init_state=1) for e in envs)
        for _ in range(3):
            a, b = (e.step(np.array([0.2, 0, 0.3, 0, 0, 0, -1.0]))[0] for e in envs)
        assert "eye_in_hand_rgb" in a and "eye_in_hand_rgb" not in b
        np.testing.assert_array_equal(a["agentview_rgb"], b["agentview_rgb"])
        np.testing.assert_array_equal(a["seg"], b["seg"])
        np.testing.assert_allclose(a["state"], b["state"])
    finally:
        for e in envs:
            e.close()


@pytest.mark.sim
@pytest.mark.slow
def test_100_resets_grow_memory_less_than_100mb():
    import resource

    from oawam_lite.sim.env import LiberoEnv

    def rss_mb():
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) / 1024 for line in f if line.startswith("VmRSS"))

    env = LiberoEnv("libero_object", 0, get_config("debug"))
    try:
        for s in range(5):
            env.reset(seed=s)
        before = rss_mb()
        for s in range(100):
            env.reset(seed=s)
        grown = rss_mb() - before
        print(f"100 resets: RSS grew by {grown:.1f} MB")
        assert grown < 100, f"100 resets grew RSS by {grown:.0f} MB"
    finally:
        env.close()
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss > 0


@pytest.mark.sim
@pytest.mark.slow
def test_debug_demos_layout_and_resume_after_interrupt(tmp_path, monkeypatch):
    import h5py

    import oawam_lite.sim.demos as demos
    from oawam_lite.data import list_demos, read_demo

    cfg = get_config("debug")
    written = []
    real = demos.write_demo_file

    def killed_after_first(path, eps, attrs):
        out = real(path, eps, attrs)
        written.append(path)
        if len(written) == 1:
            raise KeyboardInterrupt  # the run is stopped right after its first demo
        return out

    monkeypatch.setattr(demos, "write_demo_file", killed_after_first)
    with pytest.raises(KeyboardInterrupt):
        demos.generate_suite(cfg, "libero_object", per_task=2, out_dir=tmp_path)
    assert not list(tmp_path.glob("*_demo.hdf5")) and len(list(tmp_path.rglob(".parts/*/demo_*.hdf5"))) == 1
    paths = demos.generate_suite(cfg, "libero_object", per_task=2, out_dir=tmp_path)
    assert len(written) == 2, "the resumed run must record only the missing demo"
    assert [p.name for p in paths] == ["pick_up_the_alphabet_soup_and_place_it_in_the_basket_demo.hdf5"]
    assert not (tmp_path / ".parts").exists() and len(list_demos(tmp_path)) == 2
    c = cfg.camera_size
    with h5py.File(paths[0], "r") as f:  # LIBERO's keys and shapes, read with plain h5py
        g = f["data/demo_0"]
        n = g["actions"].shape[0]
        assert g["actions"].shape == (n, 7) and g["states"].shape[0] == n and g["robot_states"].shape == (n, 9)
        assert g["rewards"][-1] == 1 and g["dones"][-1] == 1 and g["dones"][:-1].sum() == 0
        assert g["obs/agentview_rgb"].shape == (n, c, c, 3) and g["obs/eye_in_hand_rgb"].shape == (n, c, c, 3)
        assert g["obs/ee_states"].shape == (n, 6) and g["obs/gripper_states"].shape == (n, 2)
        assert g["obs/joint_states"].shape == (n, 7) and g["obs/agentview_seg"].shape == (n, c, c)
        assert "env_args" in f["data"].attrs and "bddl_file_content" in f["data"].attrs
        assert int(f["data"].attrs["expert_failures"]) >= 0
        seeds = [int(f[f"data/demo_{i}"].attrs["seed"]) for i in range(2)]
    assert len(set(seeds)) == 2
    d = read_demo(paths[0], 1)
    assert d["object_poses"].shape[1:] == (len(d["object_names"]), 7) and "alphabet_soup_1" in d["object_names"]
    # the episode ends with the soup inside the basket region: the expert's demos are successes
    assert np.isin(d["seg_names"].index("alphabet_soup_1"), d["agentview_seg"][0])
    # a second run finds everything done and records nothing
    assert demos.generate_suite(cfg, "libero_object", per_task=2, out_dir=tmp_path) == paths and len(written) == 2
    # asking for more extends the file: its two demos stay first and unchanged, one new demo with a new seed
    before = [read_demo(paths[0], i)["actions"] for i in range(2)]
    from oawam_lite.data import DatasetError
    with pytest.raises(DatasetError, match="seed_base.*mix two seed ranges"):
        demos.generate_suite(cfg, "libero_object", per_task=3, out_dir=tmp_path, seed=1)
    assert len(written) == 2 and len(list_demos(tmp_path)) == 2
    assert demos.generate_suite(cfg, "libero_object", per_task=3, out_dir=tmp_path) == paths and len(written) == 3
    assert len(list_demos(tmp_path)) == 3 and not (tmp_path / ".parts").exists()
    for i in range(2):
        np.testing.assert_array_equal(read_demo(paths[0], i)["actions"], before[i])
    with h5py.File(paths[0], "r") as f:
        seeds3 = [int(f[f"data/demo_{i}"].attrs["seed"]) for i in range(3)]
        assert json.loads(f["data"].attrs["seeds"]) == seeds3 and int(f["data"].attrs["num_demos"]) == 3
    assert seeds3[:2] == seeds and seeds3[2] > max(seeds)


@pytest.mark.sim
def test_sampled_reset_depends_on_the_seed_alone():
    """LIBERO places the bowl on the cabinet's site before moving the cabinet: without the kit's second
    seeded reset the bowl's start depended on the previous episode."""
    from oawam_lite.sim.env import LiberoEnv

    env = LiberoEnv("libero_spatial", 9, get_config("debug"), cameras=False)
    try:
        s5 = env.reset(seed=5)
        env.reset(seed=9)
        env.step(np.array([0.5, 0, 0, 0, 0, 0, 1.0]))
        again = env.reset(seed=5)
        for name, pose in s5["object_poses"].items():
            np.testing.assert_allclose(again["object_poses"][name], pose, atol=1e-9, err_msg=name)
    finally:
        env.close()


@pytest.mark.sim
def test_mesh_grid_changes_the_render_only():
    """`mesh_grid_mm` (sim.env.simplify_visual_meshes): fewer triangles, a nearly unchanged image and masks, and
    exactly the same physics for the same actions (only visual-only meshes are touched)."""
    import dataclasses

    from oawam_lite.sim.env import LiberoEnv

    runs = {}
    for grid in (0.0, 4.0):
        env = LiberoEnv("libero_object", 0, dataclasses.replace(get_config("lite"), mesh_grid_mm=grid), wrist=False)
        try:
            obs = env.reset(init_state=0)
            states, frames = [env.sim.data.qpos.copy()], [(obs["agentview_rgb"], obs["seg"])]
            for k in range(8):
                obs, *_ = env.step(np.array([0.3, -0.2, 0.5 - 0.1 * k, 0, 0, 0, 1.0 if k > 4 else -1.0]))
                states.append(env.sim.data.qpos.copy())
                frames.append((obs["agentview_rgb"], obs["seg"]))
            runs[grid] = (env.mesh_triangles, np.stack(states), frames)
        finally:
            env.close()
    assert runs[0.0][0] == (0, 0)  # grid 0: LIBERO's meshes, nothing touched
    before, after = runs[4.0][0]
    assert before > 100_000 and after < before / 2
    np.testing.assert_array_equal(runs[0.0][1], runs[4.0][1])  # the physics did not see the grid
    for (rgb0, seg0), (rgb4, seg4) in zip(runs[0.0][2], runs[4.0][2], strict=True):
        d = np.abs(rgb0.astype(int) - rgb4.astype(int))
        assert 0 < d.mean() < 3.0  # the image moved, a little (mean under 3 of 255 levels)
        assert (seg0 == seg4).mean() > 0.99
    with pytest.raises(ValueError, match="mesh_grid_mm"):
        get_config("lite", mesh_grid_mm=-1.0)


def _task0_on_two_cameras():
    """(axis, env): libero_object task 0 at init state 0 with depth, on LIBERO's camera and on a moved one (camera
    axis, level 5, seed 3); each env is closed before the next is built (one render env per process). Use it inside
    contextlib.closing, so that a failing check still closes the env."""
    from oawam_lite.sim import perturb
    from oawam_lite.sim.env import LiberoEnv

    for axis in ("none", "camera"):
        env = LiberoEnv("libero_object", 0, get_config("lite"), depth=True)
        try:
            if axis != "none":
                perturb.apply(env, axis, 5, 3)
            env.reset(init_state=0)
            yield axis, env
        finally:
            env.close()


@pytest.mark.sim
def test_view_culling_leaves_every_pixel_mask_and_depth_as_it_was():
    """`LiberoEnv.view_culling` (sim.env.cull_outside_view) leaves out the mesh geoms outside each camera's view:
    the agentview and wrist images, the instance masks and the metric depth are the same to the bit with it on and
    off, along a random arm motion, on LIBERO's camera and on a moved one (camera axis, level 5); and it does leave
    triangles out (else the check would pass vacuously)."""
    from oawam_lite.sim.env import LiberoEnv

    rng = np.random.default_rng(0)
    with contextlib.closing(_task0_on_two_cameras()) as envs:
        for axis, env in envs:
            for _ in range(6):
                env.view_culling = False
                before = dict(env.cull_stats)
                full = env.observe()
                assert env.cull_stats["culled"] == before["culled"]  # off: nothing left out
                env.view_culling = True
                culled = env.observe()
                for key in ("agentview_rgb", "eye_in_hand_rgb", "seg", "agentview_depth"):
                    np.testing.assert_array_equal(full[key], culled[key], err_msg=f"{axis}: {key}")
                for _ in range(6):
                    env.step(rng.uniform(-1.0, 1.0, 7))
            stats = env.cull_stats
            assert stats["renders"] > 0 and 0.03 < stats["culled"] / stats["triangles"] < 0.9, (axis, stats)
    with LiberoEnv("libero_object", 0, get_config("lite"), cameras=False) as env:
        assert env.cull_stats is None  # no offscreen context: nothing to cull


@pytest.mark.sim
def test_still_layers_leave_every_pixel_mask_and_depth_as_it_was():
    """`LiberoEnv.still_layers` (sim.env.layer_still_geoms) draws only the geoms that moved over a cached layer of
    the still ones: the agentview and wrist images, the instance masks and the metric depth are the same to the bit
    as whole frames, along an arm motion with an object moved by hand in between (so the layer must be drawn
    again), on LIBERO's camera and on a moved one (camera axis, level 5); and most renders do draw only the
    moving geoms (else the check would pass vacuously)."""
    import mujoco

    from oawam_lite.sim.env import LiberoEnv

    with contextlib.closing(_task0_on_two_cameras()) as envs:
        for axis, env in envs:
            m, d = env.sim.model._model, env.sim.data._data
            free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
            draws = []
            for k in range(8):
                layered = env.observe()
                draws.append(env.layer_stats["still_draws"])
                env.still_layers = False
                whole = env.observe()
                env.still_layers = True
                for key in ("agentview_rgb", "eye_in_hand_rgb", "seg", "agentview_depth"):
                    np.testing.assert_array_equal(whole[key], layered[key], err_msg=f"{axis}, frame {k}: {key}")
                if k == 4:  # an object jumps 3 cm: the layer that holds it is stale
                    adr = m.jnt_qposadr[free[0]]
                    d.qpos[adr:adr + 3] += (0.03, 0.0, 0.0)
                    env.sim.forward()
                for _ in range(3):
                    env.step(np.array([0.2, -0.1, -0.2, 0, 0, 0, -1.0]))
            stats = env.layer_stats
            assert stats["layered"] >= 8 and draws[5] > draws[4], (axis, stats, draws)  # the moved object: drawn again
            assert stats["seg_from_rgb"] >= 4, (axis, stats)  # the moving arm's masks came from its RGB frame's depth
    with LiberoEnv("libero_object", 0, get_config("lite"), cameras=False) as env:
        assert env.layer_stats is None  # no offscreen context: nothing to layer


@pytest.mark.sim
def test_still_layer_parts_keep_pixels_and_masks_under_pushing_and_depth_exact_where_read():
    """Without depth (the default lite perception) a part of the still layer may be drawn up to STILL_TOL from its
    pose: along random arm motion that pushes objects about, the agentview and wrist images and the instance masks
    stay the same to the bit as whole frames, the parts are reused rather than drawn again every frame, and the
    moving arm's masks come from its RGB frame's depth. An env that renders depth redraws a part whenever a geom
    of it moved at all (`part_tol` 0), so its depth is the whole frame's too (checked in the test above)."""
    from oawam_lite.sim.env import STILL_TOL, LiberoEnv

    rng = np.random.default_rng(0)
    with LiberoEnv("libero_object", 1, get_config("lite"), depth=False) as env:
        assert env.layer_stats["part_tol"] == STILL_TOL
        env.reset(init_state=0)
        frames = 12
        for k in range(frames):
            layered = env.observe()
            env.still_layers = False
            whole = env.observe()
            env.still_layers = True
            for key in ("agentview_rgb", "eye_in_hand_rgb", "seg"):
                np.testing.assert_array_equal(whole[key], layered[key], err_msg=f"frame {k}: {key}")
            a = rng.uniform(-1.0, 1.0, 7)
            a[3:6] *= 0.3
            for _ in range(2):
                env.step(a)
        stats = env.layer_stats
        parts = len(stats["layers"][(env.sim.model.camera_name2id("agentview"), False, 64, 64)]["parts"])
        assert parts >= 5, stats  # the world, the robot's base and the objects each have their part
        # drawn every frame, the parts of RGB and masks would take 2 * parts * frames draws; reused, under half that
        assert stats["still_draws"] < parts * frames, stats
        assert stats["seg_from_rgb"] >= frames - 2, stats
    with LiberoEnv("libero_object", 1, get_config("lite"), depth=True) as env:
        assert env.layer_stats["part_tol"] == 0.0


def test_demo_file_of_another_expert_site_sizes_is_refused(tmp_path):
    """A task file whose demos the expert made with other region sizes (`expert_site_sizes`; absent: the shrunk sites
    of every demo set before 2026-12-18) is refused by name instead of being reused or extended, and is kept."""
    import h5py

    from oawam_lite.data import DatasetError
    from oawam_lite.sim.demos import _check_site_sizes

    for made, refused in (("libero", False), ("model", True), (None, True)):
        path = tmp_path / f"{made}_demo.hdf5"
        with h5py.File(path, "w") as f:
            g = f.create_group("data")
            if made is not None:
                g.attrs["expert_site_sizes"] = made
        if refused:
            with pytest.raises(DatasetError, match=r"expert_site_sizes.*is 'model', but today's expert reads region "
                                                   r"sizes as 'libero'.*delete the file"):
                _check_site_sizes(path)
            assert path.exists()
        else:
            _check_site_sizes(path)


def test_demo_step_cap_never_cuts_below_the_suites_evaluation_limit():
    """A demo may take as long as the suite's evaluation allows (libero_10's expert episodes reach 400 steps and more,
    past the lite preset's cap), and the suites whose limit is below the preset's cap keep the cap their demos were
    made with (libero_object's shipped demo set does not change)."""
    from oawam_lite.config import SUITE_MAX_STEPS
    from oawam_lite.sim.demos import demo_step_cap

    cfg = get_config("lite")
    for suite, limit in SUITE_MAX_STEPS.items():
        assert demo_step_cap(cfg, suite) >= limit, suite
    assert demo_step_cap(cfg, "libero_10") == 520
    assert demo_step_cap(cfg, "libero_object") == cfg.demo_max_steps == 400
