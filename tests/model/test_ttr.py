"""The TTR solver and table, on the small test table, against grid-free facts."""

import copy
import math

import numpy as np
import pytest
import torch

from navintent_torch.model.dynamics import default_controls
from navintent_torch.model.ttr import SMALL_SETTINGS, TTRTable, cache_path, load_or_build
from navintent_torch.model.ttr_reference import (
    load_reference,
    lower_bound,
    pure_rotation_ttr,
    ray_ttr,
    reference_errors,
)
from navintent_torch.model.ttr_solver import TTRConfig
from navintent_torch.testing import assert_close
from navintent_torch.utils.checkpoints import CheckpointError


@pytest.fixture(scope="module")
def table():
    return load_or_build(SMALL_SETTINGS, progress=False).double()


@pytest.fixture(scope="module")
def reference():
    try:
        return load_reference()
    except FileNotFoundError as exc:
        pytest.skip(str(exc))


def spacing_tol(settings):
    """Accuracy expected of a grid: a few cells' crossing time at walking speed."""
    s = settings
    cell = 2 * s.extent / (s.n_xy - 1)  # the coarsest position cell
    return 0.5 + 0.25 * cell + s.dt


def test_ray_formula_matches_reference_values(reference):
    ref = reference
    got = ray_ttr(-ref["ray_states"][:, 0], ref["ray_states"][:, 3])
    assert_close(got, ref["ray_ttr"], atol=2e-3)


def check_reference_states(table, reference):
    """The small table against the grid-free reference values. Its errors (measured: MAE 0.29 s,
    largest 0.58 s, all overshoots) are those of a coarse grid; the bounds fail the same table
    scaled by 0.9 (undershoots of up to 0.2 s) or by 1.1 (MAE 0.65 s, largest 1.1 s)."""
    pts = torch.cat([reference["states"], reference["ray_states"]])
    err = table(pts.to(table.values.dtype)).double() - torch.cat([reference["ttr"], reference["ray_ttr"]])
    tol = spacing_tol(table.settings)
    assert float(err.abs().max()) < min(tol, 0.8), err
    assert float(err.abs().mean()) < min(0.5 * tol, 0.45), err
    assert float(err.min()) > -0.03, err  # the table's values are times of feasible paths: no undershoot


def check_pure_rotation(table):
    """Turning on the spot: exact at the heading nodes (the solver turns by whole nodes), interpolated
    between (measured: 0.048 s at most); a table scaled by 0.9 or 1.1 errs by 0.2 s."""
    th = torch.linspace(-math.pi, math.pi, 101, dtype=torch.float64)
    z = torch.stack([torch.zeros_like(th), torch.zeros_like(th), th, torch.zeros_like(th)], -1)
    err = table(z) - pure_rotation_ttr(th)
    assert err.abs().max() < 0.1, float(err.abs().max())
    nodes = table.settings.theta_axis.nodes()
    zn = torch.stack([torch.zeros_like(nodes), torch.zeros_like(nodes), nodes, torch.zeros_like(nodes)], -1)
    assert (table(zn) - pure_rotation_ttr(nodes)).abs().max() < 1e-3


def check_rays(table):
    """On the ray ``x = -d`` the TTR is the 1D closed form (no reference file needed): relative errors
    (measured: overshoots of 5-9 %) within [-1 %, 13 %], which a table scaled by 0.9 (-5 to -2 %) or by
    1.1 (16-20 %) fails."""
    d = torch.tensor([2.0, 3.0, 4.0, 5.0, 6.0], dtype=torch.float64)
    for v in (0.0, 0.5, 1.0):
        z = torch.stack([-d, torch.zeros_like(d), torch.zeros_like(d), torch.full_like(d, v)], -1)
        exact = ray_ttr(d, torch.full_like(d, v))
        rel = (table(z) - exact) / exact
        assert float(rel.min()) > -0.01 and float(rel.max()) < 0.13, (v, rel)


def test_reference_states_within_grid_tolerance(table, reference):
    check_reference_states(table, reference)
    errs = reference_errors(table, reference)  # the benchmark's summary of the same numbers
    assert errs["mae"] < 0.45 and errs["max_abs"] < 0.8 and errs["lower_bound_violation"] <= 0.05, errs


def test_exact_pure_rotation(table):
    check_pure_rotation(table)


def test_rays_against_closed_form(table):
    check_rays(table)


@pytest.mark.parametrize("scale", [0.9, 1.1])
def test_the_accuracy_bounds_fail_a_table_off_by_ten_percent(table, scale):
    """Each accuracy check can fail: every one of them refuses the table scaled by 0.9 or by 1.1
    (the reference file's check where the file is found)."""
    off = copy.deepcopy(table)
    off.values.mul_(scale)
    checks = [check_pure_rotation, check_rays]
    try:
        ref = load_reference()
        checks.append(lambda t: check_reference_states(t, ref))
    except FileNotFoundError:
        pass
    for check in checks:
        with pytest.raises(AssertionError):
            check(off)


def _ray_by_search(d: float, v: float, r: float = 0.2, v_max: float = 2.2, dt: float = 4e-3) -> float:
    """The ray's TTR by direct search, independent of :func:`ray_ttr`'s closed form: full
    acceleration (coasting at ``v_max`` once reached) until a switch time, then full braking (until
    at rest); the first time the path enters the disc ``p^2 + v^2 <= r^2``, minimised over the switch
    time on a grid of ``dt`` (time-optimal 1D control needs at most one switch)."""
    t = torch.arange(0.0, 7.0, dt, dtype=torch.float64)[None, :]  # (1, T) times
    t1 = torch.arange(0.0, 5.0, dt, dtype=torch.float64)[:, None]  # (S, 1) switch times
    t_cap = max(v_max - v, 0.0)  # when the speed cap is reached

    def accelerating(tt):  # position and speed at time tt of the first phase
        ta = tt.clamp(max=t_cap)
        return -d + v * ta + 0.5 * ta**2 + v_max * (tt - ta), v + ta

    p1, v1 = accelerating(t1)
    p_acc, v_acc = accelerating(t)
    s = (t - t1).clamp(min=0.0)
    sb = torch.minimum(s, v1)  # braking stops at rest
    p = torch.where(t <= t1, p_acc, p1 + v1 * sb - 0.5 * sb**2)
    vel = torch.where(t <= t1, v_acc, v1 - sb)
    inside = p**2 + vel**2 <= r * r  # (S, T)
    first = torch.where(inside.any(1), t[0, inside.to(torch.int8).argmax(1)], torch.tensor(math.inf, dtype=t.dtype))
    return float(first.min())


def test_ray_formula_against_direct_search():
    """:func:`ray_ttr` (a minimum over arrival angles) against a search over bang-bang paths, with and
    without the speed cap; no reference file needed."""
    for d, v in ((3.0, 1.0), (3.0, 0.0), (5.0, 0.0), (7.0, 2.0), (2.0, 0.5), (9.0, 0.0)):
        got = float(ray_ttr(torch.tensor(d), torch.tensor(v)))
        want = _ray_by_search(d, v)
        assert math.isfinite(want) and abs(got - want) < 1e-2, (d, v, got, want)


def test_lower_bounds_hold_at_every_node(table):
    s = table.settings
    xs = s.x_axis.nodes()
    nodes = torch.stack(torch.meshgrid(s.theta_axis.nodes(), s.v_axis.nodes(), xs, xs, indexing="ij"), -1)
    nodes = nodes[..., [2, 3, 0, 1]]
    viol = lower_bound(nodes) - table.values
    assert viol.max() <= 0.05, float(viol.max())


def test_mirror_symmetry(table):
    s = table.settings
    vals = table.values
    j = torch.arange(s.n_theta)
    mirrored = vals.flip(3)[torch.remainder(-j, s.n_theta)]  # y -> -y, theta -> -theta
    assert (vals - mirrored).abs().max() < 1e-3
    z = torch.tensor([[-3.0, 1.3, 0.4, 0.7], [2.0, -4.0, -2.0, 1.5]], dtype=torch.float64)
    zm = z * torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64)
    assert_close(table(z), table(zm), atol=1e-3)


def test_zero_on_target_and_positive_outside(table):
    z = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.1, 0.1, 0.0, 0.1]], dtype=torch.float64)
    assert_close(table(z), torch.zeros(2, dtype=torch.float64), atol=1e-9)
    assert (table.values >= 0).all()


def test_dynamic_programming_consistency(table):
    """T(z) <= tau + T(z after tau under u) for every control, with near equality for the best u."""
    from navintent_torch.model.dynamics import step

    gen = torch.Generator().manual_seed(0)
    n = 400
    z = torch.stack(
        [
            torch.rand(n, generator=gen) * 10 - 5,
            torch.rand(n, generator=gen) * 10 - 5,
            torch.rand(n, generator=gen) * 2 * math.pi - math.pi,
            torch.rand(n, generator=gen) * 2.0,
        ],
        -1,
    ).double()
    s = table.settings
    tau, n_sub = 2 * s.dt, 40
    u = default_controls(torch.float64)  # (35, 2)
    nxt = z[:, None, :].expand(n, u.shape[0], 4)
    for _ in range(n_sub):  # fine Euler substeps: an independent approximation of the exact flow
        nxt = step(nxt, u, tau / n_sub)
    backup = tau + table(nxt)  # (n, 35)
    t0 = table(z)
    # interpolation lets the inequality slip by less than one base step of the solver
    assert (t0[:, None] - backup).max() < s.dt
    far = t0 > 1.0
    assert (backup.min(1).values - t0)[far].abs().mean() < 0.25 * s.dt


class TestLookup:
    def _rgi(self, table):
        from scipy.interpolate import RegularGridInterpolator

        s = table.settings
        vals = table.values.numpy()  # (J, L, N, N)
        J = s.n_theta
        periodic = np.concatenate([vals, vals[:1]], 0)  # theta seam: node J == node 0
        axes = (
            np.arange(J + 1, dtype=np.float64),
            np.linspace(0, 1, s.n_v),
            np.linspace(-1, 1, s.n_xy),
            np.linspace(-1, 1, s.n_xy),
        )
        return RegularGridInterpolator(axes, periodic, method="linear")

    def _grid_coords(self, table, z):
        s = table.settings
        return np.stack(
            [
                s.theta_axis.to_index(z[:, 2]).numpy(),
                s.v_axis.to_unit(z[:, 3]).numpy(),
                s.x_axis.to_unit(z[:, 0]).numpy(),
                s.x_axis.to_unit(z[:, 1]).numpy(),
            ],
            -1,
        )

    def test_agrees_with_independent_multilinear_interpolation(self, table):
        gen = torch.Generator().manual_seed(1)
        n = 2000
        z = torch.stack(
            [
                torch.rand(n, generator=gen) * 15.8 - 7.9,
                torch.rand(n, generator=gen) * 15.8 - 7.9,
                torch.rand(n, generator=gen) * 2 * math.pi - math.pi,
                torch.rand(n, generator=gen) * 2.19,
            ],
            -1,
        ).double()
        ref = self._rgi(table)(self._grid_coords(table, z))
        assert np.abs(table(z).numpy() - ref).max() < 1e-5

    def test_no_seam_at_pi(self, table):
        eps = torch.tensor([1e-7, 1e-4, 1e-3], dtype=torch.float64)
        base = torch.tensor([-2.0, 1.0, 0.0, 0.8], dtype=torch.float64)
        plus = base.repeat(3, 1)
        minus = base.repeat(3, 1)
        plus[:, 2] = math.pi - eps
        minus[:, 2] = -math.pi + eps
        assert (table(plus) - table(minus)).abs().max() < 1e-2
        ref = self._rgi(table)(self._grid_coords(table, plus))
        assert np.abs(table(plus).numpy() - ref).max() < 1e-5
        # headings outside [-pi, pi) are the same pose
        shifted = plus.clone()
        shifted[:, 2] += 2 * math.pi
        assert_close(table(shifted), table(plus), atol=1e-9)

    def test_any_batch_shape_and_dtype(self, table):
        z = torch.zeros(2, 3, 5, 4, dtype=torch.float64)
        z[..., 0] = -2.0
        assert table(z).shape == (2, 3, 5)
        t32 = copy.deepcopy(table).float()  # Module.float() works in place
        assert t32(z.float()).dtype == torch.float32
        assert_close(t32(z.float()).double(), table(z), atol=1e-4)

    def test_outside_the_grid_is_conservative_and_finite(self, table):
        s = table.settings
        d = torch.tensor([7.9, 8.0, 9.0, 12.0, 30.0], dtype=torch.float64)
        z = torch.stack([-d, torch.zeros_like(d), torch.zeros_like(d), torch.zeros_like(d)], -1)
        t = table(z)
        assert torch.isfinite(t).all()
        assert (t[1:] - t[:-1] > 0).all(), "a farther goal must never look as near"
        assert_close(t[3] - t[1], (12.0 - 8.0) / s.v_max, atol=1e-9)
        assert (t >= lower_bound(z) - 0.05).all()
        fast = torch.tensor([[-3.0, 0.0, 0.0, 2.2], [-3.0, 0.0, 0.0, 3.0]], dtype=torch.float64)
        tf = table(fast)
        assert_close(tf[1] - tf[0], 0.8 / s.a_max, atol=1e-9)

    def test_differentiable_in_the_states(self, table):
        z = torch.tensor([[-3.0, 0.7, 0.3, 0.9], [2.0, -1.5, 2.0, 1.2]], dtype=torch.float64, requires_grad=True)
        t = table(z).sum()
        (g,) = torch.autograd.grad(t, z)
        assert torch.isfinite(g).all() and g.abs().sum() > 0
        # finite differences inside a cell
        e = 1e-6
        for k in range(4):
            dz = torch.zeros_like(z)
            dz[:, k] = e
            fd = (table(z + dz) - table(z - dz)) / (2 * e)
            assert_close(g[:, k], fd.detach(), atol=1e-4, rtol=1e-3)

    @pytest.mark.parametrize(
        "bad,match",
        [
            (torch.zeros(3, 3), "shape"),
            (torch.tensor([[0.0, float("nan"), 0.0, 0.0]]), "NaN"),
            (torch.zeros(2, 4, dtype=torch.long), "floating"),
        ],
    )
    def test_bad_input(self, table, bad, match):
        with pytest.raises(ValueError, match=match):
            table(bad)


class TestCheckpoint:
    def test_round_trip_and_state_dict(self, tmp_path):
        t = load_or_build(SMALL_SETTINGS, progress=False)
        p = tmp_path / "t.pt"
        t.save(p)
        back = TTRTable.load(p, SMALL_SETTINGS)
        assert torch.equal(back.values, t.values)
        sd = t.state_dict()
        assert set(sd) == {"values"}

    def test_mismatched_settings_are_refused(self, tmp_path):
        t = load_or_build(SMALL_SETTINGS, progress=False)
        p = tmp_path / "t.pt"
        t.save(p)
        other = TTRConfig(**{**SMALL_SETTINGS.to_dict(), "durations": (1, 2), "accels": tuple(SMALL_SETTINGS.accels)})
        with pytest.raises(CheckpointError, match="other settings"):
            TTRTable.load(p, other)

    def test_corrupt_file_is_refused(self, tmp_path):
        p = tmp_path / "bad.pt"
        p.write_bytes(b"not a table")
        with pytest.raises(CheckpointError, match="cannot read"):
            TTRTable.load(p)

    def test_tampered_values_are_refused(self, tmp_path):
        t = load_or_build(SMALL_SETTINGS, progress=False)
        p = tmp_path / "t.pt"
        t.save(p)
        payload = torch.load(p, weights_only=True)
        payload["values"][0, 0, 0, 0] += 1.0
        torch.save(payload, p)
        with pytest.raises(CheckpointError, match="checksum"):
            TTRTable.load(p)

    def test_version_mismatch_is_refused(self, tmp_path):
        t = load_or_build(SMALL_SETTINGS, progress=False)
        p = tmp_path / "t.pt"
        t.save(p)
        payload = torch.load(p, weights_only=True)
        payload["version"] = 999
        torch.save(payload, p)
        with pytest.raises(CheckpointError, match="version"):
            TTRTable.load(p)

    def test_single_bit_flips_never_load_altered(self, tmp_path):
        """The checksum covers the whole file: a table with one bit flipped anywhere is refused or
        loads exactly the original settings, metadata and values."""
        s = TTRConfig(n_xy=9, n_theta=8, n_v=4, theta_steps=1, durations=(1, 2), max_sweeps=30, tol=1e-2)
        t = TTRTable.build(s, progress=False)
        p = tmp_path / "t.pt"
        t.save(p)
        raw = bytearray(p.read_bytes())
        gen = torch.Generator().manual_seed(1)
        refused = 0
        for bit in torch.randint(0, len(raw) * 8, (150,), generator=gen).tolist():
            flipped = bytearray(raw)
            flipped[bit // 8] ^= 1 << (bit % 8)
            f = tmp_path / "flip.pt"
            f.write_bytes(bytes(flipped))
            try:
                back = TTRTable.load(f)
            except CheckpointError:
                refused += 1
                continue
            assert back.settings == s and back.build_info == t.build_info and torch.equal(back.values, t.values), bit
        assert refused > 100

    def test_non_finite_values_with_a_matching_checksum_are_refused(self, tmp_path):
        from navintent_torch.utils.checkpoints import payload_checksum

        t = load_or_build(SMALL_SETTINGS, progress=False)
        p = tmp_path / "t.pt"
        t.save(p)
        payload = torch.load(p, weights_only=True)
        payload["values"][0, 0, 0, 0] = float("nan")
        payload["sha256"] = payload_checksum(payload)
        torch.save(payload, p)
        with pytest.raises(CheckpointError, match="NaN or infinite"):
            TTRTable.load(p)

    def test_a_stale_cache_file_is_rebuilt_and_a_file_for_a_folder_refused(self, tmp_path, capsys):
        s = TTRConfig(n_xy=9, n_theta=8, n_v=4, theta_steps=1, durations=(1, 2), max_sweeps=30, tol=1e-2)
        p = cache_path(s, tmp_path)
        TTRTable.build(s, progress=False).save(p)
        payload = torch.load(p, weights_only=True)
        payload["version"] = 1  # written by an older version of the code
        torch.save(payload, p)
        t = load_or_build(s, cache_dir=tmp_path, progress=False)
        assert "solving the table again" in capsys.readouterr().err
        assert TTRTable.load(p, s).values.shape == s.shape and torch.equal(TTRTable.load(p, s).values, t.values)
        blocker = tmp_path / "a-file"
        blocker.write_text("x")
        with pytest.raises(ValueError, match="is a file"):
            load_or_build(s, cache_dir=blocker, progress=False)
        with pytest.raises(ValueError, match="lies under"):
            load_or_build(s, cache_dir=blocker / "sub", progress=False)

    @pytest.mark.parametrize(
        "values,settings,err,match",
        [
            (torch.zeros(0, 4), None, ValueError, r"shape \(0, 4\)"),
            (torch.zeros(4, 2, 5, 5, dtype=torch.long), TTRConfig(n_xy=5, n_theta=4, n_v=2), TypeError, "floating"),
            ([[0.0]], None, TypeError, "floating-point tensor"),
            (torch.full((4, 2, 5, 5), float("nan")), TTRConfig(n_xy=5, n_theta=4, n_v=2), ValueError, "NaN"),
            (torch.zeros(4, 2, 5, 5), {"n_xy": 5}, TypeError, "TTRConfig"),
        ],
    )
    def test_bad_tables_are_clear_errors(self, values, settings, err, match):
        with pytest.raises(err, match=match):
            TTRTable(values) if settings is None else TTRTable(values, settings)

    def test_cache_key_depends_on_settings(self, tmp_path):
        a = cache_path(SMALL_SETTINGS, tmp_path)
        b = cache_path(TTRConfig(**{**SMALL_SETTINGS.to_dict(), "n_xy": 27, "durations": (1, 2, 4, 8)}), tmp_path)
        assert a != b and a.parent == tmp_path

    def test_cache_key_carries_the_solver_fingerprint(self, tmp_path, monkeypatch, small_table):
        """The cache's file names carry the solver's fingerprint: other solver code looks for (and
        builds) another file, and a table built by other solver code is refused."""
        import shutil

        from navintent_torch.model import ttr_solver

        s = SMALL_SETTINGS
        fp = ttr_solver.solver_fingerprint()
        here = cache_path(s, tmp_path)
        assert len(fp) == 64 and here.name == f"ttr-{s.key()}-{fp[:10]}.pt"
        shutil.copy(cache_path(s), here)  # the session's table, built by this code
        assert torch.equal(load_or_build(s, cache_dir=tmp_path, progress=False).values, small_table.values)
        builds = []

        def build(cls, settings, progress=True):  # stands in for the solver: records that it was asked
            builds.append(settings)
            return cls(small_table.values.clone() + 1.0, settings)

        monkeypatch.setattr(TTRTable, "build", classmethod(build))
        assert load_or_build(s, cache_dir=tmp_path, progress=False) is not None and builds == []  # cached
        monkeypatch.setattr(ttr_solver, "solver_fingerprint", lambda: "0123456789" + "f" * 54)  # other code
        assert cache_path(s, tmp_path).name == f"ttr-{s.key()}-0123456789.pt"
        new = load_or_build(s, cache_dir=tmp_path, progress=False)
        assert builds == [s] and cache_path(s, tmp_path).exists()  # built afresh, not the old file
        assert torch.equal(new.values, small_table.values + 1.0)
        with pytest.raises(CheckpointError, match="other TTR solver code"):
            TTRTable.load(here, s)
        assert torch.equal(TTRTable.load(here, s, check_solver=False).values, small_table.values)

    def test_solver_fingerprint_follows_code_not_comments(self, tmp_path):
        """The fingerprint hashes the solver's and the grid's code: an edit of comments, docstrings or
        formatting only leaves it (and the cached tables) as they are; a sign flip changes it."""
        from pathlib import Path

        from navintent_torch.model import ttr_solver

        here = Path(ttr_solver.__file__).parent
        src = {n: (here / n).read_text() for n in ("ttr_solver.py", "grid.py")}

        def fingerprint(**edits):
            d = tmp_path / str(len(list(tmp_path.iterdir())))
            d.mkdir()
            for n, text in src.items():
                for old, new in edits.get(n.replace(".py", ""), []):
                    assert old in text, old
                    text = text.replace(old, new, 1)
                (d / n).write_text(text)
            return ttr_solver._fingerprint(d)

        base = fingerprint()
        assert base == ttr_solver.solver_fingerprint()
        cosmetic = {
            "ttr_solver": [
                ('"""Value (s) used for', '"""The value (s) used for'),
                ("    s = settings\n", "    # a comment\n    s = settings  # the settings\n"),
                (
                    "def _wrap(a: torch.Tensor) -> torch.Tensor:\n",
                    'def _wrap(a: torch.Tensor) -> torch.Tensor:\n    """Wrap to [-pi, pi)."""\n',
                ),
            ],
            "grid": [("Symmetric axis on", "A symmetric axis on")],
        }
        assert fingerprint(**cosmetic) == base
        assert fingerprint(ttr_solver=[('val = val + c["tau"]', 'val = val - c["tau"]')]) != base
        assert fingerprint(grid=[("torch.sinh(self.warp * s)", "torch.sinh(-self.warp * s)")]) != base

    def test_rebuild_replaces_a_corrupt_cache(self, tmp_path):
        s = TTRConfig(n_xy=9, n_theta=8, n_v=4, theta_steps=1, durations=(1, 2), max_sweeps=30, tol=1e-2)
        p = cache_path(s, tmp_path)
        p.write_bytes(b"garbage")
        with pytest.raises(CheckpointError):
            load_or_build(s, cache_dir=tmp_path, progress=False)
        t = load_or_build(s, cache_dir=tmp_path, rebuild=True, progress=False)
        assert TTRTable.load(p, s).values.shape == s.shape and torch.isfinite(t.values).all()


def test_solver_refines_toward_reference(reference):
    """A finer grid is closer to the grid-free values than a coarser one (the solver converges)."""
    coarse = TTRTable.build(
        TTRConfig(n_xy=17, n_theta=12, n_v=6, theta_steps=1, max_sweeps=60, tol=1e-3), progress=False
    ).double()
    fine = load_or_build(SMALL_SETTINGS, progress=False).double()
    assert reference_errors(fine, reference)["mae"] < reference_errors(coarse, reference)["mae"]
