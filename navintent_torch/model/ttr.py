"""The Time-To-Reach table: a ``torch.nn.Module`` holding the solved grid, its
``grid_sample`` lookup, and the on-disk cache under ``checkpoints/``.

Lookup (goal-frame states, the goal at the origin: the pose at rest, or for a pass-through table
the position at any heading and speed, see :class:`~navintent_torch.model.ttr_solver.TTRConfig`):

* on the target itself (the ball, or the disc), exactly 0;
* inside the grid, multilinear interpolation in the grid coordinates (warped
  position and speed axes, periodic heading with no seam at +-pi), computed
  with ``torch.nn.functional.grid_sample``; differentiable in the states;
* outside it, a conservative continuation: a position beyond ``|x|, |y| <=
  extent`` is projected onto the border and pays the extra distance at top
  speed, ``||p - clamp(p)|| / v_max``; a speed above ``v_max`` (or below 0) is
  clamped and pays ``|excess| / a_max``. Never NaN, and a far goal never looks as
  near as the border.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

from ..kernels import ops as kernel_ops
from ..kernels.build import kernel_available
from ..kernels.ops import TableGeometry
from ..utils.checkpoints import CheckpointError, CheckpointVersionError, read_versioned, write_versioned
from ..utils.paths import repo_checkpoint_dir
from . import ttr_solver
from .dynamics import check_states, wrap_angle
from .ttr_solver import SOLVER_VERSION, TTRConfig, solve_ttr

__all__ = [
    "successor_lookup_available",
    "TTRTable",
    "default_cache_dir",
    "cache_key",
    "cache_path",
    "load_or_build",
    "SMALL_SETTINGS",
    "PRESETS",
    "FILE_FORMAT",
    "FILE_VERSION",
]


FILE_FORMAT = "navintent-ttr-table"
FILE_VERSION = 2
"""2: the checksum covers the whole file (settings, key, versions, info and values), not the values only."""

SMALL_SETTINGS = TTRConfig(n_xy=25, n_theta=16, n_v=8, theta_steps=1, max_sweeps=80, tol=1e-3)
"""A coarse table that builds in a few seconds: for tests and quick runs only."""

PRESETS = {
    "small": SMALL_SETTINGS,
    "coarse": TTRConfig(n_xy=41, n_theta=32, n_v=12, theta_steps=1),
    "default": TTRConfig(),
    "fine": TTRConfig(n_xy=71, n_theta=56, n_v=18, theta_steps=2),
}
"""Named table settings: ``default`` is what the package uses; ``coarse`` and ``fine``
bracket it in the accuracy benchmark; ``small`` is for tests."""


class TTRTable(torch.nn.Module):
    """TTR values on the grid of ``settings``, looked up with ``grid_sample``.

    Args:
        values: ``(n_theta, n_v, n_xy, n_xy)`` TTR (s) at the nodes (heading,
            speed, x, y), as returned by :func:`~navintent_torch.model.ttr_solver.solve_ttr`.
        settings: the :class:`TTRConfig` the values were solved with.

    ``values`` is a buffer, so ``.to(device)``, ``.double()`` and ``state_dict``
    work as for any module.
    """

    def __init__(self, values: torch.Tensor, settings: TTRConfig = TTRConfig()):
        super().__init__()
        if not isinstance(settings, TTRConfig):
            raise TypeError(f"settings must be a TTRConfig, got {type(settings).__name__}")
        if not isinstance(values, torch.Tensor) or not values.is_floating_point():
            raise TypeError(
                f"TTR values must be a floating-point tensor, got {getattr(values, 'dtype', type(values).__name__)}"
            )
        if tuple(values.shape) != settings.shape:
            raise ValueError(
                f"TTR values have shape {tuple(values.shape)}, the settings need (n_theta, n_v, n_xy, "
                f"n_xy) = {settings.shape}"
            )
        if not torch.isfinite(values).all():
            raise ValueError("TTR values contain NaN or inf")
        self.settings = settings
        self.register_buffer("values", values)

    @classmethod
    def build(cls, settings: TTRConfig = TTRConfig(), progress: bool = True) -> TTRTable:
        """Solve a new table (see :func:`solve_ttr`); no caching."""
        values, info = solve_ttr(settings, progress=progress)
        table = cls(values, settings)
        table.build_info = info
        return table

    def extra_repr(self) -> str:
        s = self.settings
        return f"shape={s.shape}, extent={s.extent}, key={s.key()}"

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        """TTR (s) of goal-frame states.

        Args:
            states: ``(..., 4)`` states ``(x [m], y [m], theta [rad], v [m/s])``
                relative to the goal (goal pose at the origin, at rest).

        Returns:
            ``(...)`` time to reach (s), same dtype as the table.
        """
        check_states(states, "states", 4)
        x, y, th, v = states.to(self.values.dtype).unbind(-1)
        return self.lookup(x, y, th, v)

    def lookup(
        self, x: torch.Tensor, y: torch.Tensor, theta: torch.Tensor, v: torch.Tensor, *, speed_in_range: bool = False
    ) -> torch.Tensor:
        """TTR (s) of goal-frame states given by their components, which broadcast together.

        The same numbers as :meth:`forward` on ``stack(broadcast(x, y, theta, v), -1)``,
        with no input checks (callers check their inputs). A component may keep
        a smaller shape than the result when it is shared: the successors of
        one state under every control have one position, so ``x, y (..., 1)``
        with ``theta, v (..., U)`` does the position part of the work (warp,
        clamp, distance outside the grid) once per state, not once per control.

        Args:
            x, y: goal-frame position (m).
            theta: goal-frame heading (rad), any real value (wrapped here).
            v: speed (m/s).

            speed_in_range: the caller guarantees ``0 <= v <= v_max`` (e.g. speeds it
                clipped itself), which saves the test for the speed continuation.

        Returns:
            ``(...)`` time to reach (s), the broadcast shape, the dtype of the table.
        """
        dt = self.values.dtype
        x, y, theta, v = (t.to(dt) for t in (x, y, theta, v))
        if torch.is_grad_enabled() and any(t.requires_grad for t in (x, y, theta, v, self.values)):
            return self._lookup_autograd(x, y, theta, v)
        return self._lookup_fast(x, y, theta, v, speed_in_range)

    def lookup_product(self, x: torch.Tensor, y: torch.Tensor, theta: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """TTR (s) of the successors of states under a product control set.

        Args:
            x, y: ``(...)`` goal-frame position (m) after the step, shared by every control.
            theta: ``(..., Nw)`` goal-frame headings (rad), one per turn rate, any real value.
            v: ``(..., Na)`` speeds (m/s), one per acceleration; leading dimensions broadcast.

        Returns:
            ``(..., Nw, Na)`` time to reach (s): the numbers of
            ``lookup(x[..., None, None], y[..., None, None], theta[..., :, None], v[..., None, :])``.
            On CPU without autograd this runs the fused kernel of :mod:`navintent_torch.kernels`
            when it is available, else the ``grid_sample`` path. Like :meth:`lookup`, no
            input checks (the callers, e.g. :meth:`~navintent_torch.model.value.QFunction.ttr_next`,
            check the states).
        """
        if self._kernel_serves((x, y, theta, v)):
            return kernel_ops.successor_lookup(self.xy_major(), x, y, theta, v, self.kernel_geometry())
        return self.lookup(
            x[..., None, None],
            y[..., None, None],
            theta.unsqueeze(-1),
            v.unsqueeze(-2),
            speed_in_range=bool(((v >= 0) & (v <= self.settings.v_max)).all()),
        )

    # -- the fused kernels ---------------------------------------------------------------
    def kernel_geometry(self) -> TableGeometry:
        """The table's geometry as :mod:`navintent_torch.kernels` takes it."""
        s = self.settings
        return TableGeometry(
            float(s.extent),
            float(s.xy_warp),
            float(s.v_max),
            float(s.v_warp),
            float(s.a_max),
            float(s.target_radius),
            1.0 if s.target == "position" else 0.0,
        )

    def xy_major(self) -> torch.Tensor:
        """``(N, N, J, L)`` contiguous copy of the values (x, y, heading, speed), the kernels' layout;
        cached on the table and rebuilt when ``values`` is replaced or changed by a tensor operation
        (its version counter); writes through ``values.data`` or a NumPy view are not seen (as for
        :meth:`_pair_volume`)."""
        vals = self.values
        key = (vals.data_ptr(), vals._version, vals.dtype, tuple(vals.shape))
        cache = getattr(self, "_xy_major_cache", None)
        if cache is None or cache[0] != key:
            cache = (key, vals.permute(2, 3, 0, 1).contiguous())
            self._xy_major_cache = cache
        return cache[1]

    def kernel_available(self) -> bool:
        """Whether the fused kernels compute this table's look-ups: the class's own look-up (a
        subclass that changes it gets the tensor paths, which call its methods), float32 or
        float64 values on the CPU, and the kernels enabled and built (builds them if needed)."""
        vals = self.values
        cls = type(self)
        plain = all(
            getattr(cls, m) is getattr(TTRTable, m)
            for m in ("lookup_product", "lookup", "_lookup_fast", "forward", "kernel_available")
        )
        return (
            plain and vals.device.type == "cpu" and vals.dtype in (torch.float32, torch.float64) and kernel_available()
        )

    def _kernel_serves(self, inputs) -> bool:
        """Whether the fused look-up applies to ``inputs`` (CPU tensors, no autograd) on this table."""
        if any(t.device.type != "cpu" for t in inputs):
            return False
        if torch.is_grad_enabled() and any(t.requires_grad for t in tuple(inputs) + (self.values,)):
            return False
        return self.kernel_available()

    def _lookup_autograd(self, x, y, th, v):
        """Plain out-of-place lookup (differentiable); the reference for :meth:`_lookup_fast`."""
        s = self.settings
        vals = self.values
        x, y, th, v = torch.broadcast_tensors(x, y, th, v)
        lead = x.shape
        x, y, th, v = (t.reshape(-1) for t in (x, y, th, v))
        E = s.extent
        xc, yc = x.clamp(-E, E), y.clamp(-E, E)
        extra_d = torch.sqrt((x - xc) ** 2 + (y - yc) ** 2 + 1e-30) - 1e-15
        vc = v.clamp(0.0, s.v_max)
        extra_v = (v - vc).abs() / s.a_max
        J, L, N, _ = vals.shape
        ti = s.theta_axis.to_index(th)  # [0, J)
        j0 = torch.floor(ti).clamp(0, J - 1)
        frac = ti - j0
        j1 = torch.remainder(j0 + 1, J)
        vidx = s.v_axis.to_unit(vc) * (L - 1)
        gx = s.x_axis.to_unit(xc).clamp(-1.0, 1.0)
        gy = s.x_axis.to_unit(yc).clamp(-1.0, 1.0)
        D = J * L
        gd0 = 2.0 * (j0 * L + vidx) / (D - 1) - 1.0
        gd1 = 2.0 * (j1 * L + vidx) / (D - 1) - 1.0
        grid = torch.stack([torch.cat([gy, gy]), torch.cat([gx, gx]), torch.cat([gd0, gd1])], -1)
        out = F.grid_sample(
            vals.reshape(1, 1, D, N, N),
            grid.reshape(1, 1, 1, -1, 3),
            mode="bilinear",
            padding_mode="border",
            align_corners=True,
        ).reshape(2, -1)
        ttr = (1.0 - frac) * out[0] + frac * out[1]
        ttr = ttr + extra_d.clamp(min=0.0) / s.v_max + extra_v
        if s.target == "position":
            on_target = (x**2 + y**2) <= s.target_radius**2
        else:
            on_target = (x**2 + y**2 + wrap_angle(th) ** 2 + v**2) <= s.target_radius**2
        ttr = torch.where(on_target, torch.zeros_like(ttr), ttr)
        return ttr.reshape(lead)

    def _pair_volume(self) -> torch.Tensor:
        """``(1, 2, N, N, J L)`` view of the table for ``grid_sample``: depth ``x``, height ``y``,
        width the (heading, speed) node ``j L + l``, and two channels, heading nodes ``j``
        and ``j + 1`` (periodic), so that one trilinear sample returns both heading
        neighbours. The memory is ``(x, y, j L + l, channel)``: the successors of one state
        share a position, so their samples fall in a few cache lines. Rebuilt when
        ``values`` changes."""
        vals = self.values
        key = (vals.data_ptr(), vals._version, vals.dtype, vals.device, tuple(vals.shape))
        cache = getattr(self, "_pair_cache", None)
        if cache is None or cache[0] != key:
            J, L, N, _ = vals.shape
            pair = torch.stack([vals, torch.roll(vals, -1, dims=0)], -1)  # (J, L, N, N, 2)
            mem = pair.permute(2, 3, 0, 1, 4).reshape(N, N, J * L, 2).contiguous()
            cache = (key, mem.permute(3, 0, 1, 2).unsqueeze(0))
            self._pair_cache = cache
        return cache[1]

    def _lookup_fast(self, x, y, th, v, speed_in_range=False):
        """The lookup without autograd: the arithmetic of :meth:`_lookup_autograd`, done at
        each component's own shape, in place where possible, with one ``grid_sample``
        sample per state on the two-channel volume of :meth:`_pair_volume` (heading
        nodes ``j`` and ``j + 1``), split over the threads."""
        s = self.settings
        vol = self._pair_volume()
        J, L, N, _ = self.values.shape
        D = J * L
        E = s.extent
        shape = torch.broadcast_shapes(x.shape, y.shape, th.shape, v.shape)
        P = math.prod(shape)
        # position part, at the shape of x and y (shared by the controls): (2, ...) = (x, y)
        xy = torch.stack(torch.broadcast_tensors(x, y))
        xyc = xy.clamp(-E, E)
        gxy = s.x_axis.to_unit(xyc).clamp_(-1.0, 1.0)
        extra_d = torch.hypot(xy[0] - xyc[0], xy[1] - xyc[1]).div_(s.v_max)  # 0 inside the grid
        del xyc
        # speed part, at the shape of v
        vc = v.clamp(0.0, s.v_max)
        extra_v = None
        if not speed_in_range:
            v_lo, v_hi = torch.aminmax(v)
            if float(v_lo) < 0.0 or float(v_hi) > s.v_max:
                extra_v = (v - vc).abs_().div_(s.a_max)
        # grid coordinate of the (heading, speed) node j L + l is 2 (j L + l) / (D - 1) - 1:
        # the speed term at the shape of v, the heading term at the shape of theta
        vs = s.v_axis.to_unit(vc).mul_(2.0 * (L - 1) / (D - 1)).sub_(1.0)
        # heading part, at the shape of theta: continuous node index in [0, J), i.e.
        # theta_axis.to_index(th) with the period removed by floor (cheaper than remainder)
        ti = (th + math.pi).mul_(1.0 / s.theta_axis.spacing)
        ti.sub_(torch.floor(ti * (1.0 / J)), alpha=float(J))
        j0 = torch.floor(ti).clamp_(0.0, float(J - 1))
        frac = ti - j0
        # planar sample grid (coordinate, point): width the (heading, speed) node, height y,
        # depth x; read through a strided (P, 3) view
        grid = torch.stack(
            [torch.add(vs, j0.mul_(2.0 * L / (D - 1))).expand(shape), gxy[1].expand(shape), gxy[0].expand(shape)]
        )
        del j0
        nb = _grid_batches(P) if vol.device.type == "cpu" else 1
        pts = grid.reshape(3, nb, 1, 1, P // nb).permute(1, 2, 3, 4, 0)  # (nb, 1, 1, P / nb, 3) view
        out = F.grid_sample(
            vol.expand(nb, 2, N, N, D), pts, mode="bilinear", padding_mode="border", align_corners=True
        ).reshape(nb, 2, P // nb)
        if nb == 1:  # the heading weight broadcasts from the shape of theta
            out = out.reshape((2,) + tuple(shape))
            ttr = torch.lerp(out[0], out[1], frac)
        else:
            ttr = torch.lerp(out[:, 0], out[:, 1], frac.expand(shape).reshape(nb, P // nb)).reshape(shape)
        ttr.add_(extra_d)
        if extra_v is not None:
            ttr.add_(extra_v)
        # the target ball: only where the position is within it
        r2 = s.target_radius**2
        pos2 = xy.mul_(xy).sum(0)
        near = pos2 <= r2
        if s.target == "position" and bool(near.any()):  # the disc: the position alone decides
            ttr[near.expand(shape)] = 0.0
        elif bool(near.any()):  # the few points whose position is in the ball: test them alone
            w = ti.mul_(s.theta_axis.spacing).sub_(math.pi)  # wrap(theta) in [-pi, pi)
            idx = near.expand(shape).nonzero(as_tuple=True)
            d2 = pos2.expand(shape)[idx] + w.expand(shape)[idx] ** 2 + v.expand(shape)[idx] ** 2
            hit = d2 <= r2
            ttr[tuple(i[hit] for i in idx)] = 0.0
        return ttr

    # -- persistence --------------------------------------------------------
    def save(self, path: str | os.PathLike, info: dict | None = None) -> None:
        """Write the table with its settings, versions and a checksum."""
        values = self.values.detach().to("cpu", torch.float32).contiguous()
        payload = {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "solver_version": SOLVER_VERSION,
            "solver_fingerprint": ttr_solver.solver_fingerprint(),
            "settings": self.settings.to_dict(),
            "key": self.settings.key(),
            "values": values,
            "info": dict(info or getattr(self, "build_info", {}) or {}),
        }
        write_versioned(path, payload)  # with the checksum of the whole payload, atomically

    @classmethod
    def load(cls, path: str | os.PathLike, settings: TTRConfig | None = None, check_solver: bool = True) -> TTRTable:
        """Read a table file, checking format, versions, the checksum of everything in it, that its
        values are finite and (if given) its settings.

        Args:
            path: the file (written by :meth:`save`).
            settings: the settings the table must have been built with (``None``: any).
            check_solver: refuse a table built by other solver code (another
                :func:`~navintent_torch.model.ttr_solver.solver_fingerprint`, or none recorded);
                false accepts it, e.g. to compare an old table with a new one.

        Raises:
            CheckpointError: the file is unreadable or corrupt (any byte of settings, metadata or
                values changed), holds NaN or inf, was built with other settings or
                (``check_solver``) by other solver code;
                :class:`~navintent_torch.utils.checkpoints.CheckpointVersionError` (a subclass) for
                another file or solver version.
        """
        path = Path(path)
        payload = read_versioned(
            path,
            FILE_FORMAT,
            FILE_VERSION,
            CheckpointError,
            "TTR table",
            "rebuild it (navintent ttr build --rebuild)",
            missing=CheckpointError,
            checksum=True,
            finite=True,
            version_error=CheckpointVersionError,
        )
        if payload.get("solver_version") != SOLVER_VERSION:
            raise CheckpointVersionError(
                f"{path} has file version {payload.get('version')} / solver {payload.get('solver_version')}, "
                f"this code needs {FILE_VERSION} / {SOLVER_VERSION}: rebuild it (navintent ttr build --rebuild)"
            )
        if check_solver and payload.get("solver_fingerprint") != ttr_solver.solver_fingerprint():
            found = payload.get("solver_fingerprint")
            raise CheckpointError(
                f"{path} was built by other TTR solver code (fingerprint {str(found)[:10] if found else 'not recorded'}, "
                f"this code's {ttr_solver.solver_fingerprint()[:10]}): rebuild it (navintent ttr build --rebuild)"
            )
        try:
            file_settings = TTRConfig.from_dict(payload["settings"])
        except Exception as exc:  # noqa: BLE001
            raise CheckpointError(f"{path} has unreadable settings: {exc}") from exc
        if settings is not None and file_settings != settings:
            diff = {
                k: (v, settings.to_dict()[k]) for k, v in file_settings.to_dict().items() if settings.to_dict()[k] != v
            }
            raise CheckpointError(f"{path} was built with other settings (file, asked): {diff}")
        values = payload.get("values")
        if payload.get("key") != file_settings.key():
            raise CheckpointError(f"{path} is corrupt: its key {payload.get('key')!r} is not that of its settings")
        try:
            table = cls(values, file_settings)
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"{path} is corrupt: {exc}") from exc
        table.build_info = payload.get("info", {})
        return table


def _grid_batches(n_points: int) -> int:
    """Batches to split ``n_points`` samples into so that ``grid_sample`` (parallel over its
    batch dimension only, on CPU) uses every thread; 1 for small calls."""
    threads = torch.get_num_threads()
    if threads <= 1 or n_points < 32768:
        return 1
    for nb in range(min(threads, 16), 1, -1):
        if n_points % nb == 0:
            return nb
    return 1


def default_cache_dir() -> Path:
    """Where tables are cached: ``$NAVINTENT_CACHE``, else the project's ``checkpoints/``
    (when the package runs from a checkout), else ``~/.cache/navintent_torch``."""
    env = os.environ.get("NAVINTENT_CACHE")
    if env:
        return Path(env)
    repo_ckpt = repo_checkpoint_dir()
    if repo_ckpt.is_dir() and os.access(repo_ckpt, os.W_OK):
        return repo_ckpt
    return Path.home() / ".cache" / "navintent_torch"


def cache_key(settings: TTRConfig) -> str:
    """The cache's key of a table: ``<settings.key()>-<first 10 hex digits of the solver fingerprint>``.

    :meth:`TTRConfig.key` names the settings (and :data:`~navintent_torch.model.ttr_solver.SOLVER_VERSION`);
    :func:`~navintent_torch.model.ttr_solver.solver_fingerprint` hashes the solver's and the grid's
    code, so any edit of them (other than of comments, docstrings or formatting) gives new file names:
    the tables are rebuilt once on first use, and the old files stay unused on disk (they may be deleted).
    """
    return f"{settings.key()}-{ttr_solver.solver_fingerprint()[:10]}"


def cache_path(settings: TTRConfig, cache_dir: str | os.PathLike | None = None) -> Path:
    """File name of the cached table for ``settings``: ``ttr-<cache_key(settings)>.pt``."""
    return Path(cache_dir or default_cache_dir()) / f"ttr-{cache_key(settings)}.pt"


def load_or_build(
    settings: TTRConfig = TTRConfig(),
    cache_dir: str | os.PathLike | None = None,
    rebuild: bool = False,
    progress: bool = True,
) -> TTRTable:
    """The cached table for ``settings``, built (and cached) on first use.

    The file is :func:`cache_path`: keyed by the settings and by the solver's code
    (:func:`cache_key`), so a table built by other solver code is never loaded; an edit of the
    solver rebuilds it. A cached file that is corrupt or mismatched raises :class:`CheckpointError`
    unless ``rebuild`` is true, in which case the table is solved again; one written by another
    version of the code (file format or solver) is stale and is solved again, with a notice on
    stderr. The cache folder is checked before any solving (a file in its place, or in the
    place of a folder above it, is an error).

    Raises:
        CheckpointError: a corrupt or mismatched cached table.
        ValueError: the cache folder cannot be one (see
            :func:`~navintent_torch.utils.outputs.check_output_dir`).
    """
    from ..utils.outputs import check_output_dir

    path = cache_path(settings, cache_dir)
    if path.exists() and not rebuild:
        try:
            return TTRTable.load(path, settings)
        except CheckpointVersionError as exc:
            print(f"navintent: {exc}; solving the table again", file=sys.stderr)
    check_output_dir(path.parent, what="TTR cache folder", tracked_ok=True)
    table = TTRTable.build(settings, progress=progress)
    table.save(path)
    return table


def successor_lookup_available(table) -> bool:
    """Whether :meth:`TTRTable.lookup_product` of ``table`` runs the fused look-up (without
    autograd); builds the kernels if needed."""
    return isinstance(table, TTRTable) and table.kernel_available()
