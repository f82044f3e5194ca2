"""Tests of closed-loop evaluation: one short real rollout end to end writes a correct CSV row, the same seed
gives the same episode twice, and the swap-binding / diagnostics math on tiny inputs."""

import numpy as np
import pandas as pd
import pytest
import torch

from oawam_lite.evaluate import episode_seed
from oawam_lite.metrics import alpha_kl, slot_type_mass, swap_cosine
from oawam_lite.results import ROLLOUT_COLUMNS, ROLLOUT_EXTRA, SLOT_TYPES


def test_swap_cosine_worked_examples():
    t = np.linspace(0, 1, 10)[:, None]
    orig = np.hstack([t, 0 * t, 0 * t])
    p_tgt, p_swap = np.array([0.0, 0.0, 0.9]), np.array([0.2, 0.0, 0.9])  # swapped object lies along +x
    along = orig + np.hstack([0.1 * t, 0 * t, 0 * t])
    assert swap_cosine(orig, along, p_tgt, p_swap)[0] == pytest.approx(1.0)
    against = orig - np.hstack([0.1 * t, 0 * t, 0 * t])
    assert swap_cosine(orig, against, p_tgt, p_swap)[0] == pytest.approx(-1.0)
    sideways = orig + np.hstack([0 * t, 0.1 * t, 0 * t])
    assert swap_cosine(orig, sideways, p_tgt, p_swap)[0] == pytest.approx(0.0, abs=1e-12)
    cos, rn, dn = swap_cosine(orig, orig, p_tgt, p_swap)  # no deflection at all: no binding
    assert cos == 0.0 and rn == 0.0 and dn == pytest.approx(0.2)
    with pytest.raises(ValueError, match="undefined"):
        swap_cosine(orig, along, p_tgt, p_tgt)
    with pytest.raises(ValueError, match=r"\(T, 3\)"):
        swap_cosine(orig[:, :2], along, p_tgt, p_swap)


def test_alpha_kl_and_slot_type_mass():
    rng = np.random.default_rng(0)
    a = rng.random((4, 6))
    a /= a.sum(-1, keepdims=True)
    assert alpha_kl(a, a) == pytest.approx(0.0, abs=1e-12)
    assert alpha_kl(a, a[:, ::-1]) > 0
    valid = np.array([1, 1, 1, 1, 0, 0], bool)
    m = slot_type_mass(a, valid, target=1, reference=2)
    assert m.shape == (4, len(SLOT_TYPES))
    np.testing.assert_allclose(m.sum(-1), 1.0)
    np.testing.assert_allclose(m[:, SLOT_TYPES.index("target")], a[:, 1])
    np.testing.assert_allclose(m[:, SLOT_TYPES.index("padding")], a[:, 4] + a[:, 5])


def _rows_job(job):
    """A stand-in job function (module level, so a spawned worker can import it): yields job['n'] rows, then
    raises if job['fail'] is set."""
    import time

    for e in range(job["n"]):
        yield {"job": job["name"], "episode": e}
    if job.get("fail"):
        time.sleep(job["fail"])
        raise RuntimeError(f"job {job['name']} broke after {job['n']} episodes")


@pytest.mark.parametrize("workers", [1, 2])
def test_jobs_hand_over_each_episode_before_a_later_one_fails(workers):
    """An evaluation that dies keeps every episode that ended: rows reach on_rows one episode at a time, in
    process and from a spawn pool, and those that came before a job's error are not lost."""
    from oawam_lite.evaluate import _run_jobs

    got = []
    jobs = [dict(fn=_rows_job, name="a", n=3), dict(fn=_rows_job, name="b", n=2)]
    _run_jobs(jobs, workers, 5, "test", got.append)
    assert all(len(r) == 1 for r in got)  # one call per episode, not one per job
    assert sorted((r[0]["job"], r[0]["episode"]) for r in got) == [("a", 0), ("a", 1), ("a", 2), ("b", 0), ("b", 1)]

    got.clear()
    jobs = [dict(fn=_rows_job, name="a", n=2), dict(fn=_rows_job, name="b", n=1, fail=2.0)]
    with pytest.raises(RuntimeError, match="job b broke after 1 episodes"):
        _run_jobs(jobs, workers, 3, "test", got.append)
    kept = {(r[0]["job"], r[0]["episode"]) for r in got}
    assert ("b", 0) in kept  # the failing job's finished episode was written before the error surfaced
    if workers == 1:
        assert kept == {("a", 0), ("a", 1), ("b", 0)}


def test_episode_seed_depends_only_on_identity():
    s = episode_seed(0, "libero_object", 3, "camera", 2, 5)
    assert s == episode_seed(0, "libero_object", 3, "camera", 2, 5)
    assert len({episode_seed(0, "libero_object", 3, "camera", 2, e) for e in range(50)}) == 50
    assert s != episode_seed(1, "libero_object", 3, "camera", 2, 5)
    assert 0 <= s < 2**31


@pytest.fixture(scope="module")
def debug_checkpoint(tmp_path_factory):
    """A debug-preset checkpoint (random weights: this tests the machinery, not the policy) and its VQ."""
    import dataclasses

    from safetensors.torch import save_file

    from oawam_lite import checkpoint as ckpt
    from oawam_lite.config import get_config
    from oawam_lite.model import OAWAM
    from oawam_lite.vq import LiteVQ

    torch.manual_seed(0)
    cfg = get_config("debug")
    root = tmp_path_factory.mktemp("ckpts")
    stats = {"action_p01": [-0.5] * 6, "action_p99": [0.5] * 6, "state_p01": [-1.0] * 7, "state_p99": [1.0] * 7}
    folder = ckpt.save(root / "debug_V0_stage2", OAWAM(cfg).state_dict(),
                       dict(preset="debug", variant="V0", stage=2, step=0, data_stats=stats,
                            config=dataclasses.asdict(cfg)))  # as training records it
    save_file(LiteVQ(cfg).state_dict(), str(root / "vq_debug.safetensors"))
    return folder


@pytest.mark.sim
def test_one_rollout_end_to_end_writes_csv_row_and_repeats(debug_checkpoint, tmp_path):
    from oawam_lite.evaluate import evaluate

    out = tmp_path / "eval.csv"
    df = evaluate(debug_checkpoint, "libero_object", episodes=1, seeds=[0], tasks=[0], out_csv=out, max_steps=12,
                  video=tmp_path / "roll.gif")
    rows = pd.read_csv(out)
    assert list(rows.columns) == list(ROLLOUT_COLUMNS + ROLLOUT_EXTRA) + ["host"]
    assert len(rows) == 1 and len(df) == 1
    r = rows.iloc[0]
    from oawam_lite.util import host_id

    assert r["host"] == host_id() and "mujoco" in r["host"]  # the machine and libraries that ran the episode
    assert r["checkpoint"].endswith("debug_V0_stage2") and r["variant"] == "V0" and r["preset"] == "debug"
    assert (r["suite"], r["task"], r["axis"], r["level"], r["seed"], r["episode"]) == ("libero_object", 0, "none",
                                                                                        0, 0, 0)
    assert r["init_state"] == 0 and isinstance(bool(r["success"]), bool)
    assert r["steps"] == 12 or (r["success"] and r["steps"] < 12)  # the limit, unless the env said success
    assert (tmp_path / "roll.gif").stat().st_size > 0
    from oawam_lite.checkpoint import read_meta

    assert r["weights_sha256"] == read_meta(debug_checkpoint)["weights_sha256"]
    # rerun into the same file: the episode of these weights is there already, so it resumes (nothing twice)
    again = evaluate(debug_checkpoint, "libero_object", episodes=1, seeds=[0], tasks=[0], out_csv=out,
                     max_steps=12)
    assert len(again) == 0 and len(pd.read_csv(out)) == 1
    # same checkpoint + same seed into another file -> the same row again
    out2 = tmp_path / "eval2.csv"
    evaluate(debug_checkpoint, "libero_object", episodes=1, seeds=[0], tasks=[0], out_csv=out2, max_steps=12)
    cols = ["success", "steps", "init_state", "target_lost", "target_attn"]
    assert pd.read_csv(out2).iloc[0][cols].tolist() == rows.iloc[0][cols].tolist()
    # another query interval is another episode: its row carries axis 'replan<k>', beside the protocol's row
    from oawam_lite.config import get_config

    k = max(1, get_config("debug").chunk // 2)
    evaluate(debug_checkpoint, "libero_object", episodes=1, seeds=[0], tasks=[0], out_csv=out, max_steps=12,
             replan=k)
    assert sorted(pd.read_csv(out)["axis"]) == sorted(["none", f"replan{k}"])
    for bad in (0, get_config("debug").chunk + 1):
        with pytest.raises(ValueError, match="replan must be in"):
            evaluate(debug_checkpoint, "libero_object", episodes=1, tasks=[0], out_csv=out, replan=bad)
    # likewise another number of Euler steps of the action head
    n = get_config("debug").euler_steps + 1
    evaluate(debug_checkpoint, "libero_object", episodes=1, seeds=[0], tasks=[0], out_csv=out, max_steps=12,
             euler_steps=n)
    assert sorted(pd.read_csv(out)["axis"]) == sorted(["none", f"replan{k}", f"euler{n}"])
    with pytest.raises(ValueError, match="euler_steps must be a positive int"):
        evaluate(debug_checkpoint, "libero_object", episodes=1, tasks=[0], out_csv=out, euler_steps=0)
    with pytest.raises(ValueError, match="unperturbed episodes"):
        evaluate(debug_checkpoint, "libero_object", episodes=1, tasks=[0], out_csv=out, euler_steps=n,
                 init_from="demos")
    # and another scale of the action head's initial noise (0: deterministic), 100 being the paper's
    evaluate(debug_checkpoint, "libero_object", episodes=1, seeds=[0], tasks=[0], out_csv=out, max_steps=12,
             noise_pct=0)
    assert sorted(pd.read_csv(out)["axis"]) == sorted(["none", f"replan{k}", f"euler{n}", "noise0"])
    for bad in (-1, 101):
        with pytest.raises(ValueError, match="noise_pct must be in 0..100"):
            evaluate(debug_checkpoint, "libero_object", episodes=1, tasks=[0], out_csv=out, noise_pct=bad)


@pytest.mark.sim
def test_swap_binding_end_to_end(debug_checkpoint, tmp_path):
    """A2 on one short episode: a row with a finite cosine, the swap reaches the arm, both paths saved."""
    from oawam_lite.evaluate import swap_binding
    from oawam_lite.results import SWAP_COLUMNS, TRAJ_COLUMNS

    out, traj = tmp_path / "swap.csv", tmp_path / "traj.csv"
    swap_binding(debug_checkpoint, "libero_object", episodes=1, tasks=[0], horizon=6, out_csv=out, traj_csv=traj)
    rows = pd.read_csv(out)
    assert list(rows.columns) == list(SWAP_COLUMNS) + ["host"] and len(rows) == 1
    r = rows.iloc[0]
    from oawam_lite.util import host_id

    assert r["host"] == host_id()
    assert r["intervention"] == "address" and r["target_slot"] == 1 and r["swap_slot"] >= 2
    assert r["target_name"] != r["swap_name"] and -1.0 <= r["cosine"] <= 1.0
    assert r["residual_norm"] > 0  # swapping two addresses changed where the arm went
    tr = pd.read_csv(traj)
    assert list(tr.columns) == list(TRAJ_COLUMNS)
    assert (tr["condition"] == "orig").sum() == (tr["condition"] == "swap").sum() == 7  # t = 0..horizon
    assert set(tr["condition"]) == {"orig", "swap", "target", "swap_object"}
    from oawam_lite.checkpoint import read_meta

    assert r["weights_sha256"] == read_meta(debug_checkpoint)["weights_sha256"]
    # an interrupted / repeated run resumes: the pair of these weights is there, nothing is appended twice
    again = swap_binding(debug_checkpoint, "libero_object", episodes=1, tasks=[0], horizon=6, out_csv=out,
                         traj_csv=traj)
    assert len(again) == 0 and len(pd.read_csv(out)) == 1 and len(pd.read_csv(traj)) == len(tr)


def test_demo_init_states_read_in_demo_order_and_missing_file_is_named(tmp_path, monkeypatch):
    """The overfit check starts episodes from the training demos' recorded initial states, demo 0, 1, 2, ..."""
    import h5py

    from oawam_lite.evaluate import demo_init_states, evaluate
    from oawam_lite.sim.env import resolve_task

    monkeypatch.setenv("OAWAM_DATA", str(tmp_path))
    _, name = resolve_task("libero_object", 0)
    with pytest.raises(FileNotFoundError, match="no demonstrations of task 0"):
        demo_init_states("debug", "libero_object", 0)
    folder = tmp_path / "demos" / "debug" / "libero_object"
    folder.mkdir(parents=True)
    with h5py.File(folder / f"{name}_demo.hdf5", "w") as f:
        for i in (0, 1, 2, 10):  # demo_10 must come after demo_2
            f.create_group(f"data/demo_{i}").attrs["init_state"] = np.full(5, float(i))
    got = demo_init_states("debug", "libero_object", 0)
    assert [float(s[0]) for s in got] == [0.0, 1.0, 2.0, 10.0] and got[0].dtype == np.float64
    with pytest.raises(ValueError, match="init_from must be"):
        evaluate(tmp_path / "nowhere", "libero_object", init_from="train")


@pytest.mark.sim
def test_reproduction_check_matches_reruns_and_names_mismatches_and_refusals(debug_checkpoint, tmp_path, capsys):
    from oawam_lite.evaluate import evaluate
    from oawam_lite.reproduce import markdown, reproduce, sample_rows, shipped_rows

    res = tmp_path / "results"
    evaluate(debug_checkpoint, "libero_object", episodes=2, seeds=[0], tasks=[0], out_csv=res / "eval_V0.csv",
             max_steps=8)
    (res / "learning_curve").mkdir()
    (res / "learning_curve" / "eval_old.csv").write_text((res / "eval_V0.csv").read_text())  # never sampled
    rows = shipped_rows(res)
    assert len(rows) == 2 and set(rows["line"]) == {2, 3} and set(rows["source_file"]) == {"eval_V0.csv"}
    df = reproduce(res, n=2, out_csv=tmp_path / "repro.csv", progress=False, max_steps=8)
    assert list(df["status"]) == ["match", "match"], df
    assert "2 of 2 re-run shipped episodes match" in capsys.readouterr().out
    # a shipped row that does not hold what its episode gives is a mismatch, listed by file and line
    text = (res / "eval_V0.csv").read_text().splitlines()
    cells = text[1].split(",")
    steps_col = text[0].split(",").index("steps")
    cells[steps_col] = str(int(cells[steps_col]) + 1)
    text[1] = ",".join(cells)
    # and a row whose weights hash is not the checkpoint's is refused, both hashes named
    sha_col = text[0].split(",").index("weights_sha256")
    cells2 = text[2].split(",")
    cells2[sha_col] = "0" * 64
    text[2] = ",".join(cells2)
    (res / "eval_V0.csv").write_text("\n".join(text) + "\n")
    df = reproduce(res, n=2, progress=False, max_steps=8).set_index("line")
    out = capsys.readouterr().out
    assert df.loc[2, "status"] == "mismatch" and "steps" in df.loc[2, "why"]
    assert "was run on" not in df.loc[2, "why"]  # the row's host is this one: a mismatch is the kit's, not the host's
    assert "0 of the 1 re-run rows run on this host match exactly" in out
    assert df.loc[3, "status"] == "refused" and "0" * 64 in df.loc[3, "why"]
    assert "eval_V0.csv line 2" in out and "eval_V0.csv line 3" in out
    assert "0 of 2" in markdown(df.reset_index())
    # a step off is not exact, but the success is the shipped one: counted apart (the refused row is not re-run)
    assert "1 of the 1 re-run give the same success" in out and "1 of the 1 re-run" in markdown(df.reset_index())
    # the same row as if run on another host: still a mismatch, with both hosts named, and not counted as this host's
    host_col = text[0].split(",").index("host")
    cells = text[1].split(",")
    cells[host_col] = "another cpu; mujoco 0.0"
    (res / "eval_V0.csv").write_text("\n".join([text[0], ",".join(cells), text[2]]) + "\n")
    df = reproduce(res, n=2, progress=False, max_steps=8).set_index("line")
    assert df.loc[2, "status"] == "mismatch" and "the row was run on another cpu; mujoco 0.0, re-run on" in df.loc[2, "why"]
    assert "0 of the 0 re-run rows run on this host" in capsys.readouterr().out
    assert "- the re-run rows' host: another cpu; mujoco 0.0" in markdown(df.reset_index())
    # a row whose episode cannot be re-run (here: a task the suite does not have) is reported as such, the other rows
    # still run, and the comparison file keeps every row checked
    task_col = text[0].split(",").index("task")
    cells = text[1].split(",")
    cells[task_col] = "99"
    text[1] = ",".join(cells)
    (res / "eval_V0.csv").write_text("\n".join(text) + "\n")
    df = reproduce(res, n=2, out_csv=tmp_path / "repro2.csv", progress=False, max_steps=8).set_index("line")
    assert df.loc[2, "status"] == "error" and "task index 99" in df.loc[2, "why"]
    assert df.loc[3, "status"] == "refused"
    assert len(pd.read_csv(tmp_path / "repro2.csv")) == 2
    assert "1 could not be re-run" in capsys.readouterr().out
    # the sample is spread over (variant, axis) cells before it takes a second row of any cell
    fake = pd.DataFrame({"variant": ["V0"] * 5 + ["V1"], "axis": ["none"] * 6})
    assert set(sample_rows(fake, 2)["variant"]) == {"V0", "V1"}


@pytest.mark.sim
def test_diagnostics_end_to_end_row_and_resume(debug_checkpoint, tmp_path):
    from oawam_lite.checkpoint import read_meta
    from oawam_lite.evaluate import diagnostics
    from oawam_lite.results import DIAG_COLUMNS, attn_columns

    out = tmp_path / "diag.csv"
    diagnostics(debug_checkpoint, "libero_object", episodes=1, tasks=[0], horizon=6, out_csv=out)
    rows = pd.read_csv(out)
    cfg_roles = len([c for c in rows.columns if c.startswith("attn_r") and c.endswith("_robot")])
    assert list(rows.columns) == list(DIAG_COLUMNS + attn_columns(cfg_roles)) + ["host"] and len(rows) == 1
    r = rows.iloc[0]
    assert r["queries"] >= 1 and 0.0 <= r["target_attn"] <= 1.0
    assert r["weights_sha256"] == read_meta(debug_checkpoint)["weights_sha256"]
    again = diagnostics(debug_checkpoint, "libero_object", episodes=1, tasks=[0], horizon=6, out_csv=out)
    assert len(again) == 0 and len(pd.read_csv(out)) == 1
    # a file written before rows recorded the host keeps its header; its rows resume and append without the host
    old = tmp_path / "diag_old.csv"
    old.write_text(pd.read_csv(out).drop(columns=["host"]).to_csv(index=False))
    assert len(diagnostics(debug_checkpoint, "libero_object", episodes=1, tasks=[0], horizon=6, out_csv=old)) == 0
    diagnostics(debug_checkpoint, "libero_object", episodes=2, tasks=[0], horizon=6, out_csv=old)
    rows = pd.read_csv(old)
    assert "host" not in rows.columns and list(rows["episode"]) == [0, 1]


@pytest.mark.sim
def test_eval_plan_counts_what_is_left_and_skips_missing_checkpoints(debug_checkpoint, tmp_path, capsys):
    from oawam_lite.evalplan import cells, run_plan
    from oawam_lite.evaluate import evaluate

    full = cells("full")
    n = {(c.kind, c.variant, c.axis): c.n for c in full}
    assert n[("rollout", "V0", "none")] == n[("rollout", "holistic", "none")] == 500
    assert all(n[("rollout", v, "none")] >= 100 for v in ("V1", "V2", "V3", "no-world", "no-compose", "mean-pool"))
    assert all(c.n // len(c.levels) >= 50 for c in full if c.axis != "none")
    assert all(c.n >= 50 for c in full if c.kind == "swap") and all(c.n >= 20 for c in full if c.kind == "diag")
    res = tmp_path / "results"
    evaluate(debug_checkpoint, "libero_object", episodes=1, tasks=[0], out_csv=res / "eval_V0_libero_object.csv",
             max_steps=4)
    rows = run_plan("lite", results=res, checkpoints=debug_checkpoint.parent, preset="debug", dry_run=True)
    v0 = [r for r in rows if (r["kind"], r["variant"], r["axis"]) == ("rollout", "V0", "none")][0]
    assert (v0["n"], v0["todo"]) == (5, 4)  # task 0 / init state 0 is in the file for these weights
    assert all(r["todo"] is None for r in rows if r["variant"] != "V0")  # no checkpoint: skipped, named
    assert "V1: no shipped checkpoint" in capsys.readouterr().out
    with pytest.raises(ValueError, match="unknown evaluation plan"):
        cells("fulll")
    # a subset of the plan's cells, in the order its results are wanted
    some = run_plan("full", results=res, checkpoints=debug_checkpoint.parent, preset="debug", dry_run=True,
                    only=("V0",), axes=("robot", "swap"))
    assert sorted((r["kind"], r["axis"]) for r in some) == [("rollout", "robot"), ("swap", "none")]
    with pytest.raises(ValueError, match="unknown axes \\['cam'\\]"):
        run_plan("full", results=res, checkpoints=debug_checkpoint.parent, preset="debug", dry_run=True, axes=("cam",))


@pytest.mark.sim
def test_holistic_episode_is_the_same_without_the_segmentation(tmp_path, monkeypatch):
    """The holistic baseline reads no masks after its first frame, so its evaluation renders none; its actions
    (random weights, so any read of the slot rows would show) are the same to the bit as with every mask."""
    import dataclasses

    from safetensors.torch import save_file

    from oawam_lite import checkpoint as ckpt
    from oawam_lite import evaluate as ev
    from oawam_lite.config import get_config, variant
    from oawam_lite.model import OAWAM
    from oawam_lite.policy import load_policy
    from oawam_lite.sim.env import LiberoEnv
    from oawam_lite.vq import LiteVQ

    torch.manual_seed(1)
    cfg = variant(get_config("debug"), "holistic")
    stats = {"action_p01": [-0.5] * 6, "action_p99": [0.5] * 6, "state_p01": [-1.0] * 7, "state_p99": [1.0] * 7}
    folder = ckpt.save(tmp_path / "debug_holistic_stage2", OAWAM(cfg).state_dict(),
                       dict(preset="debug", variant="holistic", stage=2, step=0, data_stats=stats,
                            config=dataclasses.asdict(cfg)))
    save_file(LiteVQ(cfg).state_dict(), str(tmp_path / "vq_debug.safetensors"))
    policy = load_policy(folder)
    assert not policy.reads_masks
    seg_read = []  # per rendered frame: did it carry a segmentation?
    render_now = ev._render_now

    def spy(env, masks=True):
        obs = render_now(env, masks=masks)
        seg_read.append("seg" in obs)
        return obs

    monkeypatch.setattr(ev, "_render_now", spy)
    runs = []
    with LiberoEnv("libero_object", 0, get_config("debug"), wrist=False) as env:
        for reads in (False, True):
            policy.reads_masks = reads
            seg_read.clear()
            before = env.layer_stats["reads"]
            out = ev.run_episode(env, policy, "libero_object", 0, init_state=0, seed=0, max_steps=40, track_ee=True)
            runs.append((out, list(seg_read), env.layer_stats["reads"] - before))
    (quiet, seen_q, reads_q), (full, seen_f, reads_f) = runs
    assert seen_q[0] and not any(seen_q[1:]) and len(seen_q) > 4  # the first frame only (perception's reset)
    assert all(seen_f) and len(seen_f) == len(seen_q)
    # the env renders the frames the policy reads and nothing else (not the reset's own observation): one RGB
    # image per frame, and a segmentation with the first (holistic) or with every one
    assert reads_q == len(seen_q) + 1 and reads_f == 2 * len(seen_f)
    assert quiet["steps"] == full["steps"] == 40
    assert np.array_equal(quiet["ee"], full["ee"])  # every step's end-effector position, to the bit
    # a slot model reads the masks: its perception refuses a frame without them rather than read it as empty
    from oawam_lite.perception import EpisodePerception

    slots = EpisodePerception(get_config("debug"), policy.perception.vq, policy.perception.labels)
    slots.reset(full["obs0"], "libero_object", 0)
    with pytest.raises(ValueError, match="lacks key 'seg'"):
        slots.frames([{k: v for k, v in full["obs0"].items() if k != "seg"}])
