"""The fused successor look-up (navintent_torch.kernels) against the grid_sample path and the plain
differentiable look-up, and its fallbacks."""

import copy
import math
import shutil
import warnings

import pytest
import torch

from navintent_torch.data.synthetic import make_dataset
from navintent_torch.inference import fused_step
from navintent_torch.inference.belief import Belief
from navintent_torch.inference.filter import FilterConfig, IntentFilter, run_filter
from navintent_torch.kernels import build as fused
from navintent_torch.kernels import ops as kernel_ops
from navintent_torch.model.dynamics import ControlSet
from navintent_torch.model.policy import BoltzmannPolicy
from navintent_torch.model.ttr import successor_lookup_available
from navintent_torch.model.value import QFunction
from navintent_torch.testing import assert_close


def fused_lookup(table, x, y, th, v):
    """The fused look-up where it applies to ``table`` and the inputs, else ``None`` (what
    ``TTRTable.lookup_product`` dispatches on)."""
    if not table._kernel_serves((x, y, th, v)):
        return None
    return kernel_ops.successor_lookup(table.xy_major(), x, y, th, v, table.kernel_geometry())


pytestmark = pytest.mark.skipif(shutil.which("c++") is None, reason="no C++ compiler to build the fused kernel")


@pytest.fixture(scope="module")
def kernel():
    if not fused.fused_enabled():
        pytest.skip("the fused kernels are switched off (NAVINTENT_FUSED=0)")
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
        got = fused_lookup(table, x, y, th, v)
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


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-8), (torch.float32, 1e-4)])
def test_filter_with_and_without_the_fused_kernel(kernel, small_table, monkeypatch, dtype, atol):
    """The whole filter gives the same beliefs with the fused kernels and with tensor operations."""
    q = QFunction(copy.deepcopy(small_table).to(dtype))
    policy = BoltzmannPolicy(q)
    with torch.no_grad():
        data = make_dataset(6, 3, policy=policy, t_max=3.0, min_goal_distance=3.0)
    runs = []
    for flag in ("1", "0"):
        monkeypatch.setenv("NAVINTENT_FUSED", flag)
        runs.append(run_filter(policy, data.states, data.controls, data.state_mask, generator=4, record=False))
    assert_close(runs[0].belief.log_w.exp(), runs[1].belief.log_w.exp(), atol=atol)
    assert_close(runs[0].belief.goals, runs[1].belief.goals, atol=atol)
    assert_close(runs[0].belief.zeta, runs[1].belief.zeta, atol=atol)


def _terms_case(table, controls, gammas, betas, B, G, dtype, gen):
    """A filter, a belief with uneven weights (one particle of weight 0) and states whose goals lie
    near, far from and outside the table, for comparing the fused and tensor likelihood terms."""
    policy = BoltzmannPolicy(QFunction(table, controls=controls))
    filt = IntentFilter(policy, FilterConfig(n_goals=G, betas=betas, gammas=gammas))
    states = torch.cat(
        [
            torch.randn(B, 2, generator=gen, dtype=torch.float64) * 4,
            torch.randn(B, 1, generator=gen, dtype=torch.float64) * 3,
            torch.rand(B, 1, generator=gen, dtype=torch.float64) * 2.2,
        ],
        -1,
    ).to(dtype)
    bel = filt.init(states, generator=3)
    goals = bel.goals.clone()
    goals[0, 0] = torch.cat([states[0, :2], states[0, 2:3]])  # the goal at the person: on the target ball
    goals[1, 1, :2] = states[1, :2] + 30.0  # far outside the table
    log_w = bel.log_w + torch.randn(bel.log_w.shape, generator=gen, dtype=torch.float64).to(dtype)
    log_w[2, 0] = -math.inf
    log_w = log_w - torch.logsumexp(log_w, dim=(1, 2, 3), keepdim=True)
    bel = Belief(goals=goals, log_w=log_w, betas=bel.betas, gammas=bel.gammas, zeta=bel.zeta, redraws=bel.redraws)
    return policy, filt, states, bel


def _observed(filt, policy, B, dtype, gen, continuous):
    """``idx (B, C)`` and ``wts (B, C)`` of observed controls: grid indices, or interpolated controls."""
    if continuous:
        lo, hi = policy.controls.amin(0), policy.controls.amax(0)
        c = lo + (hi - lo) * torch.rand(B, 2, generator=gen, dtype=torch.float64).to(dtype)
        idx, wts = filt._control_weights(c, dtype)
        assert idx.shape[1] == 4
        return idx, wts
    return torch.randint(0, policy.controls.shape[0], (B, 1), generator=gen), torch.ones(B, 1, dtype=dtype)


_CONTROL_SETS = [
    None,
    ControlSet(omegas=(-1.0, 0.0, 1.5), accels=(-1.0, 0.0, 0.5, 1.0)),
    ControlSet(omegas=(-1.5, -0.5, 0.5, 1.5), accels=(-1.0, -0.5, 0.5, 1.0)),
]  # 35, 12, 16 controls


@pytest.mark.parametrize("gammas,betas", [((0.9, 0.99), (0.1, 10.0)), ((0.5, 0.995, 1.0), (0.0, 3.0, 60.0))])
@pytest.mark.parametrize("controls", _CONTROL_SETS)
@pytest.mark.parametrize("continuous", [False, True])
def test_filter_terms_equal_the_tensor_path(kernel, small_table, gammas, betas, controls, continuous):
    """The fused Bayes step against the filter's tensor path, both in float64, with padding (37
    trajectories, 7 goals, 12 controls) and without (16), gamma = 1, beta = 0, beta A far below the
    float exponent range, a zero-weight particle, goals on the target ball and off the table."""
    dtype = torch.float64
    table = copy.deepcopy(small_table).to(dtype)
    gen = torch.Generator().manual_seed(5)
    ctl = None if controls is None else controls.tensor(dtype)
    policy, filt, states, bel = _terms_case(table, ctl, gammas, betas, 37, 7, dtype, gen)
    U = policy.controls.shape[0]
    idx, wts = _observed(filt, policy, 37, dtype, gen, continuous)
    with torch.no_grad():
        got = fused_step.filter_terms(policy, states, bel.goals, bel.betas, bel.gammas, bel.log_w, idx, wts.log())
        log_w, pbar, ess = filt._terms(bel, states, bel.betas, idx, wts)
    assert got is not None, "the fused Bayes step did not apply to the TTR policy"
    assert got[0].shape == log_w.shape == (37, 7, len(betas), len(gammas))
    assert got[1].shape == pbar.shape == (37, U) and got[2].shape == ess.shape == (37,)
    assert all(t.dtype == dtype for t in got)
    # the posterior moved: some hypotheses lost more than a factor e^5 against their prior
    assert float((log_w - bel.log_w)[torch.isfinite(bel.log_w)].min()) < -5.0
    assert bool(torch.isneginf(got[0][2, 0]).all())  # the zero-weight particle stays at zero
    assert_close(got[0], log_w, atol=1e-12, rtol=1e-12)
    assert_close(got[1], pbar, atol=1e-12 * float(pbar.max()), rtol=1e-12)
    assert_close(got[2], ess, atol=0, rtol=1e-12)
    assert bool(((ess >= 1) & (ess <= 7 + 1e-9)).all())


@pytest.mark.parametrize("gammas,betas", [((0.9, 0.99), (0.1, 10.0)), ((0.5, 0.995, 1.0), (0.0, 3.0, 60.0))])
@pytest.mark.parametrize("controls", _CONTROL_SETS[:2])
@pytest.mark.parametrize("continuous", [False, True])
def test_filter_terms_float32_against_float64(kernel, small_table, gammas, betas, controls, continuous):
    """The fused step in float32 against the float64 tensor path on the same (float32) numbers: it
    computes the look-up in double and the rest in float32 with its own exp, expm1 and log, so it
    must stay within a few float32 round-offs (a cruder polynomial or a lost expm1 shows here)."""
    t32 = copy.deepcopy(small_table).float()
    t64 = copy.deepcopy(t32).double()
    gen = torch.Generator().manual_seed(8)
    ctl = None if controls is None else controls.tensor(torch.float32)
    p32, f32, s32, b32 = _terms_case(t32, ctl, gammas, betas, 37, 7, torch.float32, gen)
    p64 = BoltzmannPolicy(QFunction(t64, controls=None if ctl is None else ctl.double()))
    f64 = IntentFilter(p64, FilterConfig(n_goals=7, betas=betas, gammas=gammas))
    b64 = Belief(
        goals=b32.goals.double(),
        log_w=b32.log_w.double(),
        betas=b32.betas.double(),
        gammas=b32.gammas.double(),
        zeta=b32.zeta.double(),
        redraws=b32.redraws,
    )
    idx, wts = _observed(f32, p32, 37, torch.float32, gen, continuous)
    with torch.no_grad():
        got = fused_step.filter_terms(p32, s32, b32.goals, b32.betas, b32.gammas, b32.log_w, idx, wts.log())
        log_w, pbar, ess = f64._terms(b64, s32.double(), b64.betas, idx, wts.double())
    assert got is not None and all(t.dtype == torch.float32 for t in got)
    assert_close(got[0].double(), log_w, atol=3e-6, rtol=1e-6)
    assert_close(got[1].double(), pbar, atol=1e-6 * float(pbar.max()), rtol=1e-6)
    assert_close(got[2].double(), ess, atol=0, rtol=1e-6)


@pytest.mark.parametrize("dtype,bound", [(torch.float32, (1.5, 2.0, 3.5)), (torch.float64, (1.5, 2.0, 3.5))])
def test_simd_exp_expm1_log_in_ulps(kernel, dtype, bound):
    """The kernels' SIMD exp, expm1 and log against extended-precision references, in units in the
    last place of the dtype, over their whole domains as the kernels use them."""
    np = pytest.importorskip("numpy")
    ld = np.longdouble
    if np.finfo(ld).eps >= np.finfo(np.float64).eps:
        pytest.skip("no extended precision long double here")
    gen = torch.Generator().manual_seed(9)
    lo = -87.0 if dtype == torch.float32 else -708.0
    hi = 88.0 if dtype == torch.float32 else 709.0
    u = torch.rand(20000, generator=gen, dtype=torch.float64)
    a, b = math.log10(torch.finfo(dtype).tiny) + 1, math.log10(torch.finfo(dtype).max) - 1  # positive normals
    tiny = (torch.rand(4000, generator=gen, dtype=torch.float64) * 2 - 1) * 10.0 ** (
        -30 * torch.rand(4000, generator=gen, dtype=torch.float64)
    )
    xs = {
        0: torch.cat([lo + (hi - lo) * u, tiny, torch.tensor([0.0, lo, hi - 1e-3])]),
        1: torch.cat([lo + (hi - lo) * u, tiny, torch.tensor([0.0])]),
        2: torch.cat([10.0 ** (a + (b - a) * u), 1.0 + tiny.abs(), torch.tensor([1.0, 2.0, 0.5])]),
    }
    refs = {0: np.exp, 1: np.expm1, 2: np.log}
    for which, x in xs.items():
        x = x.to(dtype)
        got = kernel.simd_math(x.contiguous(), which).numpy().astype(ld)
        ref = refs[which](x.numpy().astype(ld))
        ulp = np.abs(got - ref) / np.spacing(np.abs(ref).astype(x.numpy().dtype)).astype(ld)
        assert float(ulp.max()) <= bound[which], (which, float(ulp.max()))
    # below the range: exp -> 0, expm1 -> -1 (the kernels' documented clamping)
    low = torch.tensor([lo - 1.0, -1e30, -math.inf], dtype=dtype)
    assert kernel.simd_math(low, 0).tolist() == [0.0, 0.0, 0.0]
    assert kernel.simd_math(low, 1).tolist() == [-1.0, -1.0, -1.0]


def test_filter_terms_checks_and_fallbacks(kernel, small_table, small_policy, monkeypatch):
    from navintent_torch.learn.residual import ResidualPolicy

    gen = torch.Generator().manual_seed(6)
    policy, filt, states, bel = _terms_case(small_table, None, (0.9, 0.99), (0.1, 10.0), 4, 3, torch.float32, gen)
    idx, lwc = torch.zeros(4, 1, dtype=torch.int64), torch.zeros(4, 1)
    args = (states, bel.goals, bel.betas, bel.gammas, bel.log_w, idx, lwc)
    assert fused_step.filter_terms(policy, *args) is not None
    bad = bel.goals.clone()
    bad[3, 2, 0] = math.nan
    with pytest.raises(ValueError, match="goals contains NaN"):
        fused_step.filter_terms(policy, states, bad, *args[2:])
    with pytest.raises(ValueError, match="gamma"):
        fused_step.filter_terms(policy, states, bel.goals, bel.betas, torch.tensor([0.9, 1.5]), *args[4:])
    with pytest.raises(ValueError, match="beta"):
        fused_step.filter_terms(policy, states, bel.goals, torch.tensor([-1.0, 1.0]), *args[3:])
    # a policy on another value, another dtype than the table's, or the switch: the tensor path
    assert fused_step.filter_terms(ResidualPolicy(policy.q), *args) is None
    assert fused_step.filter_terms(policy, *(a.double() if a.is_floating_point() else a for a in args)) is None
    monkeypatch.setenv("NAVINTENT_FUSED", "0")
    assert fused_step.filter_terms(policy, *args) is None


def test_the_filter_takes_the_fused_step_where_it_applies(kernel, small_policy, monkeypatch):
    from navintent_torch.learn.residual import ResidualPolicy

    gen = torch.Generator().manual_seed(7)
    states = torch.cat([torch.randn(5, 3, generator=gen), torch.rand(5, 1, generator=gen)], -1)
    controls = torch.zeros(5, 2)
    calls = []
    real = IntentFilter._terms
    monkeypatch.setattr(IntentFilter, "_terms", lambda self, *a: calls.append(1) or real(self, *a))
    filt = IntentFilter(small_policy, FilterConfig(n_goals=4))
    assert fused_step.filter_terms_available(small_policy) and successor_lookup_available(small_policy.q.table)
    filt.update(filt.init(states, generator=1), states, controls, generator=2)
    assert calls == []  # the fused step ran
    other = ResidualPolicy(small_policy.q)
    assert not fused_step.filter_terms_available(other)
    filt = IntentFilter(other, FilterConfig(n_goals=4))
    filt.update(filt.init(states, generator=1), states, controls, generator=2)
    assert calls == [1]  # the tensor path, on the residual's advantages
    monkeypatch.setenv("NAVINTENT_FUSED", "0")
    assert not fused_step.filter_terms_available(small_policy)
    assert not successor_lookup_available(small_policy.q.table)


def test_build_falls_back_to_the_default_target_and_without_openmp(monkeypatch, tmp_path):
    """A compiler that refuses -march=native, then -fopenmp, gets the next build; a failure reports
    the compiler's error lines, not ninja's last line."""
    from torch.utils import cpp_extension

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))  # keep torch's real cache clean
    seen = []

    def fake_load_inline(name, cpp_sources, functions, extra_cflags, extra_ldflags, verbose):
        seen.append((name, tuple(extra_cflags), tuple(extra_ldflags)))
        for bad in ("-march=native", "-fopenmp"):
            if bad in extra_cflags:
                raise RuntimeError(
                    f"Error building extension '{name}':\n[1/2] c++ -c main.cpp\nFAILED: main.o\n"
                    f"c++: error: unrecognized command-line option '{bad}'\n"
                    "ninja: build stopped: subcommand failed."
                )
        return "module"

    monkeypatch.setattr(cpp_extension, "load_inline", fake_load_inline)
    assert fused._build("int f() { return 1; }", False) == "module"
    assert [("-march=native" in f, "-fopenmp" in f) for _, f, _ in seen] == [
        (True, True),
        (False, True),
        (False, False),
    ]
    assert seen[2][2] == ()  # no OpenMP at the link either
    assert len({n for n, _, _ in seen}) == 3  # three names: the builds never share torch's cache entry
    monkeypatch.setattr(
        cpp_extension,
        "load_inline",
        lambda **kw: fake_load_inline(kw["name"], None, None, kw["extra_cflags"] + ["-fopenmp"], [], False),
    )
    with pytest.raises(RuntimeError, match="unrecognized command-line option '-march=native'") as err:
        fused._build("int f() { return 1; }", False)
    assert "ninja" not in str(err.value) and str(err.value).count("unrecognized") == 3


def test_table_subclasses_with_their_own_lookup_get_the_tensor_paths(kernel, small_table):
    from navintent_torch.model.ttr import TTRTable

    class Doubled(TTRTable):
        def lookup(self, *args, **kwargs):
            return 2.0 * super().lookup(*args, **kwargs)

    table = copy.deepcopy(small_table)
    table.__class__ = Doubled
    policy = BoltzmannPolicy(QFunction(table))
    assert fused_step._fused_table(policy) is None and not fused_step.filter_terms_available(policy)
    assert not successor_lookup_available(table)
    x = torch.zeros(3)
    th, v = torch.zeros(3, 7), torch.ones(3, 5)
    with torch.no_grad():
        assert fused_lookup(table, x + 3.0, x, th, v) is None
        plain = TTRTable.lookup(table, (x + 3.0)[:, None, None], x[:, None, None], th[:, :, None], v[:, None, :])
        assert_close(table.lookup_product(x + 3.0, x, th, v), 2.0 * plain, atol=1e-6)


def test_fallbacks(small_table, monkeypatch):
    table = small_table
    x = torch.zeros(3)
    th = torch.zeros(3, 7)
    v = torch.ones(3, 5)
    monkeypatch.setenv("NAVINTENT_FUSED", "0")
    assert not fused.fused_enabled() and fused_lookup(table, x, x, th, v) is None
    monkeypatch.delenv("NAVINTENT_FUSED")
    # autograd requests take the differentiable path
    xg = x.clone().requires_grad_(True)
    assert fused_lookup(table, xg, x, th, v) is None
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
        assert fused_lookup(table, x, x, th, v) is None  # no second warning
    with torch.no_grad():
        expect = table.lookup(x[:, None, None], x[:, None, None], th[:, :, None], v[:, None, :])
        assert_close(table.lookup_product(x, x, th, v), expect, atol=0)
    assert math.isfinite(float(expect.sum()))
