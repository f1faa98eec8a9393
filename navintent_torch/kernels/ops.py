"""The fused kernels' operations on plain tensors: the successor look-up and the filter's Bayes step.

These functions know nothing of the model's classes: they take the TTR values as a contiguous
``(N, N, J, L)`` tensor in x-y-major order (:meth:`~navintent_torch.model.ttr.TTRTable.xy_major`)
and the table's geometry as a :class:`TableGeometry`. Deciding *whether* a kernel computes a
given table's or policy's numbers is the caller's job (:meth:`TTRTable.lookup_product
<navintent_torch.model.ttr.TTRTable.lookup_product>` and
:mod:`navintent_torch.inference.fused_step`), as are the input checks.

* :func:`successor_lookup`: the TTR of the successors of many states under a product control set
  (one goal-frame position per state, shared by every control, headings per turn rate, speeds
  per acceleration). With ``grid_sample`` that is about 40 tensor operations around one
  trilinear sample per control; the kernel does the same arithmetic (warped position and speed
  coordinates, periodic heading, conservative continuation outside the grid, the target ball)
  in one loop per state.
* :func:`filter_terms`: per trajectory, the goal frames, the successor look-ups, the advantages
  ``A = Q - max Q`` per discount, ``exp(beta A)`` per optimality, the normalizers, the
  log-likelihood of the observed control, the posterior, the predictive control distribution
  and the goal marginal's ESS, in one pass over each trajectory with the exponentials
  vectorized (SIMD), so that the ``(B, G, Nb, Ng, U)`` terms never go to memory.

Both run in parallel over states or trajectories on torch's threads (chunks handed out one at a
time). The look-up computes in double precision; the Bayes step in the tensors' dtype, with an
``expm1`` free of cancellation for the advantages.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .build import load_kernel

__all__ = ["TableGeometry", "successor_lookup", "filter_terms", "pf_step"]


class TableGeometry(NamedTuple):
    """A TTR table's geometry as the kernels take it."""

    extent: float
    """half-width of the x-y box (m)"""
    xy_warp: float
    """warp of the position axes"""
    v_max: float
    """top speed of the speed axis (m/s)"""
    v_warp: float
    """warp of the speed axis"""
    a_max: float
    """acceleration bound of the continuation above ``v_max`` (m/s^2)"""
    target_radius: float
    """radius of the target ball (or disc)"""
    target_kind: float = 0.0
    """0: the goal pose at rest (ball in (x, y, theta, v)); 1: the goal position (disc in (x, y))"""


def _kernel():
    kernel = load_kernel()
    if kernel is None:
        raise RuntimeError("the fused kernels are not available (see navintent_torch.kernels.build)")
    return kernel


def successor_lookup(
    values_xy: torch.Tensor,
    x: torch.Tensor,
    y: torch.Tensor,
    theta: torch.Tensor,
    v: torch.Tensor,
    geometry: TableGeometry,
) -> torch.Tensor:
    """TTR (s) of the successors of states under a product control set.

    Args:
        values_xy: ``(N, N, J, L)`` contiguous TTR values (x, y, heading, speed), float32/float64, CPU.
        x, y: ``(...)`` goal-frame positions (m), one per state.
        theta: ``(..., Nw)`` goal-frame headings (rad), any real value.
        v: ``(..., Na)`` speeds (m/s).
        geometry: the table's :class:`TableGeometry`.

    Returns:
        ``(..., Nw, Na)`` TTR (s) in the values' dtype.
    """
    dt = values_xy.dtype
    lead = torch.broadcast_shapes(x.shape, y.shape, theta.shape[:-1], v.shape[:-1])
    nw, na = theta.shape[-1], v.shape[-1]
    px = x.to(dt).expand(lead).reshape(-1).contiguous()
    py = y.to(dt).expand(lead).reshape(-1).contiguous()
    th = theta.to(dt).expand(lead + (nw,)).reshape(-1, nw).contiguous()
    vv = v.to(dt).expand(lead + (na,)).reshape(-1, na).contiguous()
    out = _kernel().successor_lookup(values_xy, px, py, th, vv, *map(float, geometry))
    return out.reshape(lead + (nw, na))


def filter_terms(
    values_xy: torch.Tensor,
    geometry: TableGeometry,
    states: torch.Tensor,
    goals: torch.Tensor,
    omegas: torch.Tensor,
    accels: torch.Tensor,
    betas: torch.Tensor,
    gammas: torch.Tensor,
    log_w: torch.Tensor,
    idx: torch.Tensor,
    log_wc: torch.Tensor,
    h: float,
    v_max: float,
    log_prior: torch.Tensor | None = None,
):
    """The Bayes step of one filter update in one fused pass.

    Args:
        values_xy, geometry: the TTR table (see :func:`successor_lookup`).
        states: ``(B, 4)`` world-frame states (m, m, rad, m/s), finite, in the values' dtype.
        goals: ``(B, G, 3)`` goal poses (m, m, rad), finite, same dtype.
        omegas: ``(Nw,)`` turn rates (rad/s) and ``accels (Na,)`` accelerations (m/s^2) of the
            product control set (omega-major), float64.
        betas: ``(Nb,)`` optimalities (>= 0) and ``gammas (Ng,)`` discounts in (0, 1], float64.
        log_w: ``(B, G, Nb, Ng)`` log-weights of the belief before the update, same dtype.
        idx: ``(B, C)`` int64 indices of the observed control's grid corners; ``log_wc (B, C)``
            their log-weights (the control's likelihood is ``sum_c w_c P(u_c | hypothesis)``).
        h: the time step (s); v_max: the dynamics' speed bound (m/s).
        log_prior: optional ``(B, U)`` habit-prior rows ``log p0(u)`` (normalized, floored; see
            :mod:`navintent_torch.model.habit`), same dtype: the policy is then
            ``p0(u) exp(beta A) / Z``.

    Returns:
        ``(log_w_post, pbar, ess)``: ``log_w_post (B, G, Nb, Ng)`` the posterior log-weights
        (normalized per trajectory), ``pbar (B, U)`` the predictive control distribution before the
        update, ``sum_hypotheses exp(log_w) P(u | hypothesis)``, and ``ess (B,)`` the effective
        sample size ``1 / sum_g m_g^2`` of the posterior's goal marginal ``m``.
    """
    return _kernel().filter_terms(
        values_xy,
        states.contiguous(),
        goals.contiguous(),
        torch.cos(goals[..., 2]).contiguous(),
        torch.sin(goals[..., 2]).contiguous(),
        omegas.contiguous(),
        accels.contiguous(),
        gammas.contiguous(),
        betas.contiguous(),
        log_w.contiguous(),
        idx.to(torch.int64).contiguous(),
        log_wc.contiguous(),
        log_w.new_empty(0) if log_prior is None else log_prior.to(log_w.dtype).contiguous(),
        float(h),
        float(v_max),
        *map(float, geometry),
    )


def pf_step(
    values_xy: torch.Tensor,
    geometry: TableGeometry,
    z: torch.Tensor,
    gammas: torch.Tensor,
    betas: torch.Tensor,
    omegas: torch.Tensor,
    accels: torch.Tensor,
    draws: torch.Tensor,
    h: float,
    v_max: float,
    jitter: torch.Tensor | None = None,
    lp_rows: torch.Tensor | None = None,
    table: torch.Tensor | None = None,
    edges: torch.Tensor | None = None,
    prev: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One step of the particle forecast for ``P`` particles in their goals' frames.

    Per particle: the TTR of its successors under the product control set, the advantages ``A``
    for its discount, ``w_u = p0(u) exp(beta A_u)``, the control drawn by inversion of ``draws``
    (as ``predict_pf``'s tensor path: the control ``u`` with ``cdf(u-1) <= d sum(w) < cdf(u)``) and
    the Euler step under it (plus ``jitter``).

    Args:
        values_xy, geometry: the TTR table (see :func:`successor_lookup`).
        z: ``(P, 4)`` goal-frame states (m, m, rad, m/s), the values' dtype.
        gammas, betas: ``(P,)`` float64 discount and optimality of each particle's hypothesis.
        omegas, accels: ``(Nw,)``, ``(Na,)`` float64 axes of the control grid (rad/s, m/s^2).
        draws: ``(P,)`` uniforms in ``[0, 1)``.
        h: step (s); v_max: the dynamics' speed bound (m/s).
        jitter: optional ``(P, 2)`` added to the drawn control (rad/s, m/s^2).
        lp_rows: optional ``(P, U)`` habit-prior rows ``log p0(u)``; else, with ``table``
            ``(S, C, U)`` float64 log-probabilities, ``edges (S-1,)`` float64 speed bin edges (m/s)
            and ``prev (P,)`` int64 previous controls (``-1`` for none), the row of the particle's
            speed bin and previous control; else no prior.

    Returns:
        ``(z_next (P, 4), u (P,))``: the stepped states (heading wrapped to ``[-pi, pi)``, speed in
        ``[0, v_max]``) and the drawn control indices (int64).
    """
    e = z.new_empty(0)
    out = _kernel().pf_step(
        values_xy,
        z.contiguous(),
        gammas.to(torch.float64).contiguous(),
        betas.to(torch.float64).contiguous(),
        omegas.to(torch.float64).contiguous(),
        accels.to(torch.float64).contiguous(),
        draws.to(z.dtype).contiguous(),
        e if jitter is None else jitter.to(z.dtype).contiguous(),
        e if lp_rows is None else lp_rows.to(z.dtype).contiguous(),
        z.new_empty(0, dtype=torch.float64) if table is None else table.to(torch.float64).contiguous(),
        z.new_empty(0, dtype=torch.float64) if edges is None else edges.to(torch.float64).contiguous(),
        z.new_empty(0, dtype=torch.int64) if prev is None else prev.to(torch.int64).contiguous(),
        float(h),
        float(v_max),
        *map(float, geometry),
    )
    return out[0], out[1]
