"""The scripted expert on real LIBERO tasks: sampled layouts on fixtures, fixture-aware grasps, named failures.

Each simulator test builds one state-only env (no cameras; libero_10 9's is built once for the three tests that
read it) and runs at most one short episode (~5 s of CPU).
"""

import numpy as np
import pytest

from oawam_lite.config import get_config


def _settle(env, seed: int) -> None:
    """Reset `env` with `seed` and let the objects fall and settle as the expert's own first steps do (gripper open)."""
    from oawam_lite.sim.settle import EXPERT_SETTLE_STEPS

    env.reset(seed=seed)
    for _ in range(EXPERT_SETTLE_STEPS):
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))


@pytest.mark.sim
def test_sampled_bowl_on_the_stove_starts_on_the_stove():
    """LIBERO samples "on the stove" from the stove's site before the stove moves: without homing the placed
    fixtures first (LiberoEnv.reset) the bowl was put ~0.4 m beside the stove and fell off the table."""
    from oawam_lite.sim.env import LiberoEnv
    from oawam_lite.sim.expert import object_points

    env = LiberoEnv("libero_spatial", 7, get_config("debug"), cameras=False)
    try:
        for seed in (0, 1):
            env.reset(seed=seed)
            for _ in range(15):
                env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
            bowl, stove = object_points(env, "akita_black_bowl_1"), object_points(env, "flat_stove_1")
            centre = (bowl.min(0) + bowl.max(0)) / 2
            assert np.all(centre[:2] > stove.min(0)[:2]) and np.all(centre[:2] < stove.max(0)[:2]), (seed, centre)
            assert bowl[:, 2].min() > stove[:, 2].max() - 0.03, "the bowl rests on the stove, not below the table"
    finally:
        env.close()


@pytest.mark.sim
def test_expert_lifts_the_bowl_out_of_the_drawer_and_places_it():
    """libero_spatial 4: the bowl sits in the open top drawer. The grasp must keep the hand clear of the drawer's
    walls (was 'could not lift' 19/20) and the carry must rise over them before crossing (was dragged into them)."""
    from oawam_lite.sim.env import LiberoEnv
    from oawam_lite.sim.expert import run_episode

    env = LiberoEnv("libero_spatial", 4, get_config("debug"), cameras=False)
    try:
        r = run_episode(env, seed=10_000)
        assert r["success"], r["reason"]
        assert r["steps"] < 320
    finally:
        env.close()


@pytest.mark.sim
def test_unsupported_goal_fails_at_once_with_its_name():
    """A goal predicate with no primitive (here (TurnOff ...), which no LIBERO-suite task asks for) fails the episode
    at step 0 naming the predicate, instead of running the rest of the plan and reporting a timeout."""
    from oawam_lite.sim.env import LiberoEnv
    from oawam_lite.sim.expert import ScriptedExpert

    env = LiberoEnv("libero_10", 3, get_config("debug"), cameras=False)
    try:
        env.reset(seed=10_000)
        goal = env.raw.parsed_problem["goal_state"]
        env.raw.parsed_problem["goal_state"] = [["turnoff", "white_cabinet_1"], *goal]
        try:
            ex = ScriptedExpert(env)
        finally:
            env.raw.parsed_problem["goal_state"] = goal
        assert not ex.supported() and ex.act() is None
        assert ex.failed_reason == "unsupported goal ('turnoff', 'white_cabinet_1')"
    finally:
        env.close()


@pytest.mark.sim
def test_bowl_goes_into_the_bottom_drawer_and_the_drawer_is_pushed_shut():
    """libero_10 3 (In bowl bottom_drawer) (Close bottom_drawer): Close is a primitive, planned after what goes in.
    The open bottom drawer shows 9.5 cm under the middle one, less than the bowl: it is widened from inside first
    (a bowl lowered over the gap lands tilted on the front wall and jams the drawer), then pushed shut."""
    from oawam_lite.sim.env import LiberoEnv
    from oawam_lite.sim.expert import ScriptedExpert, run_episode

    env = LiberoEnv("libero_10", 3, get_config("debug"), cameras=False)
    try:
        env.reset(seed=10_000)
        ex = ScriptedExpert(env)
        assert ex.supported() and [s[0] for s in ex.plan] == ["open_drawer", "pick_place", "close"]
        r = run_episode(env, seed=10_000)
        assert r["success"], r["reason"]
        assert r["steps"] < 450
    finally:
        env.close()


@pytest.fixture(scope="module")
def microwave_env():
    """libero_10 9's state-only env, built once for the tests that read it (each resets it to its own seed)."""
    from oawam_lite.sim.env import LiberoEnv

    env = LiberoEnv("libero_10", 9, get_config("debug"), cameras=False)
    yield env
    env.close()


@pytest.mark.sim
def test_close_door_pushes_the_microwave_door_shut(microwave_env):
    """libero_10 9 starts with the microwave door open at -1.3 rad: close_door follows the door round its hinge
    until LIBERO's (Close microwave_1) holds."""
    from oawam_lite.sim.expert import ScriptedExpert

    env = microwave_env
    env.reset(seed=10_000)
    for _ in range(15):
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    ex = ScriptedExpert(env)
    assert not ex._closed("microwave_1")
    n = 0
    for a in ex.close_door("microwave_1"):
        env.step(a)
        n += 1
    assert not ex.failed_reason, ex.failed_reason
    assert ex._closed("microwave_1") and n < 200, n


@pytest.mark.sim
def test_only_the_microwaves_roofed_region_has_a_side_opening(microwave_env):
    """libero_10 9: the heating region sits under the microwave's roof with one open side, so the expert puts the
    mug in from that side; the microwave's top and the table's regions have no roof over them and give None."""
    from oawam_lite.sim.expert import ScriptedExpert

    env = microwave_env
    env.reset(seed=10_000)
    ex = ScriptedExpert(env)
    side = ex._side_opening("microwave_1_heating_region")
    assert side is not None
    assert np.isclose(np.linalg.norm(side["out"]), 1.0) and abs(float(side["out"] @ side["lat"])) < 1e-9
    assert side["floor"] < side["centre"][2] < side["roof"]
    assert side["lat_lo"] < float(side["centre"][:2] @ side["lat"]) < side["lat_hi"]
    for site in env.raw.object_sites_dict:
        if site != "microwave_1_heating_region":
            assert ex._side_opening(site) is None, site


@pytest.mark.sim
def test_mug_goes_into_the_microwave_through_its_side_and_the_door_is_shut(microwave_env):
    """libero_10 9 end to end: the door is pushed further open, the mug carried in through the open side under the
    roof (a top-down hand would set it on the roof), then the door pushed shut: LIBERO's success check holds."""
    from oawam_lite.sim.expert import run_episode

    out = run_episode(microwave_env, seed=10_000)
    assert out["success"], out["reason"]
    assert out["steps"] < 500, out["steps"]


@pytest.mark.sim
def test_timeout_names_the_phase_and_the_unmet_goal():
    from oawam_lite.sim.env import LiberoEnv
    from oawam_lite.sim.expert import run_episode

    env = LiberoEnv("libero_object", 0, get_config("debug"), cameras=False)
    try:
        r = run_episode(env, seed=10_000, max_steps=40)
        assert not r["success"] and r["steps"] == 40
        assert r["reason"].startswith("timeout in grasp alphabet_soup_1"), r["reason"]
        assert "unmet: (in alphabet_soup_1 basket_1_contain_region)" in r["reason"]
    finally:
        env.close()


@pytest.mark.sim
def test_open_drawer_first_takes_the_bowl_out_from_under_the_drawer():
    """libero_goal 3, seed 10000: the opened top drawer passes 10 cm above the bowl and covers 3 cm of it, where no
    top-down grasp fits (the task was 1/20). open_drawer drags the bowl (picked later in the plan; rim pinched, slid on
    the table, `ExpertParams.sweep_drag`) out of the drawer's sweep first, then opens the drawer: the drawer ends open
    and the bowl's footprint clear of it."""
    from oawam_lite.sim.env import LiberoEnv
    from oawam_lite.sim.expert import ScriptedExpert, _geom_points, collision_geoms, object_points

    env = LiberoEnv("libero_goal", 3, get_config("debug"), cameras=False)
    try:
        _settle(env, seed=10_000)
        ex = ScriptedExpert(env)
        site = "wooden_cabinet_1_top_region"
        j, opendir, thresh = ex._drawer(site)
        assert [o for o, _ in ex._in_sweep(j, opendir, thresh, ["akita_black_bowl_1"])] == ["akita_black_bowl_1"]
        n = 0
        for a in ex.open_drawer(site):
            env.step(a)
            n += 1
        assert not ex.failed_reason, ex.failed_reason
        assert ex._is_open(j, thresh) and n < 250, n
        m, d = env.sim.model._model, env.sim.data._data
        drawer = np.concatenate([_geom_points(m, d, g) for g in collision_geoms(m, {m.jnt_bodyid[j]})])
        bowl = object_points(env, "akita_black_bowl_1")
        apart = (bowl[:, :2].max(0) < drawer[:, :2].min(0)) | (bowl[:, :2].min(0) > drawer[:, :2].max(0))
        assert apart.any(), (bowl.min(0), bowl.max(0), drawer.min(0), drawer.max(0))
    finally:
        env.close()


@pytest.mark.sim
def test_region_sizes_do_not_depend_on_the_cameras():
    """robosuite shrinks every site to 1e-8 in an env with segmentation cameras; the expert reads LIBERO's own region
    sizes (`site_sizes="libero"`, the default), so it plans the same episode with cameras as without (the same final
    state). `site_sizes="model"` (the shrunk sites: how every demo set before 2026-12-18 was made) is kept to
    reproduce those demos: libero_object task 0, seed 100006 then fails with cameras (the soup, released from the
    region's centre height, lands on the rim) and succeeds without."""
    from oawam_lite.sim.env import LiberoEnv
    from oawam_lite.sim.expert import ExpertParams, ScriptedExpert, run_episode, site_box

    cfg = get_config("lite")
    out = {}
    for cams, sizes in ((False, "libero"), (True, "libero"), (True, "model")):
        env = LiberoEnv("libero_object", 0, cfg, cameras=cams, mesh_grid_mm=0.0)
        try:
            if not cams:
                env.reset(seed=100006)
                with pytest.raises(ValueError, match="site_sizes must be 'model' or 'libero'"):
                    ScriptedExpert(env, ExpertParams(site_sizes="xml"))
            if cams and sizes == "model":
                env.reset(seed=100006)
                assert np.abs(site_box(env, "basket_1_contain_region")[1]).max() < 1e-7  # the shrunk site
                assert site_box(env, "basket_1_contain_region", "libero")[1][2] > 0.05  # LIBERO's region
            params = None if sizes == "libero" else ExpertParams(site_sizes=sizes)  # None: the default
            r = run_episode(env, seed=100006, max_steps=cfg.demo_max_steps, noise=cfg.demo_noise, params=params)
            out[cams, sizes] = (r["success"], r["steps"], env.get_flat_state())
        finally:
            env.close()
    assert out[False, "libero"][:2] == out[True, "libero"][:2] == (True, 175)
    np.testing.assert_array_equal(out[False, "libero"][2], out[True, "libero"][2])
    assert out[True, "model"][:2] == (False, 175)


@pytest.mark.sim
def test_a_failed_rim_pinch_is_retried_on_another_side():
    """libero_goal 5, the plate: whether a pinch of its sloped rim holds changes with the side, so a retry that
    repeats the side that failed fails again. Each attempt of one pick takes a side at least 12 deg from the
    ones before; a new pick starts from the best side again."""
    from oawam_lite.sim.env import LiberoEnv
    from oawam_lite.sim.expert import ScriptedExpert, _wrap_pi

    env = LiberoEnv("libero_goal", 5, get_config("debug"), cameras=False)
    try:
        _settle(env, seed=10_000)
        ex = ScriptedExpert(env)
        sides = [ex.plan_grasp("plate_1")[1] for _ in range(3)]
        gaps = [abs(_wrap_pi(a - b)) for i, a in enumerate(sides) for b in sides[:i]]
        assert min(gaps) >= np.radians(12) - 1e-9, np.degrees(sides)
        ex.rim_tried = []  # what pick_place does at a new pick
        assert ex.plan_grasp("plate_1")[1] == pytest.approx(sides[0])
    finally:
        env.close()


@pytest.mark.sim
def test_the_plate_is_dragged_on_the_table_into_the_region():
    """libero_goal 5, seed 10000 (a seed whose carried plate swung down from its pinched rim: 'could not lift'): the
    expert slides the plate with its rim pinched. Its planned route ends inside the region's box shrunk by 1.5 cm;
    the episode succeeds within libero_goal's 300-step horizon, and the plate's bottom never rises 1 cm above where
    it settled (it is slid, not carried)."""
    from oawam_lite.sim.env import LiberoEnv
    from oawam_lite.sim.expert import ScriptedExpert, object_points, run_episode, site_box
    from oawam_lite.sim.settle import EXPERT_SETTLE_STEPS

    env = LiberoEnv("libero_goal", 5, get_config("debug"), cameras=False)
    try:
        _settle(env, seed=10_000)
        ex = ScriptedExpert(env)
        pts = object_points(env, "plate_1")
        g, yaw, _ = ex.plan_grasp("plate_1")
        goal, half = site_box(env, "main_table_stove_front_region", "libero")
        route = ex._drag_route("plate_1", pts, goal, half, g, yaw)
        assert np.all(np.abs(route[-1] - goal[:2]) <= half[:2] - 0.015 + 1e-9), route

        heights = []
        r = run_episode(env, seed=10_000, record=lambda obs, a: heights.append(object_points(env, "plate_1")[:, 2].min()))
        assert r["success"], r["reason"]
        assert r["steps"] <= 300  # libero_goal's evaluation horizon
        settled = heights[EXPERT_SETTLE_STEPS]
        assert max(heights[EXPERT_SETTLE_STEPS:]) - settled < 0.01
    finally:
        env.close()


def test_expert_table_resumes_whole_task_kinds_and_renders_the_doc_block(tmp_path, monkeypatch):
    """`success_table(kinds=both, resume=True)` keeps the rows of every (task, init kind) measured whole and measures
    a part-measured or missing one again; `success_markdown` gives each task's sampled and fixed rates and its named
    failures; `write_doc_table` replaces only the marked block and refuses a doc without it, unchanged."""
    import pandas as pd

    from oawam_lite.sim import env as sim_env
    from oawam_lite.sim import expert as E

    class FakeEnv:  # the table's episodes come from episode_fn: no simulator is built
        def __init__(self, suite, task, cfg, cameras=True):
            self.task_name = sim_env.task_names(suite)[task]

        def close(self):
            pass

    monkeypatch.setattr(sim_env, "LiberoEnv", FakeEnv)
    calls = []

    def episode(env, seed=None, init_state=None):
        calls.append((env.task_name, seed, init_state))
        task0 = env.task_name == sim_env.task_names("libero_goal")[0]
        ok = task0 or init_state != 1  # task 5's fixed init state 1 fails, every other episode succeeds
        # task 0's fixed init state 2 succeeds, but past libero_goal's 300-step evaluation horizon
        steps = 350 if task0 and init_state == 2 else 100
        return dict(success=ok, steps=steps, reason="" if ok else "could not lift plate_1")

    out = tmp_path / "expert.csv"
    cfg = get_config("lite")
    df = E.success_table(cfg, ["libero_goal"], 3, tasks=[0, 5], out_csv=out, kinds=["sampled", "fixed"],
                         episode_fn=episode)
    assert len(df) == 12 and len(calls) == 12 and pd.read_csv(out).shape[0] == 12
    # cut task 5's fixed rows short: a resumed run keeps the three whole (task, kind) groups, re-runs that one
    d = pd.read_csv(out)
    d[~((d.task_id == 5) & (d.init_state == 2))].to_csv(out, index=False)
    calls.clear()
    df2 = E.success_table(cfg, ["libero_goal"], 3, tasks=[0, 5], out_csv=out, kinds=["sampled", "fixed"],
                          resume=True, episode_fn=episode)
    assert calls == [(sim_env.task_names("libero_goal")[5], None, k) for k in range(3)]
    assert len(df2) == 12 and not df2.duplicated(["task_id", "seed", "init_state"]).any()
    # a part-measured task that this run does not cover keeps its rows (nothing already written is lost)
    d = pd.read_csv(out)
    d[~((d.task_id == 5) & (d.init_state == 2))].to_csv(out, index=False)
    calls.clear()
    df3 = E.success_table(cfg, ["libero_goal"], 3, tasks=[0], out_csv=out, kinds=["sampled", "fixed"],
                          resume=True, episode_fn=episode)
    assert calls == [] and len(df3) == 11 and len(pd.read_csv(out)) == 11
    # a resume with nothing left to run leaves the file as it is, byte for byte (its row order too)
    pd.read_csv(out).iloc[::-1].to_csv(out, index=False)
    before = out.read_bytes()
    E.success_table(cfg, ["libero_goal"], 3, tasks=[0], out_csv=out, kinds=["sampled", "fixed"], resume=True,
                    episode_fn=episode)
    assert calls == [] and out.read_bytes() == before
    md = E.success_markdown(df2)
    row5 = next(line for line in md.splitlines() if "| 5 |" in line)
    assert "| 3/3 (100%) | 2/3 (67%) |" in row5 and "**not solved**" in row5 and "could not lift plate_1 x1" in row5
    assert "| 5/6 (83%) in 300 | **not solved** |" in row5
    row0 = next(line for line in md.splitlines() if "| 0 |" in line)
    # solved on both kinds, but the success at 350 steps is past the horizon: 5 of 6 in time, named below the table
    assert "| 3/3 (100%) | 3/3 (100%) |" in row0 and "| 5/6 (83%) in 300 | solved |" in row0
    assert "within the suite's evaluation horizon" in md and "libero_goal 0 (5/6)." in md
    assert md.rstrip().endswith(f"Solved (>= 90% on both kinds): {md.count('| solved |')} of the "
                                f"{md.count('| libero_goal |')} tasks in the table.")
    doc = tmp_path / "doc.md"
    doc.write_text("intro\n")
    with pytest.raises(ValueError, match="no expert-table block"):
        E.write_doc_table(doc, md, str(out))
    assert doc.read_text() == "intro\n"
    begin, end = E.EXPERT_TABLE_MARKS
    doc.write_text(f"intro\n{begin}\nold table\n{end}\nafter\n")
    E.write_doc_table(doc, md, str(out))
    text = doc.read_text()
    assert "old table" not in text and row5 in text and text.startswith("intro\n") and text.endswith(f"{end}\nafter\n")
    with pytest.raises(ValueError, match="kinds"):
        E.success_table(cfg, ["libero_goal"], 1, tasks=[0], kinds=["random"], episode_fn=episode)
