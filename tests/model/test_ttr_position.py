"""The pass-through TTR target (the disc |(x, y)| <= r at any heading and speed) and the preferred speed.

Against grid-free closed forms (the straight run, which is also a lower bound for every heading),
the disc's rotation invariance, exact zeros on the target, and the fused look-up against grid_sample.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from navintent_torch.kernels import ops as kernel_ops
from navintent_torch.model.ttr import SMALL_SETTINGS, load_or_build
from navintent_torch.model.ttr_reference import position_lower_bound, position_ray_ttr, position_reference_errors
from navintent_torch.model.ttr_solver import TTRConfig
from navintent_torch.testing import assert_close


@pytest.fixture(scope="module", params=[2.2, 1.4], ids=["vmax2.2", "vmax1.4"])
def position_table(request):
    return load_or_build(replace(SMALL_SETTINGS, target="position", v_max=request.param), progress=False)


def test_closed_form_values():
    # inside the disc 0; short runs accelerate; long runs reach v_max and keep it
    assert float(position_ray_ttr(0.1, 1.0)) == 0.0
    assert float(position_ray_ttr(1.2, 0.0)) == pytest.approx(math.sqrt(2.0))  # D = 1: t = sqrt(2 D / a)
    t = float(position_ray_ttr(10.2, 0.0, v_max=2.0, a_max=1.0))  # 2 s to 2 m/s over 2 m, then 8 m at 2 m/s
    assert t == pytest.approx(2.0 + 4.0)


def test_table_against_closed_forms(position_table):
    e = position_reference_errors(position_table)
    # the small test table: 25 x 25 positions, 16 headings, 8 speeds
    assert e["mae"] < 0.15 and e["max_abs"] < 0.3, e
    assert e["mean_signed"] > -0.05, e  # times of feasible control sequences: no systematic undershoot
    assert e["lower_bound_violation"] < 0.05, e
    assert e["mirror_symmetry_max"] < 1e-3, e
    assert e["rotation_invariance_max"] < 0.3, e


def test_bounds_detect_a_scaled_table(position_table):
    """The checks can fail: a table 15 % too fast violates the lower bound, 15 % too slow misses the rays."""
    import copy

    fast = copy.deepcopy(position_table)
    fast.values.mul_(0.85)
    assert position_reference_errors(fast)["lower_bound_violation"] > 0.05
    slow = copy.deepcopy(position_table)
    slow.values.mul_(1.15)
    assert position_reference_errors(slow)["mae"] > position_reference_errors(position_table)["mae"] + 0.05


def test_zero_on_the_disc_at_any_heading_and_speed(position_table):
    g = torch.Generator().manual_seed(0)
    n = 50
    r = position_table.settings.target_radius * 0.9 * torch.rand(n, generator=g)
    a = torch.rand(n, generator=g) * 2 * math.pi
    st = torch.stack(
        [r * torch.cos(a), r * torch.sin(a), torch.rand(n, generator=g) * 6 - 3, torch.rand(n, generator=g) * 2], -1
    )
    assert torch.equal(position_table(st), torch.zeros(n))
    # the pose table is not zero there (it needs the heading and the speed too)
    pose = load_or_build(SMALL_SETTINGS, progress=False)
    assert float(pose(st).max()) > 0.1


def test_slower_walker_takes_longer(position_table):
    st = torch.tensor([[-5.0, 0.0, 0.0, 0.5], [-3.0, 2.0, 1.0, 1.0]])
    if position_table.settings.v_max < 2.0:
        fast = load_or_build(replace(SMALL_SETTINGS, target="position"), progress=False)
        assert bool((position_table(st) > fast(st) + 0.2).all())
    lb = position_lower_bound(st, position_table.settings.target_radius, position_table.settings.v_max)
    assert bool((position_table(st).double() >= lb - 0.05).all())


def test_fused_lookup_matches_grid_sample(position_table):
    if not position_table.kernel_available():
        pytest.skip("the fused kernels are not available here")
    g = torch.Generator().manual_seed(2)
    P = 400
    x = torch.randn(P, generator=g) * 3
    y = torch.randn(P, generator=g) * 3
    x[:40] *= 0.02  # some on the disc
    y[:40] *= 0.02
    th = torch.rand(P, 7, generator=g) * 8 - 4
    v = torch.rand(P, 5, generator=g) * 2.4 - 0.1
    fused = kernel_ops.successor_lookup(position_table.xy_major(), x, y, th, v, position_table.kernel_geometry())
    ref = position_table.lookup(x[:, None, None], y[:, None, None], th[:, :, None], v[:, None, :])
    assert_close(fused, ref, atol=2e-5)
    assert bool((fused[:40] == 0).all())


def test_settings_keys():
    assert TTRConfig(target="position").key() != TTRConfig().key()
    assert "target" not in TTRConfig().to_dict()  # the thesis's tables keep their keys
    assert TTRConfig.from_dict(TTRConfig(target="position").to_dict()).target == "position"
    with pytest.raises(ValueError, match="target"):
        TTRConfig(target="ring")
