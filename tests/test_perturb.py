"""The seven perturbation axes: each changes the scene (model parameters or pixels), levels are
validated, and the expert still solves the task at the mildest level."""

import numpy as np
import pytest

from oawam_lite.config import get_config
from oawam_lite.sim import perturb


def test_axes_and_levels():
    assert perturb.AXES == ("camera", "robot", "layout", "light", "background", "language", "noise")
    assert all(perturb.LEVELS[a] == (1, 2, 3, 4, 5) for a in perturb.AXES)
    with pytest.raises(ValueError, match=r"level 6 out of range for axis 'camera'.*\[1, 2, 3, 4, 5\]"):
        perturb.check("camera", 6)
    with pytest.raises(ValueError, match=r"unknown perturbation axis 'blur'.*noise"):
        perturb.transform_obs({}, "blur", 1, 0)
    with pytest.raises(ValueError, match="level 0"):
        perturb.transform_obs({"instruction": "x"}, "language", 0, 0)


def test_language_paraphrase_graded_and_seeded():
    ins = "pick up the black bowl next to the ramekin and place it on the plate"
    outs = [perturb.paraphrase(ins, lv, seed=0) for lv in perturb.LEVELS["language"]]
    assert all(o != ins for o in outs) and len(set(outs)) == 5
    assert all("bowl" in o and "plate" in o for o in outs)  # the objects stay named
    assert perturb.paraphrase(ins, 4, 3) == perturb.paraphrase(ins, 4, 3)
    assert len(outs[-1]) > len(outs[0])  # rising distance adds words
    obs = perturb.transform_obs({"instruction": ins, "agentview_rgb": np.zeros((4, 4, 3), np.uint8)}, "language", 1, 0)
    assert obs["instruction"] == outs[0] and obs["agentview_rgb"].sum() == 0


def test_noise_only_on_third_person_view_and_grows_with_level():
    r = np.random.default_rng(0)
    img = np.zeros((64, 64, 3), np.uint8)
    img[16:48, 16:48] = r.integers(100, 255, (32, 32, 3))  # a textured square
    obs = {"agentview_rgb": img, "eye_in_hand_rgb": img.copy(), "seg": np.ones((64, 64), np.int32)}
    for seed in range(len(perturb.NOISE_KINDS)):  # every kind
        diffs = [np.abs(perturb.transform_obs(obs, "noise", lv, seed)["agentview_rgb"].astype(int) - img).mean()
                 for lv in (1, 5)]
        assert 0 < diffs[0] < diffs[1], (perturb.NOISE_KINDS[seed], diffs)
    out = perturb.transform_obs(obs, "noise", 3, 1)
    assert out["eye_in_hand_rgb"] is obs["eye_in_hand_rgb"] and out["seg"] is obs["seg"]
    np.testing.assert_array_equal(out["agentview_rgb"], perturb.transform_obs(obs, "noise", 3, 1)["agentview_rgb"])


def test_layout_bddl_adds_distractors_and_shifts_regions():
    from oawam_lite.sim.env import bddl_path

    text = bddl_path("libero_object", 0).read_text()
    new, added, off = perturb.layout_bddl(text, 2, np.random.default_rng(0), ["alphabet_soup_1", "basket_1"])
    assert len(added) == 2 and all(f"{n} - " in new for n in added)
    assert all(f"(On {n} floor_distractor_region_" in new for n in added)
    assert "-0.145 -0.265" not in new and abs(np.linalg.norm(off) - 0.02) < 1e-9  # regions moved by 2 cm


@pytest.mark.sim
def test_model_axes_change_params_and_expert_solves_level_1():
    """camera, light, background, robot, layout on one state-only env; the expert succeeds after each."""
    from oawam_lite.sim.env import LiberoEnv
    from oawam_lite.sim.expert import run_episode

    env = LiberoEnv("libero_object", 0, get_config("debug"), cameras=False)
    try:
        env.reset(seed=0)
        m = env.sim.model._model
        cid = m.cam("agentview").id
        before = dict(cam=m.cam_pos[cid].copy(), light=m.light_diffuse.copy(), mat=m.mat_rgba.copy())
        for axis in ("camera", "light", "background"):
            perturb.apply(env, axis, 1, seed=0)
        assert np.linalg.norm(m.cam_pos[cid] - before["cam"]) > 0.05
        assert np.abs(m.light_diffuse - before["light"]).max() > 0.01
        assert np.abs(m.mat_rgba - before["mat"]).max() > 0.01
        with pytest.raises(ValueError, match="already applied"):
            perturb.apply(env, "camera", 2, seed=0)
        assert run_episode(env, seed=7)["success"]
        # robot: joints move away from LIBERO's init by 0.1 rad, on fixed init states too
        q_ref = env.reset(init_state=0)["robot"]["joints"]
        perturb.apply(env, "robot", 1, seed=0)
        q = env.reset(init_state=0)["robot"]["joints"]
        assert abs(np.linalg.norm(q - q_ref) - 0.1) < 0.02
        assert run_episode(env, seed=7)["success"]
        # layout: a distractor appears in the model; fixed init states still load; expert solves
        n_body = env.sim.model._model.nbody
        info = perturb.apply(env, "layout", 1, seed=0)
        assert env.sim.model._model.nbody > n_body and info["distractors"][0] in env.object_names
        assert np.linalg.norm(env.sim.model._model.cam_pos[cid] - before["cam"]) > 0.05  # camera kept
        obs = env.reset(init_state=0)
        assert info["distractors"][0] in obs["object_poses"]
        assert run_episode(env, seed=7)["success"]
    finally:
        env.close()


@pytest.mark.sim
def test_image_axes_change_rendered_pixels():
    from oawam_lite.sim.env import LiberoEnv

    cfg = get_config("debug")
    env = LiberoEnv("libero_object", 0, cfg)
    try:
        base = env.reset(seed=1)
        for axis in ("camera", "light", "background", "noise", "language"):
            perturb.apply(env, axis, 1, seed=0)
            obs = env.reset(seed=1)
            diff = np.abs(obs["agentview_rgb"].astype(int) - base["agentview_rgb"]).mean()
            if axis == "language":
                assert obs["instruction"] != base["instruction"]
            else:
                assert diff > 2.0, (axis, diff)
            base = obs
        assert set(env.perturbations) == {"camera", "light", "background", "noise", "language"}
    finally:
        env.close()


@pytest.mark.sim
def test_clear_restores_the_scene():
    from oawam_lite.sim.env import LiberoEnv

    env = LiberoEnv("libero_object", 0, get_config("debug"))
    try:
        base = env.reset(seed=1)["agentview_rgb"]
        for axis in ("camera", "light", "background", "noise"):
            perturb.apply(env, axis, 3, seed=1)
        assert np.abs(env.reset(seed=1)["agentview_rgb"].astype(int) - base).mean() > 5
        perturb.clear(env)
        np.testing.assert_array_equal(env.reset(seed=1)["agentview_rgb"], base)
        perturb.apply(env, "camera", 5, seed=1)  # a cleared env takes a new level
    finally:
        env.close()


@pytest.mark.sim
def test_layout_episode_does_not_depend_on_the_episodes_before_it():
    """A layout-perturbed fixed init state loads the same state whatever was run before it in the env (the
    distractor relocation used one generator for every reset: task 7, level 3, init 1 took 174 steps after init
    0 and 172 in a fresh env). The placement sampler is seeded per episode, as `evaluate.run_episode` seeds it."""
    from oawam_lite.sim.env import LiberoEnv

    env = LiberoEnv("libero_object", 7, get_config("debug"), cameras=False)
    try:
        perturb.apply(env, "layout", 3, seed=0)
        first = {k: env.reset(init_state=k, seed=100 + k) and env.get_flat_state() for k in (1, 2)}
        env.reset(init_state=0, seed=100)
        for _ in range(5):
            env.step(np.array([0.3, 0, 0, 0, 0, 0, -1.0]))
        for k in (2, 1):  # other order, after an episode
            env.reset(init_state=k, seed=100 + k)
            np.testing.assert_array_equal(env.get_flat_state(), first[k])
    finally:
        env.close()
