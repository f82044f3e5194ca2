"""Tests of the closed-loop policy wrapper on synthetic observations (no simulator): history, replanning,
the t=0 address cache, un-normalization, determinism, and which frames the env must render."""

import dataclasses

import numpy as np
import pytest
import torch

from oawam_lite.config import get_config
from oawam_lite.policy import n_queries


def test_policy_history_replan_addresses_and_determinism():
    """The policy on synthetic observations: T-frame history, a query every `replan` steps, actions in range."""
    from oawam_lite.config import get_config
    from oawam_lite.dataset import fake_episode, fit_stats
    from oawam_lite.model import OAWAM
    from oawam_lite.perception import EpisodePerception
    from oawam_lite.policy import OAWAMPolicy
    from oawam_lite.vq import LiteVQ

    torch.manual_seed(0)
    cfg = get_config("debug", label_encoder="learned")
    ep = fake_episode(cfg, n_frames=12)
    stats = fit_stats([ep["actions"]], [np.stack([o["state"] for o in ep["obs"]])])
    per = EpisodePerception(cfg, LiteVQ(cfg).eval())
    reset = per.reset
    per.reset = lambda obs, suite, task_id: reset(obs, bddl=ep["bddl"])  # the fake scene has no BDDL file
    pol = OAWAMPolicy(OAWAM(cfg), cfg, stats, per, replan=4)
    pol.reset(ep["obs"][0], "libero_object", 0, seed=3)
    acts = np.stack([pol.select_action(o) for o in ep["obs"][:10]])
    assert acts.shape == (10, 7) and len(pol.records) == 3  # queries at steps 0, 4, 8
    assert set(np.unique(acts[:, 6])) <= {-1.0, 1.0}
    lo, hi = np.array(stats["action_p01"]), np.array(stats["action_p99"])
    assert ((acts[:, :6] >= lo - 1e-9) & (acts[:, :6] <= hi + 1e-9)).all()
    h = pol.history()
    assert len(h["frames"]) == cfg.history and h["frame_index"] == [6, 7, 8, 9]
    assert pol.records[0]["batch"]["slot_addr"].shape == (1, cfg.n_slots, cfg.addr_dim)
    # the addresses are the t=0 ones for the whole episode, and a swap exchanges two rows of them
    a0 = pol.addr.clone()
    pol.swap_addresses(1, 2)
    assert torch.equal(pol.addr[0, 1], a0[0, 2]) and torch.equal(pol.addr[0, 2], a0[0, 1])
    # same seed -> same actions
    pol.reset(ep["obs"][0], "libero_object", 0, seed=3)
    again = np.stack([pol.select_action(o) for o in ep["obs"][:10]])
    np.testing.assert_array_equal(acts, again)
    with pytest.raises(ValueError, match="replan"):
        OAWAMPolicy(pol.model, cfg, stats, per, replan=cfg.chunk + 1)
    # the initial noise of the action head: its seed moves the chunk; at scale 0 (A^0 = 0) nothing does
    chunks = {}
    for scale in (1.0, 0.0):
        pol.noise_scale = scale
        for seed in (3, 4):
            pol.reset(ep["obs"][0], "libero_object", 0, seed=seed)
            chunks[scale, seed] = pol.query()
    assert not np.allclose(chunks[1.0, 3], chunks[1.0, 4])
    np.testing.assert_array_equal(chunks[0.0, 3], chunks[0.0, 4])
    assert not np.allclose(chunks[0.0, 3], chunks[1.0, 3])
    # the config's flow_noise is the policy's default (the lite preset's 0: deterministic)
    assert OAWAMPolicy(pol.model, dataclasses.replace(cfg, flow_noise=0.0), stats, per).noise_scale == 0.0
    assert OAWAMPolicy(pol.model, cfg, stats, per).noise_scale == cfg.flow_noise == 1.0



def test_needs_frame_marks_exactly_the_query_histories():
    from types import SimpleNamespace

    from oawam_lite.policy import OAWAMPolicy

    cfg = get_config("debug")
    pol = OAWAMPolicy(SimpleNamespace(eval=lambda: None), cfg, None, None)  # no model needed for this
    need = [k for k in range(40) if pol.needs_frame(k)]
    T, R = cfg.history, cfg.chunk
    want = sorted({k for q in range(0, 40 + R, R) for k in range(q - T + 1, q + 1) if 0 <= k < 40})
    assert need == want and need[:5] == [0, R - T + 1, R - T + 2, R - T + 3, R]


def test_n_queries():
    assert n_queries(280, 16) == 18 and n_queries(16, 16) == 1 and n_queries(17, 16) == 2


def test_online_path_replays_a_demo_into_its_training_samples():
    """No train/serve skew: a recorded episode's observations replayed through the policy's online path
    (`OAWAMPolicy` -> `online_batch`, the demo's own actions executed) give, at every pivot, the model inputs
    of that pivot's training sample (`perceive_episode` -> `make_sample` -> `collate`)."""
    from oawam_lite.dataset import collate, fake_episode, fit_stats, make_sample, normalize_action, perceive_episode
    from oawam_lite.language import TextTokenizer
    from oawam_lite.model import OAWAM
    from oawam_lite.perception import EpisodePerception
    from oawam_lite.policy import OAWAMPolicy
    from oawam_lite.vq import LiteVQ

    torch.manual_seed(0)
    cfg = get_config("debug", label_encoder="learned")
    ep = fake_episode(cfg, n_frames=14, seed=2)
    states = np.stack([o["state"] for o in ep["obs"]])
    stats = fit_stats([ep["actions"]], [states])
    per = EpisodePerception(cfg, LiteVQ(cfg).eval())
    cached = perceive_episode(per, ep["obs"], bddl=ep["bddl"], instruction=ep["instruction"])
    cached["actions"] = ep["actions"]
    text_ids = TextTokenizer(cfg).encode(ep["instruction"])

    reset = per.reset
    per.reset = lambda obs, suite, task_id: reset(obs, bddl=ep["bddl"])
    pol = OAWAMPolicy(OAWAM(cfg), cfg, stats, per, replan=1)  # a query, hence a pivot, at every step
    pol.reset(ep["obs"][0], "libero_object", 0)
    demo_norm = normalize_action(ep["actions"], stats)
    for t, obs in enumerate(ep["obs"]):
        pol.select_action(obs)
        pol.act_window[-1] = demo_norm[t]  # the demo's action is the one executed after frame t
    assert [r["t"] for r in pol.records] == list(range(len(ep["obs"])))
    keys = ("input_ids", "token_type", "position_ids", "attn_mask", "slot_raw", "slot_addr_in", "slot_valid",
            "slot_role", "slot_pose", "frame_index", "role_target", "distractor_mask")
    for rec in pol.records:
        t = rec["t"]
        want = collate([make_sample(cfg, cached, t, stats, text_ids)], cfg)
        for k in keys:
            got, exp = rec["batch"][k], want[k]
            assert got.shape == exp.shape, f"pivot {t}, '{k}': online {tuple(got.shape)} vs sample {tuple(exp.shape)}"
            if got.dtype.is_floating_point:
                err = float((got - exp).abs().max())
                assert err <= 1e-5, f"pivot {t}, '{k}': online and training inputs differ by {err:.3g}"
            else:
                assert torch.equal(got, exp), f"pivot {t}, '{k}': online and training inputs differ"
