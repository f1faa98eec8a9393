import math

import pytest
import torch

from navintent_torch.model.dynamics import ControlSet, default_controls, step, wrap_angle
from navintent_torch.testing import assert_close


def test_default_controls_are_the_35_of_the_thesis():
    u = default_controls()
    assert u.shape == (35, 2)
    assert sorted(set(u[:, 0].tolist())) == [-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5]
    assert sorted(set(u[:, 1].tolist())) == [-1.0, -0.5, 0.0, 0.5, 1.0]
    # omega-major order
    assert u[0].tolist() == [-1.5, -1.0] and u[1].tolist() == [-1.5, -0.5]


def test_control_set_validates_bounds():
    with pytest.raises(ValueError, match="turn rates"):
        ControlSet(omegas=(2.0,))
    with pytest.raises(ValueError, match="accelerations"):
        ControlSet(accels=(1.5,))
    assert len(ControlSet(omegas=(0.0, 1.0), accels=(0.0,))) == 2


@pytest.mark.parametrize("theta", [0.0, 0.7, -2.5, math.pi - 1e-3])
def test_euler_step_closed_form(theta):
    z = torch.tensor([1.0, -2.0, theta, 1.3], dtype=torch.float64)
    u = torch.tensor([0.5, -1.0], dtype=torch.float64)
    h = 0.2
    z1 = step(z, u, h)
    assert_close(z1[0], 1.0 + h * 1.3 * math.cos(theta))
    assert_close(z1[1], -2.0 + h * 1.3 * math.sin(theta))
    assert_close(z1[2], float(wrap_angle(torch.tensor(theta + h * 0.5, dtype=torch.float64))))
    assert_close(z1[3], 1.3 - h)


def test_straight_line_for_many_steps():
    z = torch.tensor([0.0, 0.0, math.pi / 4, 1.0])
    u = torch.tensor([0.0, 0.0])
    for _ in range(10):
        z = step(z, u, 0.2)
    assert_close(z[:2], torch.tensor([2.0 / math.sqrt(2), 2.0 / math.sqrt(2)]), atol=1e-5)
    assert_close(z[3], 1.0)


def test_speed_bounds_clip_but_position_uses_old_speed():
    z = torch.tensor([[0.0, 0.0, 0.0, 0.1], [0.0, 0.0, 0.0, 2.15]])
    u = torch.tensor([[0.0, -1.0], [0.0, 1.0]])
    z1 = step(z, u, 0.2)
    assert_close(z1[:, 3], torch.tensor([0.0, 2.2]))
    assert_close(z1[:, 0], torch.tensor([0.02, 0.43]))


def test_broadcasting_over_batch_shapes():
    z = torch.randn(3, 1, 4).abs()
    u = default_controls()  # (35, 2)
    out = step(z, u, 0.2)
    assert out.shape == (3, 35, 4)
    assert_close(out[2, 7], step(z[2, 0], u[7], 0.2))


def test_heading_wraps_across_pi():
    z = torch.tensor([0.0, 0.0, math.pi - 0.05, 0.0])
    z1 = step(z, torch.tensor([1.5, 0.0]), 0.2)
    assert -math.pi <= z1[2] < math.pi
    assert_close(z1[2], -math.pi + 0.25, atol=1e-6)


@pytest.mark.parametrize(
    "bad,match",
    [
        (torch.tensor([0.0, 0.0, float("nan"), 0.0]), "NaN"),
        (torch.zeros(3), "shape"),
    ],
)
def test_bad_states_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        step(bad, torch.zeros(2))


def test_bad_step_raises():
    with pytest.raises(ValueError, match="positive"):
        step(torch.zeros(4), torch.zeros(2), h=0.0)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_check_states_finds_any_non_finite_value(bad):
    from navintent_torch.model.dynamics import _all_finite, check_states

    big = torch.full((3, 5, 4), 3e38)  # large but finite: the sum of 0 * t stays 0
    assert _all_finite(big) and _all_finite(torch.empty(0, 4))
    z = big.clone()
    z[2, 1, 3] = bad
    assert not _all_finite(z)
    with pytest.raises(ValueError, match=r"NaN or inf \(first bad index \[2, 1\]\)"):
        check_states(z)
