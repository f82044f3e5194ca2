"""Tests of the closed-loop policy wrapper on synthetic observations (no simulator): history, replanning,
the t=0 address cache, un-normalization, determinism, and which frames the env must render."""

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
