"""The fused successor look-up (navintent_torch.fused) against the grid_sample path and the plain
differentiable look-up, and its fallbacks."""

import copy
import math
import shutil
import warnings

import pytest
import torch

from navintent_torch import fused
from navintent_torch.filter import run_filter
from navintent_torch.policy import BoltzmannPolicy
from navintent_torch.synth import make_dataset
from navintent_torch.testing import assert_close
from navintent_torch.value import QFunction

pytestmark = pytest.mark.skipif(shutil.which("c++") is None, reason="no C++ compiler to build the fused kernel")


@pytest.fixture(scope="module")
def kernel():
    k = fused.load_kernel()
    assert k is not None, "the fused kernel did not build although a compiler is present"
    return k


def _successor_states(n, gen, dtype):
    """Positions inside, outside and on the target ball, headings of any winding, speeds out of range."""
    x = torch.rand(n, generator=gen, dtype=torch.float64) * 22 - 11
    y = torch.rand(n, generator=gen, dtype=torch.float64) * 22 - 11
    th = torch.randn(n, 7, generator=gen, dtype=torch.float64) * 5
    v = torch.rand(n, 5, generator=gen, dtype=torch.float64) * 2.8 - 0.3
    k = n // 5  # near and on the target ball
    x[:k] *= 0.01
    y[:k] *= 0.01
    th[:k] *= 0.02
    v[:k] = v[:k].abs() * 0.05
    return x.to(dtype), y.to(dtype), th.to(dtype), v.to(dtype)


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-10), (torch.float32, 1e-4)])
def test_fused_equals_grid_sample_and_plain_lookup(kernel, small_table, dtype, atol):
    table = copy.deepcopy(small_table).to(dtype)
    gen = torch.Generator().manual_seed(1)
    x, y, th, v = _successor_states(2000, gen, dtype)
    with torch.no_grad():
        got = fused.successor_lookup(table, x, y, th, v)
        via_grid = table.lookup(x[:, None, None], y[:, None, None], th[:, :, None], v[:, None, :])
    assert got is not None and got.shape == (2000, 7, 5) and got.dtype == dtype
    full = torch.stack(torch.broadcast_tensors(x[:, None, None], y[:, None, None], th[:, :, None], v[:, None, :]), -1)
    plain = table(full.requires_grad_(True)).detach()  # the original formulation (autograd path)
    assert 0 < int((plain == 0).sum()) and torch.equal(got == 0, plain == 0)
    assert_close(got, plain, atol=atol)
    assert_close(got, via_grid, atol=atol)


def test_fused_broadcasts_and_follows_value_changes(kernel, small_table):
    table = copy.deepcopy(small_table).double()
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(4, 6, generator=gen, dtype=torch.float64) * 3
    y = torch.randn(4, 6, generator=gen, dtype=torch.float64) * 3
    th = torch.randn(4, 6, 7, generator=gen, dtype=torch.float64)
    v = torch.rand(4, 1, 5, generator=gen, dtype=torch.float64) * 2  # shared by the goals, as in ttr_next
    with torch.no_grad():
        a = table.lookup_product(x, y, th, v)
        assert a.shape == (4, 6, 7, 5)
        ref = table.lookup(x[..., None, None], y[..., None, None], th[..., None], v[..., None, :])
        assert_close(a, ref, atol=1e-10)
        table.values.mul_(2.0)  # the cached x-y-major copy must follow
        assert_close(table.lookup_product(x, y, th, v), 2.0 * ref, atol=1e-9)


def test_filter_with_and_without_the_fused_kernel(kernel, small_table, monkeypatch):
    """The whole filter gives the same beliefs on either look-up path (float64)."""
    q = QFunction(copy.deepcopy(small_table).double())
    policy = BoltzmannPolicy(q)
    with torch.no_grad():
        data = make_dataset(6, 3, policy=policy, t_max=3.0, min_goal_distance=3.0)
    runs = []
    for flag in ("1", "0"):
        monkeypatch.setenv("NAVINTENT_FUSED", flag)
        runs.append(run_filter(policy, data.states, data.controls, data.state_mask, generator=4, record=False))
    assert_close(runs[0].belief.log_w.exp(), runs[1].belief.log_w.exp(), atol=1e-8)
    assert_close(runs[0].belief.goals, runs[1].belief.goals, atol=1e-8)


def test_fallbacks(small_table, monkeypatch):
    table = small_table
    x = torch.zeros(3)
    th = torch.zeros(3, 7)
    v = torch.ones(3, 5)
    monkeypatch.setenv("NAVINTENT_FUSED", "0")
    assert not fused.fused_enabled() and fused.successor_lookup(table, x, x, th, v) is None
    monkeypatch.delenv("NAVINTENT_FUSED")
    # autograd requests take the differentiable path
    xg = x.clone().requires_grad_(True)
    assert fused.successor_lookup(table, xg, x, th, v) is None
    out = table.lookup_product(xg, x, th, v)
    out.sum().backward()
    assert xg.grad is not None and torch.isfinite(xg.grad).all()
    # a failed build warns once and falls back
    monkeypatch.setattr(fused, "_TRIED", False)
    monkeypatch.setattr(fused, "_KERNEL", None)
    monkeypatch.setattr(fused.shutil, "which", lambda name: None)
    with pytest.warns(RuntimeWarning, match="could not be built"):
        assert fused.load_kernel() is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert fused.successor_lookup(table, x, x, th, v) is None  # no second warning
    with torch.no_grad():
        expect = table.lookup(x[:, None, None], x[:, None, None], th[:, :, None], v[:, None, :])
        assert_close(table.lookup_product(x, x, th, v), expect, atol=0)
    assert math.isfinite(float(expect.sum()))
