"""Grid-free facts about the TTR, for tests and the accuracy benchmark.

* the pure-rotation closed form ``TTR(0, 0, theta, 0) = max(0, (|wrap theta| - r) / omega_max)``;
* the ray closed form: on ``x = -d, y = 0, theta = 0`` the problem is the 1D double
  integrator to the disc ``p^2 + v^2 <= r^2`` (with the speed cap);
* the lower bounds every correct TTR satisfies;
* a reader for ``shared/reference/ttr_reference.json`` (states computed by
  trajectory optimisation, without a grid);
* for the pass-through target (``TTRConfig.target = "position"``, the disc ``x^2 + y^2 <= r^2``
  at any heading and speed): the straight-run closed form :func:`position_ray_ttr` (heading at the
  goal: accelerate to ``v_max`` and keep it), which is also a lower bound for every heading
  (:func:`position_lower_bound`), and :func:`position_reference_errors`.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import torch

from ..utils.paths import default_reference_path as _shared_reference_path
from .dynamics import A_MAX, OMEGA_MAX, V_MAX, wrap_angle

__all__ = [
    "pure_rotation_ttr",
    "ray_ttr",
    "lower_bound",
    "default_reference_path",
    "load_reference",
    "reference_errors",
    "position_ray_ttr",
    "position_lower_bound",
    "position_reference_errors",
]


R_TARGET = 0.2


def pure_rotation_ttr(theta: torch.Tensor, r: float = R_TARGET, omega_max: float = OMEGA_MAX) -> torch.Tensor:
    """TTR (s) of ``(0, 0, theta, 0)``: turning on the spot; any shape."""
    return ((wrap_angle(theta).abs() - r) / omega_max).clamp(min=0.0)


def ray_ttr(
    d: torch.Tensor, v: torch.Tensor, r: float = R_TARGET, v_max: float = V_MAX, n_phi: int = 2001, chunk: int = 4096
) -> torch.Tensor:
    """TTR (s) on the ray ``x = -d, y = 0, theta = 0`` with speed ``v`` (m/s), ``d`` (m).

    Valid where ``v^2 / 2 <= d - r`` (the person can stop before the target's far side);
    elsewhere the value is returned as NaN. ``d`` and ``v`` broadcast. The minimum over the
    arrival angle ``phi in [0, pi/2]`` is taken on ``n_phi`` points (accurate to ~1e-6 s).
    Assumes ``|a| <= 1``.
    """
    d, v = torch.broadcast_tensors(torch.as_tensor(d, dtype=torch.float64), torch.as_tensor(v, dtype=torch.float64))
    phi = torch.linspace(0.0, math.pi / 2, n_phi, dtype=torch.float64)
    vf = r * torch.sin(phi)
    flat_d, flat_v = d.reshape(-1), v.reshape(-1)
    parts = []
    for i in range(0, flat_d.numel(), chunk):  # chunks bound the (points x phi) memory
        dd, vv = flat_d[i : i + chunk, None], flat_v[i : i + chunk, None]
        D = dd - r * torch.cos(phi)
        vp = torch.sqrt((D + (vv**2 + vf**2) / 2).clamp(min=0.0))
        t_free = (vp - vv) + (vp - vf)
        t_cap = (v_max - vv) + (v_max - vf) + (D - (v_max**2 - vv**2) / 2 - (v_max**2 - vf**2) / 2) / v_max
        parts.append(torch.where(vp > v_max, t_cap, t_free).min(-1).values)
    t = (torch.cat(parts) if parts else flat_d.clone()).reshape(d.shape)
    valid = v**2 / 2 <= d - r + 1e-12
    return torch.where(valid, t, torch.full_like(t, float("nan")))


def lower_bound(states: torch.Tensor, r: float = R_TARGET) -> torch.Tensor:
    """The largest of the reference file's lower bounds on the TTR (s) of goal-frame ``states (..., 4)``.

    ``(rho - r) / v_max``, ``v - r``, ``(|wrap theta| - r) / omega_max`` and, where it applies
    (``v^2/2 <= rho - r``), the ray formula at ``d = rho = sqrt(x^2 + y^2)``.
    """
    x, y, th, v = states.to(torch.float64).unbind(-1)
    rho = torch.sqrt(x**2 + y**2)
    lb = torch.stack([(rho - r) / V_MAX, (v - r) / A_MAX, (wrap_angle(th).abs() - r) / OMEGA_MAX], -1).max(-1).values
    ray = ray_ttr(rho, v, r, n_phi=257)  # errs by < 1e-6 s against n_phi=2001
    lb = torch.where(torch.isnan(ray), lb, torch.maximum(lb, ray))
    return lb.clamp(min=0.0)


def default_reference_path() -> Path:
    """``$NAVINTENT_REFERENCE`` or ``<repo>/../shared/reference/ttr_reference.json``."""
    env = os.environ.get("NAVINTENT_REFERENCE")
    if env:
        return Path(env)
    return _shared_reference_path()


def load_reference(path: str | os.PathLike | None = None) -> dict:
    """The reference file as a dict with tensors ``states (S, 4)``, ``ttr (S,)``,
    ``ray_states (R, 4)``, ``ray_ttr (R,)``.

    Raises:
        FileNotFoundError: with a message saying where the file is expected.
    """
    path = Path(path) if path is not None else default_reference_path()
    if not path.exists():
        raise FileNotFoundError(
            f"TTR reference file not found at {path}; it ships in shared/reference next to the project "
            f"(or set NAVINTENT_REFERENCE)"
        )
    raw = json.loads(path.read_text())
    states = torch.tensor([s["state"] for s in raw["states"]], dtype=torch.float64)
    ttr = torch.tensor([s["ttr"] for s in raw["states"]], dtype=torch.float64)
    rays = raw["closed_forms"]["ray_values"]
    ray_states = torch.tensor([[-r["d"], 0.0, 0.0, r["v"]] for r in rays], dtype=torch.float64)
    ray_t = torch.tensor([r["ttr"] for r in rays], dtype=torch.float64)
    return {"states": states, "ttr": ttr, "ray_states": ray_states, "ray_ttr": ray_t, "raw": raw}


def reference_errors(table, reference: dict | None = None) -> dict:
    """Errors (s) of a table against the reference states, the rays and the rotation case.

    Returns a dict with ``mae``, ``max_abs`` and ``mean_signed`` over the reference states and
    ray values together, ``per_state`` (list), ``rotation_max_abs`` (over 64 headings),
    ``lower_bound_violation`` (largest ``lower_bound - TTR`` over every grid node, s) and
    ``mirror_symmetry_max`` (largest ``|T(x, y, th, v) - T(x, -y, -th, v)|`` over the nodes, s).
    """
    ref = reference or load_reference()
    dtype = table.values.dtype
    with torch.no_grad():
        pts = torch.cat([ref["states"], ref["ray_states"]]).to(dtype)
        truth = torch.cat([ref["ttr"], ref["ray_ttr"]])
        got = table(pts).double()
        err = got - truth
        th = torch.linspace(-math.pi, math.pi, 64, dtype=torch.float64)
        rot = torch.stack([torch.zeros_like(th), torch.zeros_like(th), th, torch.zeros_like(th)], -1)
        rot_err = (table(rot.to(dtype)).double() - pure_rotation_ttr(th)).abs().max()
        s = table.settings
        xs = s.x_axis.nodes()
        nodes = torch.stack(torch.meshgrid(s.theta_axis.nodes(), s.v_axis.nodes(), xs, xs, indexing="ij"), -1)
        nodes = nodes[..., [2, 3, 0, 1]]  # (theta, v, x, y) grid -> (x, y, theta, v) states
        lb_viol = (lower_bound(nodes) - table.values.double()).max()
        j = torch.arange(s.n_theta, device=table.values.device)
        mirrored = table.values.flip(3)[torch.remainder(-j, s.n_theta)]  # (x, y, th, v) -> (x, -y, -th, v)
        sym = (table.values - mirrored).abs().max()
    return {
        "mae": float(err.abs().mean()),
        "max_abs": float(err.abs().max()),
        "mean_signed": float(err.mean()),
        "per_state": [
            {"state": p.tolist(), "reference": float(t), "table": float(g)} for p, t, g in zip(pts.double(), truth, got)
        ],
        "rotation_max_abs": float(rot_err),
        "lower_bound_violation": float(lb_viol),
        "mirror_symmetry_max": float(sym),
    }


def position_ray_ttr(
    d: torch.Tensor, v: torch.Tensor, r: float = R_TARGET, v_max: float = V_MAX, a_max: float = A_MAX
) -> torch.Tensor:
    """TTR (s) to the disc of radius ``r`` from distance ``d`` (m) heading straight at its centre
    with speed ``v`` (m/s, ``0 <= v <= v_max``): accelerate at ``a_max`` up to ``v_max`` over the
    distance ``D = d - r`` (0 inside the disc). ``d`` and ``v`` broadcast; float64."""
    d, v = torch.broadcast_tensors(torch.as_tensor(d, dtype=torch.float64), torch.as_tensor(v, dtype=torch.float64))
    D = (d - r).clamp(min=0.0)
    d_acc = (v_max**2 - v**2) / (2 * a_max)  # distance to reach v_max
    t_short = (torch.sqrt(v**2 + 2 * a_max * D) - v) / a_max
    t_long = (v_max - v) / a_max + (D - d_acc) / v_max
    return torch.where(D <= d_acc, t_short, t_long)


def position_lower_bound(
    states: torch.Tensor, r: float = R_TARGET, v_max: float = V_MAX, a_max: float = A_MAX
) -> torch.Tensor:
    """A lower bound on the pass-through TTR (s) of goal-frame ``states (..., 4)``: the straight run
    (:func:`position_ray_ttr`) at the distance ``rho = sqrt(x^2 + y^2)``, whatever the heading (no
    path to the disc is shorter than ``rho - r``, and no speed profile is faster)."""
    x, y, _, v = states.to(torch.float64).unbind(-1)
    return position_ray_ttr(torch.sqrt(x**2 + y**2), v.clamp(0.0, v_max), r, v_max, a_max)


def position_reference_errors(table, n_rays: int = 64, seed: int = 0) -> dict:
    """Errors (s) of a pass-through table (``settings.target == "position"``) against its closed forms.

    Returns ``mae`` / ``max_abs`` / ``mean_signed`` over ``n_rays`` straight runs (distances and
    speeds drawn inside the grid, heading at the goal, from every bearing), ``lower_bound_violation``
    (largest ``position_lower_bound - TTR`` over the nodes), ``mirror_symmetry_max`` (as
    :func:`reference_errors`) and ``rotation_invariance_max``: the largest change of the TTR when a
    state is rotated about the goal (the disc has no preferred direction), over ``n_rays`` random states.
    """
    s = table.settings
    if s.target != "position":
        raise ValueError(f"position_reference_errors is for pass-through tables, this one has target {s.target!r}")
    dtype = table.values.dtype
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        d = s.target_radius + torch.rand(n_rays, generator=g, dtype=torch.float64) * (0.8 * s.extent - s.target_radius)
        v = torch.rand(n_rays, generator=g, dtype=torch.float64) * s.v_max
        phi = torch.rand(n_rays, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi
        # at bearing phi from the goal, heading back at it
        st = torch.stack([d * torch.cos(phi), d * torch.sin(phi), wrap_angle(phi + math.pi), v], -1)
        truth = position_ray_ttr(d, v, s.target_radius, s.v_max, s.a_max)
        err = table(st.to(dtype)).double() - truth
        xs = s.x_axis.nodes()
        nodes = torch.stack(torch.meshgrid(s.theta_axis.nodes(), s.v_axis.nodes(), xs, xs, indexing="ij"), -1)
        nodes = nodes[..., [2, 3, 0, 1]]
        lb_viol = (position_lower_bound(nodes, s.target_radius, s.v_max, s.a_max) - table.values.double()).max()
        j = torch.arange(s.n_theta, device=table.values.device)
        mirrored = table.values.flip(3)[torch.remainder(-j, s.n_theta)]
        sym = (table.values - mirrored).abs().max()
        # rotation about the goal: (R p, theta + psi, v)
        rad = torch.rand(n_rays, generator=g, dtype=torch.float64) * 0.7 * s.extent
        ang = torch.rand(n_rays, generator=g, dtype=torch.float64) * 2 * math.pi
        th = torch.rand(n_rays, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi
        vv = torch.rand(n_rays, generator=g, dtype=torch.float64) * s.v_max
        psi = torch.rand(n_rays, generator=g, dtype=torch.float64) * 2 * math.pi
        a = torch.stack([rad * torch.cos(ang), rad * torch.sin(ang), th, vv], -1)
        b = torch.stack([rad * torch.cos(ang + psi), rad * torch.sin(ang + psi), wrap_angle(th + psi), vv], -1)
        rot = (table(a.to(dtype)).double() - table(b.to(dtype)).double()).abs().max()
    return {
        "mae": float(err.abs().mean()),
        "max_abs": float(err.abs().max()),
        "mean_signed": float(err.mean()),
        "lower_bound_violation": float(lb_viol),
        "mirror_symmetry_max": float(sym),
        "rotation_invariance_max": float(rot),
        "n_rays": n_rays,
    }
