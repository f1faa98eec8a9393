"""WA-CA: confidence-aware occupancy prediction on a 2D grid (a reimplementation from the papers).

After Fisac, Bajcsy, Herbert, Fridovich-Keil, Wang, Tomlin and Dragan,
"Probabilistically safe robot planning with confidence-based human
predictions" (RSS 2018) and Fridovich-Keil, Bajcsy, Fisac et al.,
"Confidence-aware motion prediction for real-time collision avoidance" (IJRR
2019). Written from the papers' equations; no code of theirs is used.

Model
    The person is a point ``s`` in the plane moving at a constant nominal
    speed; each step of ``h`` s they take one of ``A = n_headings + 1``
    actions: action 0 is *stay* (``Delta = 0``) and action ``1 + j`` moves by
    ``Delta_j = L (cos phi_j, sin phi_j)``, ``phi_j = 2 pi j / n_headings``,
    ``L = speed h`` (m). With a goal ``g`` the action value (m) is::

        Q(s, a; g) = -c_a - ||s + Delta_a - g||

    the cost of the step plus a straight-line cost to go. For a ring action
    ``c_a = ||Delta_a|| = L`` (the papers' ``-||u||``). For *stay* the papers'
    formula would give ``c = 0`` and make staying exactly as good as walking
    straight to the goal (``-||s - g||`` either way); we charge it ``stay_cost``
    (default ``L``: staying spends a step of time like any other action), so
    that far from the goal the confident person walks and at the goal stays.
    ``stay_cost=0`` gives the literal formula.

    Boltzmann policy ``P(a | s; beta, g) ∝ exp(beta Q(s, a; g))`` with ``beta``
    an *inverse temperature*: we multiply by ``beta`` (large ``beta`` =
    confident, ``beta -> 0`` = uniform over actions), the convention of the
    papers' equations, where the public code divides by it instead.

Belief
    A joint belief over (goal ``k`` of the known set, ``beta`` of ``betas``),
    ``(B, K, Nb)`` log-probabilities, uniform at the start and updated by Bayes'
    rule from every observed step ``positions_prev -> positions_now`` (``h`` s
    apart). The observed action: *stay* if the displacement is shorter than
    ``stay_threshold * L`` (default half a nominal step); otherwise its heading
    ``phi`` lies between two ring headings ``phi_j <= phi < phi_{j+1}`` and,
    with ``interpolate=True`` (default), the likelihood interpolates linearly in
    angle, ``(1 - lam) P(a_j) + lam P(a_{j+1})`` with ``lam = (phi - phi_j) /
    (2 pi / n)`` (a proper likelihood: the observed heading is the chosen ring
    heading blurred by a triangular kernel one ring spacing wide); with
    ``interpolate=False`` the nearest ring action is taken. The policy of the
    update is evaluated at the exact (continuous) ``positions_prev``.

Prediction
    The belief is frozen over the horizon (the papers' prediction: each
    hypothesis keeps its goal and ``beta``): for every hypothesis the occupancy
    is propagated on a grid of ``cell``-sized cells, from each cell the mass of
    action ``a`` moving to ``centre + Delta_a``, split *bilinearly* over the
    four cells around that point (bilinear splitting keeps the expected
    displacement of every step exact, whereas the nearest cell would distort
    the speed by up to half a cell per step); the policy of a cell is the one
    at its centre. The initial position is split bilinearly too, so the
    predicted mean is exact for a deterministic walker. The per-hypothesis
    occupancies are then mixed with the belief weights. The window around each
    person is ``2 n_half + 1`` cells wide with ``n_half = 1 + k_max R`` (``R`` the
    largest per-step cell offset), which provably holds all the mass: the
    occupancy sums to 1 at every step. Occupancies are propagated in
    probability space (a linear Markov operator on a normalized distribution:
    no overflow; masses below the dtype's smallest normal number underflow to 0,
    which the metrics' floors handle) and returned as log-probabilities.

Output grid
    :class:`~navintent_torch.inference.predictions.GridPrediction` holds one pair of
    axes for the whole batch, so the ``B`` windows (cells aligned to the global
    lattice of cell centres ``i * cell``) are placed in their union bounding box
    (cells outside a person's window have probability 0). Its memory is
    ``B x H x W``: predict people who are near each other together, or in
    chunks.

Cost of one :meth:`WACA.predict`: about ``B K Nb (n_headings + 1) (2 n_half + 1)^2``
floats of memory (the policy at every cell) and about four times that many
multiply-adds per step.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from ..inference.predictions import GridPrediction
from ..model.dynamics import DEFAULT_H, check_states

__all__ = ["WACA", "DEFAULT_BETAS", "DEFAULT_SPEED", "DEFAULT_CELL"]

DEFAULT_BETAS = (0.1, 0.3, 1.0, 3.0, 10.0)
"""Default inverse temperatures (1/m) of the belief."""
DEFAULT_SPEED = 1.2
"""Default nominal walking speed (m/s), used when none is fitted."""
DEFAULT_CELL = 0.2
"""Default grid cell size (m)."""

_FRAC_TOL = 1e-9


def _is_int(k) -> bool:
    """True for a Python int (not bool) or an integral float."""
    if isinstance(k, bool):
        return False
    return isinstance(k, numbers.Integral) or (isinstance(k, float) and k.is_integer())


class WACA:
    """Confidence-aware grid predictor (module docstring for the model).

    Args:
        goals: ``(K, 2)`` known goal positions (m), world frame; take them from
            training data only (:meth:`fit_goals`).
        speed: nominal walking speed (m/s), e.g. :meth:`fit_speed` on training data.
        betas: inverse temperatures (1/m), positive.
        h: time step (s) of one action (and of the observed steps).
        cell: grid cell size (m).
        n_headings: number of ring headings (>= 3).
        stay_cost: cost (m) of the stay action; ``None`` for one nominal step ``speed h``.
        stay_threshold: an observed step shorter than this fraction of ``speed h`` is a stay.
        interpolate: interpolate the observation likelihood between the two
            neighbouring ring headings (else: nearest ring heading).
    """

    def __init__(
        self,
        goals: torch.Tensor,
        speed: float = DEFAULT_SPEED,
        betas: Sequence[float] = DEFAULT_BETAS,
        h: float = DEFAULT_H,
        cell: float = DEFAULT_CELL,
        n_headings: int = 16,
        stay_cost: float | None = None,
        stay_threshold: float = 0.5,
        interpolate: bool = True,
    ):
        if not isinstance(goals, torch.Tensor):
            goals = torch.as_tensor(goals, dtype=torch.get_default_dtype())
        check_states(goals, "goals", 2)
        if goals.dim() != 2 or goals.shape[0] < 1:
            raise ValueError(f"goals must be (K, 2) with K >= 1, got {tuple(goals.shape)}")
        if not (speed > 0 and h > 0 and cell > 0):
            raise ValueError(f"speed, h and cell must be positive, got {speed}, {h}, {cell}")
        betas = tuple(float(b) for b in betas)
        if not betas or any(not (b > 0 and math.isfinite(b)) for b in betas):
            raise ValueError(f"betas must be a non-empty list of positive numbers, got {betas}")
        if isinstance(n_headings, bool) or int(n_headings) != n_headings or n_headings < 3:
            raise ValueError(f"n_headings must be an integer >= 3, got {n_headings}")
        if not 0 <= stay_threshold < 1:
            raise ValueError(f"stay_threshold must lie in [0, 1), got {stay_threshold}")
        self.goals = goals
        self.speed = float(speed)
        self.betas = betas
        self.h = float(h)
        self.cell = float(cell)
        self.n_headings = int(n_headings)
        self.step_length = self.speed * self.h
        self.stay_cost = self.step_length if stay_cost is None else float(stay_cost)
        if self.stay_cost < 0:
            raise ValueError(f"stay_cost must be >= 0, got {stay_cost}")
        self.stay_threshold = float(stay_threshold)
        self.interpolate = bool(interpolate)
        self.transitions, self.kernel_radius = self._build_kernel()

    # ------------------------------------------------------------------ model pieces

    @property
    def n_actions(self) -> int:
        return self.n_headings + 1

    def actions(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """``(A, 2)`` displacements (m) of the actions: row 0 stay, row ``1 + j`` heading ``2 pi j / n``."""
        phi = torch.arange(self.n_headings, dtype=torch.float64) * (2.0 * math.pi / self.n_headings)
        ring = self.step_length * torch.stack([torch.cos(phi), torch.sin(phi)], -1)
        return torch.cat([torch.zeros(1, 2, dtype=torch.float64), ring]).to(dtype=dtype, device=device)

    def action_costs(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """``(A,)`` step costs ``c_a`` (m): ``stay_cost`` then ``speed h`` for every ring action."""
        c = torch.full((self.n_actions,), self.step_length, dtype=dtype, device=device)
        c[0] = self.stay_cost
        return c

    def _build_kernel(self):
        """Bilinear transition weights: a tuple of ``(action, dx_cells, dy_cells, weight)`` and the radius ``R`` (cells).

        Action ``a`` from a cell centre moves its mass to the four cells around
        ``centre + Delta_a``; ``R`` is the largest cell offset of positive weight.
        """
        d = self.actions() / self.cell  # (A, 2) in cells
        corners = []
        for a in range(self.n_actions):  # setup only
            parts = []
            for ax in range(2):
                u = float(d[a, ax])
                f = math.floor(u)
                lam = u - f
                if lam < _FRAC_TOL:
                    parts.append([(f, 1.0)])
                elif lam > 1.0 - _FRAC_TOL:
                    parts.append([(f + 1, 1.0)])
                else:
                    parts.append([(f, 1.0 - lam), (f + 1, lam)])
            for ox, wx in parts[0]:
                for oy, wy in parts[1]:
                    corners.append((a, ox, oy, wx * wy))
        R = max(max(abs(ox), abs(oy)) for _, ox, oy, _ in corners)
        return tuple(corners), R

    def _goals(self, like: torch.Tensor) -> torch.Tensor:
        return self.goals.to(dtype=like.dtype, device=like.device)

    def _betas(self, like: torch.Tensor) -> torch.Tensor:
        return torch.tensor(self.betas, dtype=like.dtype, device=like.device)

    def q_values(self, positions: torch.Tensor) -> torch.Tensor:
        """Action values ``Q(s, a; g)`` (m).

        Args:
            positions: ``(..., 2)`` positions ``s`` (m).

        Returns:
            ``(..., K, A)`` values for every known goal and action.
        """
        check_states(positions, "positions", 2)
        g = self._goals(positions)
        delta = self.actions(positions.dtype, positions.device)
        nxt = positions[..., None, None, :] + delta - g[:, None, :]  # (..., K, A, 2)
        return -self.action_costs(positions.dtype, positions.device) - torch.linalg.vector_norm(nxt, dim=-1)

    def log_policy(self, positions: torch.Tensor) -> torch.Tensor:
        """``log P(a | s; beta, g)``: ``(..., K, Nb, A)`` for ``positions (..., 2)`` (m)."""
        q = self.q_values(positions)
        return torch.log_softmax(self._betas(q)[:, None] * q[..., None, :], -1)

    # ------------------------------------------------------------------ belief

    def init_belief(self, B: int, dtype: torch.dtype | None = None, device=None) -> torch.Tensor:
        """Uniform prior: ``(B, K, Nb)`` log-probabilities ``-log(K Nb)`` (dtype/device of ``goals`` by default)."""
        if isinstance(B, bool) or int(B) != B or B < 1:
            raise ValueError(f"B must be a positive integer, got {B!r}")
        dtype = self.goals.dtype if dtype is None else dtype
        device = self.goals.device if device is None else device
        K, Nb = self.goals.shape[0], len(self.betas)
        return torch.full((int(B), K, Nb), -math.log(K * Nb), dtype=dtype, device=device)

    def _check_belief(self, log_belief: torch.Tensor) -> int:
        K, Nb = self.goals.shape[0], len(self.betas)
        if not isinstance(log_belief, torch.Tensor) or log_belief.dim() != 3 or tuple(log_belief.shape[1:]) != (K, Nb):
            raise ValueError(
                f"log_belief must be (B, {K}, {Nb}) (batch, goals, betas), got "
                f"{tuple(log_belief.shape) if isinstance(log_belief, torch.Tensor) else log_belief!r}"
            )
        if torch.isnan(log_belief).any() or (log_belief == math.inf).any():
            raise ValueError("log_belief contains NaN or +inf")
        tot = torch.logsumexp(log_belief.flatten(1), -1)
        if not torch.allclose(tot, torch.zeros_like(tot), atol=1e-4):
            raise ValueError("log_belief must be normalized (logsumexp over goals and betas = 0)")
        return log_belief.shape[0]

    def observation_log_likelihood(self, positions_prev: torch.Tensor, positions_now: torch.Tensor) -> torch.Tensor:
        """``log P(observed step | s; g, beta)`` for one step of ``h`` s.

        Args:
            positions_prev: ``(B, 2)`` positions (m) at the start of the step.
            positions_now: ``(B, 2)`` positions (m) ``h`` s later.

        Returns:
            ``(B, K, Nb)`` log-likelihoods (module docstring: stay threshold and
            angular interpolation).
        """
        for t, n in ((positions_prev, "positions_prev"), (positions_now, "positions_now")):
            check_states(t, n, 2)
            if t.dim() != 2:
                raise ValueError(f"{n} must be (B, 2), got {tuple(t.shape)}")
        if positions_prev.shape != positions_now.shape:
            raise ValueError(
                f"positions_prev {tuple(positions_prev.shape)} and positions_now "
                f"{tuple(positions_now.shape)} differ in shape"
            )
        logpi = self.log_policy(positions_prev)  # (B, K, Nb, A)
        d = positions_now - positions_prev
        n = self.n_headings
        u = torch.remainder(torch.atan2(d[:, 1], d[:, 0]), 2.0 * math.pi) * (n / (2.0 * math.pi))
        if self.interpolate:
            j0 = torch.floor(u)
            lam = (u - j0).clamp(0.0, 1.0)
            j0 = j0.long() % n
            j1 = (j0 + 1) % n
        else:
            j0 = torch.round(u).long() % n
            j1 = j0
            lam = torch.zeros_like(u)
        stay = torch.linalg.vector_norm(d, dim=-1) < self.stay_threshold * self.step_length
        B, K, Nb, A = logpi.shape

        def pick(idx):
            return logpi.gather(-1, idx.view(B, 1, 1, 1).expand(B, K, Nb, 1))[..., 0]

        l0, l1 = pick(1 + j0), pick(1 + j1)
        w0, w1 = torch.log1p(-lam), torch.log(lam)
        ring = torch.logaddexp(l0 + w0.view(B, 1, 1), l1 + w1.view(B, 1, 1))
        return torch.where(stay.view(B, 1, 1), logpi[..., 0], ring)

    def update(
        self,
        log_belief: torch.Tensor,
        positions_prev: torch.Tensor,
        positions_now: torch.Tensor,
        valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Bayes' rule for one observed step.

        Args:
            log_belief: ``(B, K, Nb)`` normalized log-probabilities over (goal, beta).
            positions_prev: ``(B, 2)`` positions (m) at the start of the step.
            positions_now: ``(B, 2)`` positions (m) ``h`` s later.
            valid: optional ``(B,)`` bool; where False the belief is returned unchanged.

        Returns:
            ``(B, K, Nb)`` normalized posterior log-probabilities.
        """
        B = self._check_belief(log_belief)
        if positions_prev.dim() != 2 or positions_prev.shape[0] != B:
            raise ValueError(f"positions_prev must be (B, 2) with B = {B}, got {tuple(positions_prev.shape)}")
        ll = self.observation_log_likelihood(positions_prev, positions_now).to(log_belief)
        post = log_belief + ll
        post = post - torch.logsumexp(post.flatten(1), -1)[:, None, None]
        if valid is not None:
            if valid.dtype != torch.bool or tuple(valid.shape) != (B,):
                raise ValueError(f"valid must be a (B,) bool tensor, got {valid.dtype} {tuple(valid.shape)}")
            post = torch.where(valid.view(B, 1, 1), post, log_belief)
        return post

    # ------------------------------------------------------------------ prediction

    def predict(
        self, log_belief: torch.Tensor, positions: torch.Tensor, k_steps: int | Sequence[int], progress: bool = False
    ):
        """Occupancy ``k`` steps (of ``h`` s) ahead, the belief frozen over the horizon.

        Args:
            log_belief: ``(B, K, Nb)`` normalized log-probabilities over (goal, beta).
            positions: ``(B, 2)`` current positions (m).
            k_steps: a horizon ``k >= 1`` or a list of horizons.
            progress: show a tqdm bar over the steps.

        Returns:
            A :class:`GridPrediction` (``log_p (B, H, W)``, cell centres ``x
            (H,)``, ``y (W,)`` at multiples of ``cell``) for an int ``k_steps``;
            a dict ``{k: GridPrediction}`` (all on the same grid) for a list.
            Dtype and device of ``positions``.
        """
        B = self._check_belief(log_belief)
        check_states(positions, "positions", 2)
        if positions.dim() != 2 or positions.shape[0] != B:
            raise ValueError(f"positions must be (B, 2) with B = {B}, got {tuple(positions.shape)}")
        as_dict = not _is_int(k_steps)
        raw = list(k_steps) if as_dict and isinstance(k_steps, (list, tuple, range)) else [k_steps]
        if not raw or any(not _is_int(k) or k < 1 for k in raw):
            raise ValueError(f"k_steps must be an integer >= 1 or a non-empty list of them, got {k_steps!r}")
        ks = sorted(set(int(k) for k in raw))
        dtype, device = positions.dtype, positions.device
        log_belief = log_belief.to(dtype)
        K, Nb, A = self.goals.shape[0], len(self.betas), self.n_actions
        R, c = self.kernel_radius, self.cell
        n_half = 1 + ks[-1] * R
        Hn = 2 * n_half + 1
        # window origins on the global lattice of cell centres i * cell
        centre = torch.round(positions / c).long()  # (B, 2)
        origin = centre - n_half
        ar = torch.arange(Hn, device=device)
        xs = (origin[:, 0:1] + ar).to(dtype) * c  # (B, Hn) cell-centre x
        ys = (origin[:, 1:2] + ar).to(dtype) * c
        # policy at every cell centre: (B, K, Nb, A, Hn, Hn)
        g = self._goals(positions)
        delta = self.actions(dtype, device)
        dx = xs[:, None, None, :] + delta[None, None, :, 0, None] - g[None, :, None, 0, None]  # (B, K, A, Hn)
        dy = ys[:, None, None, :] + delta[None, None, :, 1, None] - g[None, :, None, 1, None]
        q = -self.action_costs(dtype, device)[:, None, None] - torch.sqrt(
            dx[..., :, None] ** 2 + dy[..., None, :] ** 2
        )  # (B, K, A, Hn, Hn)
        beta = self._betas(positions).view(1, 1, Nb, 1, 1, 1)
        pi = torch.softmax(beta * q[:, :, None], dim=3)  # (B, K, Nb, A, Hn, Hn)
        del q, dx, dy
        # initial occupancy: the exact position split bilinearly
        u = positions / c - origin.to(dtype)  # (B, 2), in [n_half - 0.5, n_half + 0.5]
        f = torch.floor(u)
        lam = u - f
        f = f.long()
        occ = torch.zeros(B, Hn * Hn, dtype=dtype, device=device)
        for ox in (0, 1):  # four corners
            for oy in (0, 1):
                wx = lam[:, 0] if ox else 1 - lam[:, 0]
                wy = lam[:, 1] if oy else 1 - lam[:, 1]
                idx = (f[:, 0] + ox) * Hn + (f[:, 1] + oy)
                occ.scatter_add_(1, idx[:, None], (wx * wy)[:, None])
        occ = occ.view(B, 1, 1, Hn, Hn).expand(B, K, Nb, Hn, Hn).reshape(B * K * Nb, Hn, Hn)
        pi = pi.reshape(B * K * Nb, A, Hn, Hn)
        # union grid of the B windows
        lo = origin.min(0).values
        hi = origin.max(0).values + Hn - 1
        Hu, Wu = int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1
        x_axis = (lo[0] + torch.arange(Hu, device=device)).to(dtype) * c
        y_axis = (lo[1] + torch.arange(Wu, device=device)).to(dtype) * c
        rows = (origin[:, 0:1] - lo[0]) + ar  # (B, Hn)
        cols = (origin[:, 1:2] - lo[1]) + ar
        bidx = torch.arange(B, device=device)[:, None, None]
        out = {}
        steps = range(1, ks[-1] + 1)
        if progress:
            from ..utils.progress import progress_bar

            steps = progress_bar(steps, desc="WA-CA prediction")
        for t in steps:  # loop over time (and the fixed transition table), never over people or hypotheses
            occ = self._transition(occ, pi)
            if t in ks:
                log_occ = torch.log(occ.clamp_min(0)).view(B, K, Nb, Hn, Hn)
                win = torch.logsumexp((log_occ + log_belief[..., None, None]).flatten(1, 2), 1)  # (B, Hn, Hn)
                lp = torch.full((B, Hu, Wu), -math.inf, dtype=dtype, device=device)
                lp[bidx, rows[:, :, None], cols[:, None, :]] = win
                out[t] = GridPrediction(log_p=lp, x=x_axis, y=y_axis)
        return out if as_dict else out[ks[0]]

    def _transition(self, occ: torch.Tensor, pi: torch.Tensor) -> torch.Tensor:
        """One step: ``occ (N, H, W)`` and ``pi (N, A, H, W)`` -> ``(N, H, W)``, mass moved by the bilinear table.

        Mass that would leave the window is dropped (the window is sized so that none does).
        """
        H, W = occ.shape[-2:]
        new = torch.zeros_like(occ)
        moved = None
        last_a = -1
        for a, ox, oy, w in self.transitions:  # <= 4 (n_headings + 1) slice additions
            if a != last_a:
                moved = occ * pi[:, a]
                last_a = a
            src = moved[:, max(0, -ox) : H - max(0, ox), max(0, -oy) : W - max(0, oy)]
            new[:, max(0, ox) : H - max(0, -ox), max(0, oy) : W - max(0, -oy)].add_(src, alpha=w)
        return new

    # ------------------------------------------------------------------ fitting

    @staticmethod
    def fit_goals(
        endpoints: torch.Tensor, n_goals: int, seed: int = 0, n_init: int = 8, n_iter: int = 100
    ) -> torch.Tensor:
        """The known goal set: k-means centres of the end points of *training* tracks.

        k-means++ seeding and Lloyd iterations, ``n_init`` restarts run side by
        side (the one of least within-cluster sum of squares is kept); an empty
        cluster keeps its previous centre. Use training tracks only, so that
        evaluation never sees goals taken from the test tracks.

        Args:
            endpoints: ``(N, 2)`` final positions (m) of the training tracks, ``N >= n_goals``.
            n_goals: ``K``, number of goals.
            seed: seed of the ``torch.Generator`` (reproducible).
            n_init: number of restarts.
            n_iter: most Lloyd iterations.

        Returns:
            ``(K, 2)`` goal positions (m), dtype and device of ``endpoints``.
        """
        check_states(endpoints, "endpoints", 2)
        if endpoints.dim() != 2:
            raise ValueError(f"endpoints must be (N, 2), got {tuple(endpoints.shape)}")
        N = endpoints.shape[0]
        if isinstance(n_goals, bool) or int(n_goals) != n_goals or not 1 <= n_goals <= N:
            raise ValueError(f"n_goals must be an integer in [1, N = {N}], got {n_goals!r}")
        K, Rn = int(n_goals), int(n_init)
        if Rn < 1 or n_iter < 1:
            raise ValueError("n_init and n_iter must be >= 1")
        X = endpoints
        gen = torch.Generator(device=X.device)
        gen.manual_seed(int(seed))
        first = torch.randint(N, (Rn,), generator=gen, device=X.device)
        centres = X[first][:, None, :]  # (Rn, 1, 2)
        d2 = ((X[None] - centres) ** 2).sum(-1)  # (Rn, N)
        for _ in range(1, K):  # k-means++ seeding: one centre at a time
            w = d2.clone()
            w[w.sum(-1) <= 0] = 1.0  # all points already on centres: uniform
            nxt = torch.multinomial(w, 1, generator=gen)[:, 0]
            cn = X[nxt][:, None, :]
            centres = torch.cat([centres, cn], 1)
            d2 = torch.minimum(d2, ((X[None] - cn) ** 2).sum(-1))
        assign = None
        for _ in range(n_iter):  # Lloyd iterations
            dist = ((X[None, :, None, :] - centres[:, None]) ** 2).sum(-1)  # (Rn, N, K)
            new_assign = dist.argmin(-1)
            if assign is not None and torch.equal(new_assign, assign):
                break
            assign = new_assign
            onehot = F.one_hot(assign, K).to(X.dtype)  # (Rn, N, K)
            cnt = onehot.sum(1)  # (Rn, K)
            sums = torch.einsum("rnk,nd->rkd", onehot, X)
            centres = torch.where(cnt[..., None] > 0, sums / cnt.clamp_min(1)[..., None], centres)
        dist = ((X[None, :, None, :] - centres[:, None]) ** 2).sum(-1)
        inertia = dist.min(-1).values.sum(-1)
        return centres[inertia.argmin()].clone()

    @staticmethod
    def fit_speed(speeds: torch.Tensor, min_speed: float = 0.3) -> float:
        """Nominal speed (m/s): the median of the *walking* speeds of training data.

        Args:
            speeds: ``(N,)`` (any shape) speed samples (m/s) of training tracks.
            min_speed: samples below this (m/s) are standing and left out.

        Returns:
            The median of the samples ``>= min_speed`` (for an even count the lower
            of the two middle values, as ``torch.median``).
        """
        if not isinstance(speeds, torch.Tensor) or not speeds.is_floating_point():
            raise ValueError("speeds must be a floating-point tensor")
        s = speeds.flatten()
        if not torch.isfinite(s).all():
            raise ValueError("speeds contain NaN or inf")
        s = s[s >= min_speed]
        if s.numel() == 0:
            raise ValueError(f"no speed sample reaches min_speed = {min_speed} m/s")
        return float(s.median())
