"""Flow-matching pieces: samplers on fields with known solutions, time shift, loss target."""

import pytest
import torch

from ivlr_gym.model.flow import FlowHead, FlowHeadConfig, flow_loss, noisy_latents, ode_sample, shift_time


def test_euler_is_exact_for_the_straight_flow_target():
    x0 = torch.randn(2, 5, 3)
    x1 = torch.randn(2, 5, 3)
    out = ode_sample(lambda x, t: x1 - x0, x0, steps=3, method="euler")  # the ideal rectified flow
    torch.testing.assert_close(out, x1)


def test_heun_beats_euler_on_a_curved_field():
    x0 = torch.ones(1, 1, 1)
    exact = torch.exp(torch.tensor(1.0))  # dx/dt = x from 1 → e
    euler = ode_sample(lambda x, t: x, x0, steps=8, method="euler")
    heun = ode_sample(lambda x, t: x, x0, steps=8, method="heun")
    assert abs(float(heun) - float(exact)) < 0.1 * abs(float(euler) - float(exact))


def test_time_shift_keeps_ends_and_moves_mass_to_noise():
    t = torch.linspace(0, 1, 11)
    shifted = shift_time(t, 3.0)
    assert shifted[0] == 0 and shifted[-1] == 1 and torch.all(shifted[1:-1] < t[1:-1])  # τ=0 is noise
    assert torch.equal(shift_time(t, None), t)


def test_training_on_the_loss_target_then_sampling_reaches_the_data():
    """noisy_latents, flow_loss and ode_sample must agree on the time direction (τ = 0 noise,
    1 data) and the target: a small velocity net trained with the first two and sampled with the
    third lands on a two-mode data distribution (a reversed or mis-scaled target would not)."""
    torch.manual_seed(0)
    modes = torch.tensor([[-2.0, 0.0], [2.0, 0.0]])
    net = torch.nn.Sequential(
        torch.nn.Linear(3, 64), torch.nn.SiLU(), torch.nn.Linear(64, 64), torch.nn.SiLU(), torch.nn.Linear(64, 2)
    )
    velocity = lambda x, t: net(torch.cat([x, t.reshape(-1, 1, 1).expand(x.shape[0], x.shape[1], 1)], -1))  # noqa: E731
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(600):
        x1 = (modes[torch.randint(0, 2, (256,), generator=gen)] + 0.05 * torch.randn(256, 2, generator=gen))[:, None]
        x0, tau, x_tau = noisy_latents(x1, gen)
        loss = flow_loss(velocity(x_tau, tau), x0, x1)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        out = ode_sample(
            lambda x, t: velocity(x, t.expand(x.shape[0])), torch.randn(512, 1, 2, generator=gen), steps=20
        )[:, 0]
    nearest = torch.cdist(out, modes).min(dim=1)
    # here: median 0.11, 90th percentile 0.25; with noisy_latents' time reversed 0.27 and 0.45
    assert float(nearest.values.median()) < 0.18 and float(nearest.values.quantile(0.9)) < 0.35, (
        nearest.values.quantile(torch.tensor([0.5, 0.9]))
    )
    share = float((nearest.indices == 0).float().mean())
    assert 0.3 < share < 0.7, share  # both modes, not one


def test_loss_and_head_shapes():
    x1 = torch.randn(4, 6, 8)
    x0, tau, x_tau = noisy_latents(x1, torch.Generator().manual_seed(0))
    assert torch.all((tau > 0) & (tau < 1))
    assert float(flow_loss(x1 - x0, x0, x1)) == 0.0
    head = FlowHead(FlowHeadConfig(token_dim=8, cond_dim=16, hidden=32, depth=1, heads=4))
    assert head(x_tau, tau, torch.randn(4, 6, 16)).shape == (4, 6, 8)
    with pytest.raises(ValueError, match="divisible by heads"):
        FlowHeadConfig(token_dim=8, cond_dim=16, hidden=30, heads=4)
    with pytest.raises(ValueError, match="'euler' or 'heun'"):
        ode_sample(lambda x, t: x, x0, method="rk4")
