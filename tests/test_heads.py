"""Heads (paper §3.4, App. D): world head, flow-matching action head (2-D toy), role attention, VQ weights."""

import dataclasses

import torch

from oawam_lite.config import get_config
from oawam_lite.heads import (
    FlowActionHead,
    RoleAttention,
    WorldHead,
    interpolate,
    mean_pool,
    sinusoidal,
    sliced_wasserstein,
    toy_2d,
    vq_token_weights,
)
from oawam_lite.vocab import vocab_layout


def test_world_head_shapes_and_paper_widths():
    cfg = get_config("debug")
    h = torch.randn(2, cfg.history, cfg.n_slots, cfg.hidden)
    cnt, pose = WorldHead(cfg)(h)
    assert cnt.shape == (2, cfg.history, cfg.n_slots, cfg.cnt_dim) and pose.shape == (2, cfg.history, cfg.n_slots, 9)
    with torch.device("meta"):
        w = WorldHead(get_config("paper"))
    assert [m.out_features for m in w.content if isinstance(m, torch.nn.Linear)] == [1024, 256]
    assert [m.out_features for m in w.pose if isinstance(m, torch.nn.Linear)] == [256, 9]


def test_flow_training_pair_follows_eq5():
    cfg = get_config("debug")
    head = FlowActionHead(cfg)
    c = head.condition(torch.randn(3, cfg.hidden))
    A = torch.randn(3, cfg.chunk, 7)
    tau, eps = torch.tensor([0.0, 0.5, 1.0]), torch.randn(3, cfg.chunk, 7)
    fm = head.training_pair(c, A, tau=tau, eps=eps)
    assert torch.equal(fm["target"], A - eps)
    a_tau = interpolate(A, eps, tau)
    assert torch.allclose(a_tau[0], eps[0]) and torch.allclose(a_tau[2], A[2])
    assert torch.allclose(a_tau[1], 0.5 * (A[1] + eps[1]))
    assert torch.allclose(fm["v"], head.velocity(c, a_tau, tau))


def test_euler_integrates_a_constant_velocity_exactly():
    cfg = get_config("debug")
    head = FlowActionHead(cfg)
    with torch.no_grad():  # make v = bias only (a constant field)
        head.out[1].weight.zero_()
        head.out[1].bias.copy_(torch.arange(cfg.chunk * 7).float())
    c = head.condition(torch.randn(2, cfg.hidden))
    noise = torch.randn(2, cfg.chunk, 7)
    out = head.sample(c, steps=4, noise=noise)
    assert torch.allclose(out, noise + torch.arange(cfg.chunk * 7).float().view(cfg.chunk, 7), atol=1e-5)


def test_the_initial_noise_scale_and_the_deterministic_sampler():
    """A^0 ~ N(0, scale^2 I): scale 0 (the lite preset's flow_noise) starts at A^0 = 0 whatever the generator's
    seed; a scale s draws s times the N(0, I) draw of the same seed."""
    cfg = get_config("debug")
    torch.manual_seed(0)
    head = FlowActionHead(cfg)
    c = head.condition(torch.randn(2, cfg.hidden))
    with torch.no_grad():
        zero = head.sample(c, noise=torch.zeros(2, cfg.chunk, 7))
        draws = [head.sample(c, generator=torch.Generator().manual_seed(s), scale=0.0) for s in (1, 2)]
        half = head.sample(c, generator=torch.Generator().manual_seed(3), scale=0.5)
        eps = torch.randn(2, cfg.chunk, 7, generator=torch.Generator().manual_seed(3))
        assert torch.equal(draws[0], zero) and torch.equal(draws[1], zero)
        assert torch.allclose(half, head.sample(c, noise=0.5 * eps))
        assert not torch.allclose(half, zero)


def test_flow_head_learns_a_2d_toy_and_4_vs_8_euler_steps_agree():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small matmuls: one thread is fastest on a shared 2-core machine
    try:
        _learn_toy()
    finally:
        torch.set_num_threads(threads)


def _learn_toy():
    torch.manual_seed(0)
    cfg = dataclasses.replace(get_config("debug"), act_cond_dim=16, flow_width=128, flow_blocks=3, tau_dim=32)
    head = FlowActionHead(cfg, horizon=1, action_dim=2, in_dim=4)
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=400, pct_start=0.1)
    g = torch.Generator().manual_seed(0)
    test = toy_2d(1000, torch.Generator().manual_seed(1))

    def samples(steps):
        with torch.no_grad():
            return head.sample(head.condition(torch.zeros(1000, 4)), steps, torch.Generator().manual_seed(2))[:, 0]

    before = sliced_wasserstein(samples(4), test)
    for _ in range(400):
        fm = head.training_pair(head.condition(torch.zeros(512, 4)), toy_2d(512, g)[:, None], generator=g)
        loss = ((fm["v"] - fm["target"]) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    s4, s8 = samples(4), samples(8)
    after = sliced_wasserstein(s4, test)
    floor = sliced_wasserstein(toy_2d(1000, torch.Generator().manual_seed(3)), test)  # two data draws
    assert after < 0.35 and after < 0.6 * before, (before, after, floor)
    assert sliced_wasserstein(s4, s8) < 0.15


def test_role_attention_masks_padding_and_mean_pool():
    cfg = get_config("debug")
    ra = RoleAttention(cfg)
    h = torch.randn(2, cfg.n_slots, cfg.hidden)
    valid = torch.ones(2, cfg.n_slots, dtype=torch.bool)
    valid[0, 3:] = False
    alpha, pooled = ra(h, valid)
    assert alpha.shape == (2, cfg.n_roles, cfg.n_slots) and pooled.shape == (2, cfg.hidden)
    assert torch.allclose(alpha.sum(-1), torch.ones(2, cfg.n_roles))
    assert alpha[0, :, 3:].abs().max() == 0
    h2 = h.clone()
    h2[0, 3:] = 1e3  # padded slots' content cannot leak into the readouts
    assert torch.allclose(ra(h2, valid)[1][0], pooled[0], atol=1e-5)
    assert torch.allclose(mean_pool(h2, valid)[0], h[0, :3].mean(0), atol=1e-5)


def test_vq_token_weights_and_sinusoidal():
    cfg = get_config("debug")
    vl = vocab_layout(cfg)
    w = vq_token_weights(vl.size, vl.vq_range, cfg.vq_token_weight)
    assert torch.all(w[vl.vq_start:vl.vq_start + vl.n_codes] == cfg.vq_token_weight)
    assert w[vl.pad] == 1.0 and w[vl.text_start] == 1.0 and w[vl.act_q] == 1.0
    e = sinusoidal(torch.tensor([0.0, 1.0, 2.0]), 16)
    assert e.shape == (3, 16) and torch.allclose(e[0, :8], torch.zeros(8)) and torch.allclose(e[0, 8:], torch.ones(8))
    assert not torch.allclose(e[1], e[2])
