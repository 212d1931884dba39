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


def test_loss_target_and_head_shapes():
    x1 = torch.randn(4, 6, 8)
    x0, tau, x_tau = noisy_latents(x1, torch.Generator().manual_seed(0))
    assert torch.all((tau > 0) & (tau < 1))
    torch.testing.assert_close(x_tau, (1 - tau)[:, None, None] * x0 + tau[:, None, None] * x1)
    assert float(flow_loss(x1 - x0, x0, x1)) == 0.0
    head = FlowHead(FlowHeadConfig(token_dim=8, cond_dim=16, hidden=32, depth=1, heads=4))
    assert head(x_tau, tau, torch.randn(4, 6, 16)).shape == (4, 6, 8)
    with pytest.raises(ValueError, match="divisible by heads"):
        FlowHeadConfig(token_dim=8, cond_dim=16, hidden=30, heads=4)
    with pytest.raises(ValueError, match="'euler' or 'heun'"):
        ode_sample(lambda x, t: x, x0, method="rk4")
