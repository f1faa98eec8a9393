"""The Time-To-Reach solver: semi-Lagrangian value iteration on a warped grid.

Problem: the least time ``T(z)`` to bring the extended Dubins car from ``z`` into
the target with ``|a| <= a_max``, ``|omega| <= omega_max``, ``0 <= v <= v_max``, on
``|x|, |y| <= extent``. Two targets (``TTRConfig.target``):

* ``"pose"`` (the thesis's): the goal pose at rest, the ball ``||(x, y, wrap(theta), v)|| <= r``
  (r = 0.2);
* ``"position"``: a pass-through goal, the disc ``||(x, y)|| <= r`` with any heading and any
  speed (people walk through places rather than stopping at them).

A smaller ``v_max`` is a walker with a preferred top speed: the table's look-up charges speeds
above it the time to brake to it (:class:`~navintent_torch.model.ttr.TTRTable`).

Scheme (dynamic programming over constant-control segments)::

    T(z) = min over controls u and durations tau of
               hit(z, u, tau)                       if the exact path enters the target
               tau + T(Phi_tau(z, u))               otherwise

where ``Phi_tau`` is the exact flow of the continuous dynamics under the
constant control ``u`` for ``tau`` seconds (speed clipped to ``[0, v_max]``).
Four choices keep numerical dissipation, which makes grid TTRs overshoot by
25-80 %, small:

1. *Exact headings.* The turn rates are ``j dtheta / dt`` with ``dt = k dtheta /
   omega_max``, so every segment ends exactly on a heading node: no
   interpolation, hence no dissipation, in theta.
2. *Long segments.* Durations ``tau = m dt`` for several ``m`` (1, 2, 4, 8 by
   default): a straight run or a long turn costs one interpolation, not one per
   ``dt``. Every candidate is the time of a feasible control sequence, so the
   extra choices only remove overshoot.
3. *Exact target.* For nodes near the target the continuous path of each
   segment is tested against the target ball on a fine time grid, and entering
   costs the hitting time, not a whole segment.
4. *Warped axes* (see :mod:`navintent_torch.model.grid`): fine cells near the goal pose
   where the value function is rough, coarse ones far away.

Interpolation in (x, y, v) is trilinear in the grid coordinates via
``torch.nn.functional.grid_sample``, batched over headings; positions leaving
the domain are clamped to its border. The iteration starts from a large value
and decreases monotonically; it stops when no finite value changes by more than
``tol`` seconds. The only Python loops are over sweeps and over the few dozen
(control, duration) candidates, never over cells.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from .grid import ExpAxis, PeriodicAxis, SinhAxis

__all__ = [
    "TTRConfig",
    "solve_ttr",
    "UNREACHED",
    "TARGETS",
    "SOLVER_VERSION",
    "solver_fingerprint",
    "normalized_source",
]


UNREACHED = 1.0e4
"""Value (s) used for not-yet-reached states during the iteration."""

SOLVER_VERSION = 1
"""Deliberate version of the solver's numbers: part of :meth:`TTRConfig.key`, so bumping it also
invalidates what was fitted on a table (e.g. value residuals, which record the key). Any edit of
the solver's code rebuilds cached tables without it, through :func:`solver_fingerprint`."""

_FINGERPRINT_SOURCES = ("ttr_solver.py", "grid.py")
"""The modules of :mod:`navintent_torch.model` whose code determines a table's values: the solver and
the grid axes it solves on (the settings themselves are in :meth:`TTRConfig.key`)."""


def normalized_source(source: str) -> str:
    """Python source with its comments, docstrings and formatting removed (parsed, bare string
    statements dropped, unparsed by :mod:`ast`), so that only edits of the code itself change it.

    Raises:
        SyntaxError: ``source`` is not valid Python.
    """
    tree = ast.parse(source)
    for node in ast.walk(tree):
        for name in ("body", "orelse", "finalbody"):  # docstrings, and strings after assignments
            stmts = getattr(node, name, None)
            if isinstance(stmts, list) and stmts and all(isinstance(x, ast.stmt) for x in stmts):
                kept = [
                    x
                    for x in stmts
                    if not (
                        isinstance(x, ast.Expr) and isinstance(x.value, ast.Constant) and isinstance(x.value.value, str)
                    )
                ]
                setattr(node, name, kept or [ast.Pass()])
    return ast.unparse(tree)


@functools.lru_cache(maxsize=None)  # noqa: UP033 (kept: part of the solver fingerprint)
def solver_fingerprint() -> str:
    """SHA-256 (hex) of the code that determines a TTR table's values: :data:`SOLVER_VERSION` and the
    normalized source (:func:`normalized_source`) of the solver (this module) and of the grid axes
    (:mod:`navintent_torch.model.grid`). Part of the table cache's file names
    (:func:`~navintent_torch.model.ttr.cache_path`), so an edit of the solver always rebuilds.
    Computed once per process (an edit takes effect in the next one).

    Edits of comments, docstrings or formatting only leave it unchanged; any other edit changes it,
    including ones that do not change the numbers (a renamed variable), which then cost one rebuild
    per cached table. A Python version whose :func:`ast.unparse` writes the same code differently
    does too. Where the source files cannot be read (a package shipped without them) the modules'
    compiled code is hashed instead.
    """
    return _fingerprint(Path(__file__).resolve().parent)


def _fingerprint(directory: Path) -> str:
    """:func:`solver_fingerprint` of the modules :data:`_FINGERPRINT_SOURCES` in ``directory``."""
    h = hashlib.sha256(f"solver-version {SOLVER_VERSION}\n".encode())
    for name in _FINGERPRINT_SOURCES:
        try:
            text = normalized_source((Path(directory) / name).read_text(encoding="utf-8"))
        except OSError:  # no source beside the compiled package: hash the module's compiled code
            import importlib.util
            import marshal

            mod = f"{__package__}.{name[:-3]}"
            text = marshal.dumps(importlib.util.find_spec(mod).loader.get_code(mod)).hex()
        h.update(f"{name}\n{text}\n".encode())
    return h.hexdigest()


TARGETS = ("pose", "position")
"""The target families: the goal pose at rest, or the goal position passed at any heading and speed."""


@dataclass(frozen=True)
class TTRConfig:
    """Everything that determines a TTR table. Frozen: it keys the on-disk cache.

    Attributes:
        extent: half-width of the square position domain (m).
        n_xy: nodes per position axis.
        n_theta: heading nodes (periodic).
        n_v: speed nodes on ``[0, v_max]``.
        xy_warp: sinh warp of the position axes (0 = uniform).
        v_warp: exponential warp of the speed axis (0 = uniform).
        theta_steps: heading nodes turned per base step at ``omega_max``; sets
            the base step ``dt = theta_steps * (2 pi / n_theta) / omega_max``.
        durations: segment durations as multiples of ``dt``.
        accels: solver accelerations as fractions of ``a_max``.
        v_max, a_max, omega_max: control and speed bounds.
        target_radius: radius of the target: the ball in (x, y, theta, v) (``target="pose"``) or
            the disc in (x, y) (``target="position"``).
        target: ``"pose"`` (the goal pose at rest) or ``"position"`` (pass through the goal position).
        max_sweeps: cap on value-iteration sweeps.
        hit_multiple_max: the exact target test is made for segments up to this
            many base steps long (longer ones end in the interpolated value).
        max_sweeps: cap on value-iteration sweeps.
        tol: convergence tolerance (s).
    """

    extent: float = 8.0
    n_xy: int = 61
    n_theta: int = 48
    n_v: int = 16
    xy_warp: float = 3.0
    v_warp: float = 1.5
    theta_steps: int = 2
    durations: tuple[int, ...] = (1, 2, 4, 8)
    accels: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)
    v_max: float = 2.2
    a_max: float = 1.0
    omega_max: float = 1.5
    target_radius: float = 0.2
    hit_multiple_max: int = 2
    max_sweeps: int = 200
    tol: float = 1e-4
    target: str = "pose"

    def __post_init__(self):
        if self.target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {self.target!r}")
        if self.n_xy < 3 or self.n_theta < 4 or self.n_v < 2:
            raise ValueError(f"grid too small: {self}")
        if self.theta_steps < 1 or not self.durations or min(self.durations) < 1:
            raise ValueError("theta_steps and durations must be positive integers")
        if any(abs(a) > 1.0 + 1e-12 for a in self.accels):
            raise ValueError("accels are fractions of a_max and must lie in [-1, 1]")

    # -- derived quantities -------------------------------------------------
    @property
    def x_axis(self) -> SinhAxis:
        return SinhAxis(self.extent, self.n_xy, self.xy_warp)

    @property
    def theta_axis(self) -> PeriodicAxis:
        return PeriodicAxis(self.n_theta)

    @property
    def v_axis(self) -> ExpAxis:
        return ExpAxis(self.v_max, self.n_v, self.v_warp)

    @property
    def dt(self) -> float:
        """Base segment duration (s)."""
        return self.theta_steps * self.theta_axis.spacing / self.omega_max

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """Table shape ``(n_theta, n_v, n_xy, n_xy)`` (the storage order)."""
        return (self.n_theta, self.n_v, self.n_xy, self.n_xy)

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["target"] == "pose":  # the thesis's target: keys (and cached tables) as before the option existed
            del d["target"]
        d["durations"] = list(self.durations)
        d["accels"] = list(self.accels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TTRConfig":  # noqa: UP037 (kept: part of the solver fingerprint)
        d = dict(d)
        d["durations"] = tuple(d["durations"])
        d["accels"] = tuple(d["accels"])
        return cls(**d)

    def key(self) -> str:
        """Short hash of the settings and :data:`SOLVER_VERSION`: the table's identity as recorded by
        what is fitted on it (value residuals) and in reports. The cache's file names add
        :func:`solver_fingerprint` (:func:`~navintent_torch.model.ttr.cache_key`)."""
        blob = json.dumps({"settings": self.to_dict(), "solver": SOLVER_VERSION}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:12]


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2.0 * math.pi) - math.pi


def _segment_paths(th0, v0, omega, accel, tau, n_sub, v_max):
    """Exact paths of constant-control segments, sampled at ``n_sub`` times.

    th0: (J, 1) headings, v0: (1, L) speeds (broadcast to (J, L)); returns
    displacement (dx, dy), heading and speed at times ``t_s = s tau / n_sub``,
    s = 1..n_sub, each (J, L, n_sub) in float64. Positions use a fine midpoint
    quadrature of the clipped speed profile.
    """
    n_q = 8 * n_sub
    tq = (torch.arange(n_q, dtype=torch.float64) + 0.5) * (tau / n_q)
    v = (v0[..., None] + accel * tq).clamp(0.0, v_max)
    th = th0[..., None] + omega * tq
    dx = torch.cumsum(v * torch.cos(th), -1) * (tau / n_q)
    dy = torch.cumsum(v * torch.sin(th), -1) * (tau / n_q)
    idx = torch.arange(1, n_sub + 1) * 8 - 1
    ts = torch.arange(1, n_sub + 1, dtype=torch.float64) * (tau / n_sub)
    shape = dx.shape[:-1] + (n_sub,)
    th_s = (th0[..., None] + omega * ts).expand(shape)
    v_s = (v0[..., None] + accel * ts).clamp(0.0, v_max).expand(shape)
    return dx[..., idx], dy[..., idx], th_s, v_s, ts


def solve_ttr(
    settings: TTRConfig = TTRConfig(), progress: bool = True, dtype: torch.dtype = torch.float32, device=None
) -> tuple[torch.Tensor, dict]:
    """Solve for the TTR on the grid of ``settings``.

    Returns:
        values: ``(n_theta, n_v, n_xy, n_xy)`` TTR in seconds at the nodes
            (heading, speed, x, y).
        info: dict with ``sweeps``, ``seconds``, ``converged`` and ``max_change``.
    """
    s = settings
    t_start = time.perf_counter()
    xa, ta, va = s.x_axis, s.theta_axis, s.v_axis
    xs = xa.nodes(device=device)
    ths = ta.nodes(device=device)
    vs = va.nodes(device=device)
    J, L, N = s.n_theta, s.n_v, s.n_xy
    dt = s.dt
    k = s.theta_steps
    r = s.target_radius
    omega_idx = list(range(-k, k + 1))  # heading nodes per base step
    accels = [a * s.a_max for a in s.accels]

    TH = ths[:, None]
    V0 = vs[None, :]
    X = xs[None, None, :, None]
    Y = xs[None, None, None, :]
    full_th = ths[:, None, None, None]
    full_v = vs[None, :, None, None]
    position = s.target == "position"
    if position:
        inside = (X**2 + Y**2 + 0.0 * full_th + 0.0 * full_v) <= r * r
    else:
        inside = (X**2 + Y**2 + _wrap(full_th) ** 2 + full_v**2) <= r * r
    inside = inside.expand(J, L, N, N)

    # Candidates: (theta shift, unit-coordinate successor tensors, near-node hit times)
    candidates = []
    n_sub_base = 16
    near_idx_empty = torch.zeros((0, 4), dtype=torch.long, device=device)
    for m in s.durations:
        tau = m * dt
        # a node can enter the target within tau only if it is close in every coordinate
        reach_xy = r + tau * (full_v + 0.5 * s.a_max * tau).clamp(max=s.v_max)
        near = (X**2 + Y**2).sqrt() <= reach_xy + 1e-9
        if not position:  # the ball also needs the heading and the speed close to 0
            near = near & (full_v <= r + s.a_max * tau + 1e-9) & (_wrap(full_th).abs() <= r + s.omega_max * tau + 1e-9)
        near = near.expand(J, L, N, N)
        near_idx = near.nonzero() if m <= s.hit_multiple_max else near_idx_empty
        for jw in omega_idx:
            omega = jw * ta.spacing / dt
            for a in accels:
                dxs, dys, thp, vp, ts = _segment_paths(TH, V0, omega, a, tau, n_sub_base * m, s.v_max)
                dx, dy, v_end = dxs[..., -1], dys[..., -1], vp[..., -1]  # (J, L)
                # exact hitting of the target along the segment, near nodes only
                hit = None
                if near_idx.shape[0] > 0:
                    hit = _hit_times(near_idx, xs, dxs, dys, thp, vp, ts, r, position=position)
                candidates.append(dict(shift=jw * m, tau=tau, dx=dx, dy=dy, v_end=v_end, near_idx=near_idx, hit=hit))

    info_setup = time.perf_counter() - t_start
    T = torch.full((J, L, N, N), UNREACHED, dtype=dtype, device=device)
    T[inside] = 0.0
    info = {"sweeps": 0, "converged": False, "max_change": float("inf")}
    bar = None
    if progress:
        from ..utils.progress import progress_bar

        bar = progress_bar(total=s.max_sweeps, desc="TTR sweeps", unit="sweep", leave=False)
    flat_strides = torch.tensor([L * N * N, N * N, N, 1], device=device)
    for sweep in range(s.max_sweeps):
        Tn = T.clone()
        inp = Tn[:, None]  # (J, 1, L, N, N): updated in place, so later candidates see fresher values
        for c in candidates:
            gx = xa.to_unit(X + c["dx"][:, :, None, None])  # (J, L, N, 1)
            gy = xa.to_unit(Y + c["dy"][:, :, None, None])  # (J, L, 1, N)
            gv = 2.0 * va.to_unit(c["v_end"]) - 1.0  # (J, L)
            grid = torch.stack(torch.broadcast_tensors(gy.to(dtype), gx.to(dtype), gv[:, :, None, None].to(dtype)), -1)
            src = torch.roll(inp, shifts=-c["shift"], dims=0)
            val = F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=True)[:, 0]
            val = val + c["tau"]
            if c["hit"] is not None:
                flat = (c["near_idx"] * flat_strides).sum(-1)
                vf = val.view(-1)
                vf[flat] = torch.minimum(vf[flat], c["hit"].to(dtype))
            torch.minimum(Tn, val, out=Tn)
        Tn[inside] = 0.0
        finite = Tn < UNREACHED / 2
        change = float((T - Tn)[finite].abs().max()) if finite.any() else float("inf")
        unreached = int((~finite).sum())
        T = Tn
        info.update(sweeps=sweep + 1, max_change=change, unreached=unreached)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(change=f"{change:.2e}", unreached=unreached)
        if unreached == 0 and change < s.tol:
            info["converged"] = True
            break
    if bar is not None:
        bar.close()
    info["seconds"] = time.perf_counter() - t_start
    info["setup_seconds"] = info_setup
    return T, info


def _hit_times(near_idx, xs, dxs, dys, thp, vp, ts, r, chunk=200_000, position=False):
    """First time (s) each near node's segment path enters the target (the ball, or the disc in
    (x, y) with ``position``; UNREACHED if never)."""
    out = []
    for start in range(0, near_idx.shape[0], chunk):
        idx = near_idx[start : start + chunk]
        j, l, ix, iy = idx.unbind(-1)  # noqa: E741
        px = xs[ix][:, None] + dxs[j, l]
        py = xs[iy][:, None] + dys[j, l]
        nrm2 = px**2 + py**2 if position else px**2 + py**2 + _wrap(thp[j, l]) ** 2 + vp[j, l] ** 2
        ins = nrm2 <= r * r
        anyin = ins.any(-1)
        first = ins.to(torch.int8).argmax(-1)
        # refine linearly between the last sample outside and the first inside
        nrm = nrm2.sqrt()
        prev = (first - 1).clamp(min=0)
        n1 = nrm.gather(1, first[:, None])[:, 0]
        n0 = torch.where(first > 0, nrm.gather(1, prev[:, None])[:, 0], n1)
        t1 = ts[first]
        t0 = torch.where(first > 0, ts[prev], t1)
        frac = torch.where(n0 > n1, (n0 - r) / (n0 - n1).clamp(min=1e-12), torch.zeros_like(n0)).clamp(0, 1)
        t_hit = t0 + frac * (t1 - t0)
        out.append(torch.where(anyin, t_hit, torch.full_like(t_hit, UNREACHED)))
    return torch.cat(out)
