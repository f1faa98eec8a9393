"""The TTR-based action value ``Q(z, u; g, gamma)`` and the goal-frame transform.

``Q(z, u; g, gamma) = -h (1 - gamma^(K+1)) / (1 - gamma)`` with
``K = TTR(f(z, u) in g's frame) / h``: the discounted sum of ``-h`` per step
until arrival (``-h (K + 1)`` for ``gamma = 1``). ``gamma`` is farsightedness.
"""

from __future__ import annotations

import torch

from .dynamics import DEFAULT_H, V_MAX, check_states, default_controls, product_axes, step, wrap_angle
from .ttr import TTRTable

__all__ = ["to_goal_frame", "from_goal_frame", "discounted_cost", "QFunction"]


def to_goal_frame(states: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """Express states in the frame of goal poses.

    Args:
        states: ``(..., 4)`` world-frame ``(x [m], y [m], theta [rad], v [m/s])``.
        goals: ``(..., 3)`` goal poses ``(x_g [m], y_g [m], theta_g [rad])``;
            leading dimensions broadcast against ``states``.

    Returns:
        ``(..., 4)``: ``R(-theta_g) (x - x_g, y - y_g)``, ``wrap(theta - theta_g)``, ``v``.
    """
    check_states(states, "states", 4)
    check_states(goals, "goals", 3)
    x, y, th, v = states.unbind(-1)
    gx, gy, gth = goals.unbind(-1)
    dx, dy = x - gx, y - gy
    c, s = torch.cos(gth), torch.sin(gth)
    lx = c * dx + s * dy
    ly = -s * dx + c * dy
    return torch.stack(torch.broadcast_tensors(lx, ly, wrap_angle(th - gth), v), -1)


def from_goal_frame(states: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`to_goal_frame`.

    Args:
        states: ``(..., 4)`` goal-frame ``(x [m], y [m], theta [rad], v [m/s])``.
        goals: ``(..., 3)`` goal poses ``(x_g [m], y_g [m], theta_g [rad])``, broadcast.

    Returns:
        ``(..., 4)`` world-frame states: ``(x_g, y_g) + R(theta_g) (x, y)``, ``wrap(theta + theta_g)``, ``v``.
    """
    check_states(states, "states", 4)
    check_states(goals, "goals", 3)
    x, y, th, v = states.unbind(-1)
    gx, gy, gth = goals.unbind(-1)
    c, s = torch.cos(gth), torch.sin(gth)
    wx = gx + c * x - s * y
    wy = gy + s * x + c * y
    return torch.stack(torch.broadcast_tensors(wx, wy, wrap_angle(th + gth), v), -1)


def discounted_cost(ttr: torch.Tensor, gamma: torch.Tensor | float, h: float = DEFAULT_H) -> torch.Tensor:
    """``-h (1 - gamma^(K+1)) / (1 - gamma)`` with ``K = ttr / h``; broadcasts ``ttr`` (s) and ``gamma``.

    Stable for ``gamma`` near 1 (``-h (K + 1)`` at ``gamma = 1``). ``gamma`` must lie in (0, 1].
    """
    gamma = torch.as_tensor(gamma, dtype=ttr.dtype, device=ttr.device)
    if ((gamma <= 0) | (gamma > 1)).any():
        raise ValueError("gamma must lie in (0, 1]")
    k1 = ttr / h + 1.0
    lg = torch.log(gamma)
    one = gamma >= 1.0
    safe_lg = torch.where(one, torch.full_like(lg, -1.0), lg)
    disc = -h * (-torch.expm1(k1 * safe_lg)) / (-torch.expm1(safe_lg))
    return torch.where(one, -h * k1, disc)


class QFunction(torch.nn.Module):
    """``Q(z, u; g, gamma)`` for a discrete control set, from a TTR table.

    Args:
        table: the :class:`~navintent_torch.model.ttr.TTRTable` (goal at the origin).
        controls: ``(U, 2)`` controls ``(omega [rad/s], a [m/s^2])``; default the 35 of the thesis.
        h: time step (s) of the discrete model.
    """

    def __init__(self, table: TTRTable, controls: torch.Tensor | None = None, h: float = DEFAULT_H):
        super().__init__()
        if controls is None:
            controls = default_controls(dtype=table.values.dtype)
        check_states(controls, "controls", 2)
        if controls.dim() != 2:
            raise ValueError(f"controls must have shape (U, 2), got {tuple(controls.shape)}")
        self.table = table
        self.h = float(h)
        self.register_buffer("controls", controls.to(table.values.dtype))
        # a product set (omega-major) lets the look-up work per turn rate and per
        # acceleration instead of per control (7 + 5 instead of 35 for the default set)
        axes = product_axes(self.controls)
        self._product = axes is not None
        if axes is not None:
            self.register_buffer("_omegas", axes[0], persistent=False)
            self.register_buffer("_accels", axes[1], persistent=False)

    @property
    def num_controls(self) -> int:
        return self.controls.shape[0]

    def next_states(self, states: torch.Tensor) -> torch.Tensor:
        """``(..., 4)`` states -> ``(..., U, 4)`` successors under every control."""
        return step(states.unsqueeze(-2), self.controls, self.h)

    def ttr_next(self, states: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        """TTR (s) after each control, in each goal's frame.

        Args:
            states: ``(..., 4)`` world-frame states.
            goals: ``(..., 3)`` goal poses, broadcast against ``states``.

        Returns:
            ``(..., U)`` TTR of ``f(z, u)`` relative to the goal: the same numbers as
            ``table(to_goal_frame(next_states(states), goals.unsqueeze(-2)))``.

        The state is moved into each goal's frame once and stepped there: the
        Euler step commutes with rigid motions, and its position update does
        not depend on the control, so the successors of one state in one goal's
        frame share one position (``x + h v cos(theta - theta_g)``, ...) and
        differ only in heading and speed. The table does the position part of
        the lookup once per (state, goal), not once per control, and the speed
        part once per state, not once per goal; for a product control set the
        heading part is done once per turn rate and the speed part once per
        acceleration.
        """
        check_states(states, "states", 4)
        check_states(goals, "goals", 3)
        h = self.h
        x, y, th, v = states.unbind(-1)
        gx, gy, gth = goals.unbind(-1)
        dx, dy = x - gx, y - gy
        c, s = torch.cos(gth), torch.sin(gth)
        lth = th - gth
        hv = h * v
        lx = c * dx + s * dy + hv * torch.cos(lth)
        ly = c * dy - s * dx + hv * torch.sin(lth)
        return self._ttr_successors(lx, ly, lth, v)

    def ttr_next_local(self, states: torch.Tensor) -> torch.Tensor:
        """TTR (s) after each control, from states already in the goal's frame.

        Args:
            states: ``(..., 4)`` goal-frame states (goal pose at the origin).

        Returns:
            ``(..., U)`` TTR of ``f(z, u)``: the numbers of :meth:`ttr_next` for the
            world-frame state and goal whose relative pose this is.
        """
        check_states(states, "states", 4)
        x, y, th, v = states.unbind(-1)
        hv = self.h * v
        return self._ttr_successors(x + hv * torch.cos(th), y + hv * torch.sin(th), th, v)

    def _ttr_successors(self, lx, ly, lth, v):
        """TTR of the successors at goal-frame position ``(lx, ly) (...)`` (after the step, shared by
        every control), from heading ``lth`` and speed ``v`` (before the step): ``(..., U)``."""
        h = self.h
        if self._product:
            nth = lth.unsqueeze(-1) + h * self._omegas  # (..., Nw), unwrapped: the table wraps headings
            nv = (v.unsqueeze(-1) + h * self._accels).clamp(0.0, V_MAX)  # (..., Na)
            return self.table.lookup_product(lx, ly, nth, nv).flatten(-2)  # omega-major, the controls' order
        w, a = self.controls.unbind(-1)  # (U,)
        nth = lth.unsqueeze(-1) + h * w  # unwrapped: the table wraps headings
        nv = (v.unsqueeze(-1) + h * a).clamp(0.0, V_MAX)
        return self.table.lookup(
            lx.unsqueeze(-1), ly.unsqueeze(-1), nth, nv, speed_in_range=self.table.settings.v_max >= V_MAX
        )

    def forward(self, states: torch.Tensor, goals: torch.Tensor, gamma: torch.Tensor | float) -> torch.Tensor:
        """``Q`` (s, negative) of every control.

        Args:
            states: ``(..., 4)`` world-frame states.
            goals: ``(..., 3)`` goal poses, broadcast against ``states``.
            gamma: discount, a float or a tensor broadcast against ``(...)``.

        Returns:
            ``(..., U)`` action values.
        """
        ttr = self.ttr_next(states, goals)
        gamma = torch.as_tensor(gamma, dtype=ttr.dtype, device=ttr.device)
        return discounted_cost(ttr, gamma.unsqueeze(-1) if gamma.dim() else gamma, self.h)
