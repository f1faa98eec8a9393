"""Synthetic human trajectories sampled from the Boltzmann policy itself.

A synthetic person starts at ``z0 = (x, y, theta, v)``, walks to a goal pose
``g = (x_g, y_g, theta_g)`` with optimality ``beta`` and farsightedness
``gamma``, and at every step of ``h`` seconds samples one of the discrete
controls from ``P(u | z; beta, gamma, g) ∝ exp(beta Q)`` and moves by the Euler
step of :func:`navintent_torch.model.dynamics.step`. This is exactly the generative
model the intent filter assumes, so the filter's posterior can be checked
against the true ``(g, beta, gamma)``.

Arrival (when a trajectory stops):

* ``arrival="position"`` (default): the position is within ``arrive_radius``
  (default 0.3 m) of the goal position, heading and speed ignored. The TTR
  target ball itself is hard to hit with 0.2 s steps and discrete controls
  (with ``beta = 10``, ``gamma = 0.99`` about a quarter of the walks never
  enter it although they pass within a few centimetres of the goal), so the
  looser criterion is the default.
* ``arrival="ball"``: the goal-frame state is inside the TTR target ball
  ``||(x, y, wrap(theta), v)|| <= arrive_radius`` (default 0.2).

Arrival is tested on every state, including the start; a trajectory that has
not arrived stops at ``t_max``. Myopic or noisy people (``gamma = 0.9`` or
``beta = 0.1``) often do not arrive within 20 s: that is the model, not a bug.

Scenarios (:func:`random_scenarios`) follow the 8 m x 8 m region of the thesis:
positions uniform in ``[0, region]^2``.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, fields
from pathlib import Path

import torch

from ..model.dynamics import V_MAX, check_states, step
from ..model.value import to_goal_frame
from ..utils.checkpoints import CheckpointError, atomic_save, read_versioned

__all__ = [
    "SyntheticBatch",
    "SyntheticFileError",
    "simulate",
    "random_scenarios",
    "make_dataset",
    "save_synthetic",
    "load_synthetic",
    "synth_command",
    "SYNTH_FORMAT",
    "SYNTH_VERSION",
]


SYNTH_FORMAT = "navintent-synthetic"
SYNTH_VERSION = 1


class SyntheticFileError(CheckpointError):
    """A synthetic-data file is unreadable, of another format or version, or inconsistent."""


@dataclass
class SyntheticBatch:
    """``B`` simulated trajectories padded to a common length ``T`` (steps).

    Attributes:
        states: ``(B, T+1, 4)`` states ``(x [m], y [m], theta [rad], v [m/s])``;
            ``states[b, t]`` for ``t <= lengths[b]`` is the trajectory, later
            entries repeat the final state (never NaN).
        control_indices: ``(B, T)`` int64 index into ``control_set`` of the
            control applied at step ``t``; -1 after the end.
        controls: ``(B, T, 2)`` the same controls ``(omega [rad/s], a [m/s^2])``;
            zeros after the end.
        mask: ``(B, T)`` bool, true for the steps that happened (``t < lengths[b]``).
        lengths: ``(B,)`` int64 number of steps (controls) of each trajectory.
        arrived: ``(B,)`` bool, true when the trajectory ended by arrival
            (false when it ran out of time).
        goals: ``(B, 3)`` true goal poses ``(x_g [m], y_g [m], theta_g [rad])``.
        betas: ``(B,)`` true optimality.
        gammas: ``(B,)`` true discount.
        control_set: ``(U, 2)`` the policy's discrete controls.
        h: time step (s).
    """

    states: torch.Tensor
    control_indices: torch.Tensor
    controls: torch.Tensor
    mask: torch.Tensor
    lengths: torch.Tensor
    arrived: torch.Tensor
    goals: torch.Tensor
    betas: torch.Tensor
    gammas: torch.Tensor
    control_set: torch.Tensor
    h: float

    def __post_init__(self):
        _check_batch(self)

    def __len__(self) -> int:
        return self.states.shape[0]

    @property
    def num_steps(self) -> int:
        """``T``, the padded number of steps."""
        return self.control_indices.shape[1]

    @property
    def state_mask(self) -> torch.Tensor:
        """``(B, T+1)`` bool, true for the states of the trajectory (``t <= lengths[b]``)."""
        t = torch.arange(self.num_steps + 1, device=self.lengths.device)
        return t[None, :] <= self.lengths[:, None]

    @property
    def times(self) -> torch.Tensor:
        """``(T+1,)`` time stamps (s) of the states, starting at 0."""
        return torch.arange(self.num_steps + 1, dtype=self.states.dtype, device=self.states.device) * self.h

    def index(self, idx) -> SyntheticBatch:
        """The trajectories ``idx`` (anything that indexes the batch dimension), same padding."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v[idx] if f.name not in ("control_set", "h") else v
        if out["states"].dim() == 2:  # an integer index: keep the batch dimension
            out = {k: (v.unsqueeze(0) if k not in ("control_set", "h") else v) for k, v in out.items()}
        return SyntheticBatch(**out)

    def to_tracks(self, name: str = "synthetic", heading_std: float = 0.05) -> list:
        """The trajectories as :class:`~navintent_torch.data.Track` s (exact states; the heading's
        standard deviation ``heading_std`` rad, one recording ``name``), for code that takes tracks
        (fitting a model, say)."""
        from .tracks import Track

        out = []
        for b in range(len(self)):  # set-up only
            n = int(self.lengths[b]) + 1
            st = self.states[b, :n].clone()
            st[:, 3] = st[:, 3].clamp(0.0, V_MAX)
            out.append(
                Track(
                    states=st,
                    controls=self.controls[b, : n - 1].clone(),
                    times=self.times[:n].clone(),
                    h=self.h,
                    heading_reliable=torch.ones(n, dtype=torch.bool),
                    heading_std=torch.full((n,), float(heading_std), dtype=st.dtype),
                    name=f"{name}-{b}",
                    source="synthetic",
                    recording=name,
                )
            )
        return out

    def to(self, *args, **kwargs) -> SyntheticBatch:
        """A copy moved/cast like ``Tensor.to``; integer and bool tensors only change device."""
        out = {}
        dev = kwargs.get("device", next((a for a in args if isinstance(a, (str, torch.device))), None))
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, torch.Tensor):
                out[f.name] = v
            elif v.is_floating_point():
                out[f.name] = v.to(*args, **kwargs)
            else:
                out[f.name] = v.to(dev) if dev is not None else v
        return SyntheticBatch(**out)


def _check_batch(b: SyntheticBatch) -> None:
    B, T1 = b.states.shape[:2] if b.states.dim() == 3 else (None, None)
    if B is None or b.states.shape[-1] != 4:
        raise ValueError(f"states must be (B, T+1, 4), got {tuple(b.states.shape)}")
    T = T1 - 1
    expect = {
        "control_indices": (B, T),
        "controls": (B, T, 2),
        "mask": (B, T),
        "lengths": (B,),
        "arrived": (B,),
        "goals": (B, 3),
        "betas": (B,),
        "gammas": (B,),
    }
    for name, shape in expect.items():
        v = getattr(b, name)
        if not isinstance(v, torch.Tensor) or tuple(v.shape) != shape:
            got = tuple(v.shape) if isinstance(v, torch.Tensor) else type(v).__name__
            raise ValueError(f"{name} must have shape {shape}, got {got}")
    if b.control_indices.dtype != torch.int64 or b.lengths.dtype != torch.int64:
        raise ValueError("control_indices and lengths must be int64")
    if b.mask.dtype != torch.bool or b.arrived.dtype != torch.bool:
        raise ValueError("mask and arrived must be bool")
    if b.control_set.dim() != 2 or b.control_set.shape[-1] != 2:
        raise ValueError(f"control_set must be (U, 2), got {tuple(b.control_set.shape)}")
    if not b.h > 0:
        raise ValueError(f"h must be positive, got {b.h}")


def _rand(shape, generator: torch.Generator | None, dtype, device) -> torch.Tensor:
    """Uniforms on [0, 1) from ``generator`` (drawn on its device), moved to ``device``."""
    gdev = generator.device if generator is not None else device
    return torch.rand(shape, generator=generator, dtype=dtype, device=gdev).to(device)


def _as_generator(generator, device=None) -> torch.Generator | None:
    if generator is None or isinstance(generator, torch.Generator):
        return generator
    if isinstance(generator, int) and not isinstance(generator, bool):
        return torch.Generator(device=device or "cpu").manual_seed(generator)
    raise TypeError(f"generator must be a torch.Generator, an int seed or None, got {type(generator).__name__}")


def _arrived(states: torch.Tensor, goals: torch.Tensor, arrival: str, radius: float) -> torch.Tensor:
    loc = to_goal_frame(states, goals)
    if arrival == "position":
        return loc[..., :2].norm(dim=-1) <= radius
    return loc.norm(dim=-1) <= radius  # goal-frame theta is already wrapped to [-pi, pi)


def simulate(
    policy,
    starts: torch.Tensor,
    goals: torch.Tensor,
    betas,
    gammas,
    h: float | None = None,
    t_max: float = 20.0,
    generator: torch.Generator | int | None = None,
    arrival: str = "position",
    arrive_radius: float | None = None,
    progress: bool = False,
) -> SyntheticBatch:
    """Sample ``B`` trajectories from the Boltzmann policy, batched, looping over time only.

    With a habit prior on the policy each control's context is the trajectory's previous control
    (none at the first step).

    Args:
        policy: a :class:`~navintent_torch.model.policy.BoltzmannPolicy`.
        starts: ``(B, 4)`` start states ``(x [m], y [m], theta [rad], v [m/s])``.
        goals: ``(B, 3)`` goal poses ``(x_g [m], y_g [m], theta_g [rad])``.
        betas: ``(B,)`` optimality (>= 0), or a float for all.
        gammas: ``(B,)`` discounts in (0, 1], or a float for all.
        h: time step (s); must equal the policy's ``q.h`` (the policy's values
            are defined for that step); ``None`` takes it from the policy.
        t_max: longest duration (s); at most ``round(t_max / h)`` steps.
        generator: ``torch.Generator`` (or int seed) for the control draws; the
            draw at each step is one uniform per trajectory (inverse CDF).
        arrival: ``"position"`` or ``"ball"``, see the module docstring.
        arrive_radius: radius (m, or the 4D ball radius) of the arrival test;
            default 0.3 for ``"position"`` and the table's target radius (0.2) for ``"ball"``.
        progress: show a tqdm bar over time steps.

    Returns:
        A :class:`SyntheticBatch` padded to ``T = max(lengths)`` steps; dtype
        and device of ``starts``.
    """
    check_states(starts, "starts", 4)
    check_states(goals, "goals", 3)
    if starts.dim() != 2 or goals.dim() != 2 or starts.shape[0] != goals.shape[0]:
        raise ValueError(
            f"expected starts (B, 4) and goals (B, 3) with the same B, got "
            f"{tuple(starts.shape)} and {tuple(goals.shape)}"
        )
    B = starts.shape[0]
    dtype, device = starts.dtype, starts.device
    goals = goals.to(dtype)
    betas = _per_traj(betas, B, "betas", dtype, device)
    gammas = _per_traj(gammas, B, "gammas", dtype, device)
    if (betas < 0).any():
        raise ValueError("betas must be >= 0")
    if ((gammas <= 0) | (gammas > 1)).any():
        raise ValueError("gammas must lie in (0, 1]")
    q_h = float(policy.q.h)
    if h is None:
        h = q_h
    if not math.isclose(float(h), q_h, rel_tol=1e-9, abs_tol=1e-12):
        raise ValueError(
            f"h = {h} differs from the policy's time step {q_h}: the policy's Q values are defined for its own step"
        )
    if not (t_max > 0 and math.isfinite(t_max)):
        raise ValueError(f"t_max must be positive and finite, got {t_max}")
    if arrival not in ("position", "ball"):
        raise ValueError(f"arrival must be 'position' or 'ball', got {arrival!r}")
    if arrive_radius is None:
        arrive_radius = 0.3 if arrival == "position" else float(policy.q.table.settings.target_radius)
    if not arrive_radius > 0:
        raise ValueError(f"arrive_radius must be positive, got {arrive_radius}")
    generator = _as_generator(generator)
    n_max = int(round(t_max / h))
    control_set = policy.controls.to(dtype=dtype, device=device)
    U = control_set.shape[0]

    states = [starts]
    idx_list, ctrl_list = [], []
    done = _arrived(starts, goals, arrival, arrive_radius)
    arrived = done.clone()
    lengths = torch.zeros(B, dtype=torch.int64, device=device)
    z = starts
    steps = range(n_max)
    if progress:
        from ..utils.progress import progress_bar

        steps = progress_bar(steps, desc="simulate", unit="step")
    prev = torch.full((B,), -1, dtype=torch.int64, device=device)  # the habit prior's previous control
    with torch.no_grad():
        for _ in steps:
            if bool(done.all()):
                break
            logp = policy(z, goals, betas, gammas, prev_controls=prev)  # (B, U)
            cdf = torch.cumsum(logp.exp(), -1)
            u = _rand((B, 1), generator, dtype, device) * cdf[:, -1:]
            k = torch.searchsorted(cdf.contiguous(), u.contiguous()).squeeze(-1).clamp(max=U - 1)
            active = ~done
            ctrl = control_set[k]
            z_next = step(z, ctrl, h)
            z = torch.where(active[:, None], z_next, z)
            idx_list.append(torch.where(active, k, torch.full_like(k, -1)))
            prev = torch.where(active, k, prev)
            ctrl_list.append(torch.where(active[:, None], ctrl, torch.zeros_like(ctrl)))
            states.append(z)
            lengths = lengths + active.long()
            now = active & _arrived(z, goals, arrival, arrive_radius)
            arrived = arrived | now
            done = done | now
    T = len(idx_list)
    if T:
        control_indices = torch.stack(idx_list, 1)
        controls = torch.stack(ctrl_list, 1)
    else:
        control_indices = torch.zeros(B, 0, dtype=torch.int64, device=device)
        controls = torch.zeros(B, 0, 2, dtype=dtype, device=device)
    mask = torch.arange(T, device=device)[None, :] < lengths[:, None]
    return SyntheticBatch(
        states=torch.stack(states, 1),
        control_indices=control_indices,
        controls=controls,
        mask=mask,
        lengths=lengths,
        arrived=arrived,
        goals=goals,
        betas=betas,
        gammas=gammas,
        control_set=control_set,
        h=float(h),
    )


def _per_traj(x, B: int, name: str, dtype, device) -> torch.Tensor:
    t = torch.as_tensor(x, dtype=dtype, device=device)
    if t.dim() == 0:
        t = t.expand(B)
    if tuple(t.shape) != (B,):
        raise ValueError(f"{name} must be a float or have shape ({B},), got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or inf")
    return t.clone()


def random_scenarios(
    B: int,
    generator: torch.Generator | int | None = None,
    region: float = 8.0,
    min_goal_distance: float = 3.0,
    max_start_speed: float = 1.5,
    dtype: torch.dtype = torch.float32,
    device=None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random start states and goal poses in the square ``[0, region]^2``.

    Start: position uniform in the square, heading uniform in ``[-pi, pi)``,
    speed uniform in ``[0, max_start_speed]`` (m/s). Goal: position uniform in
    the square conditioned on being at least ``min_goal_distance`` (m) from the
    start (rejection sampling, vectorized: rounds of 16 candidates for the
    scenarios still unsatisfied), heading uniform.

    Args:
        B: number of scenarios.
        generator: ``torch.Generator`` or int seed (draws happen on its device).
        region: side of the square (m); the thesis uses 8 m.
        min_goal_distance: least start-goal distance (m), below ``region * sqrt(2)``.
        max_start_speed: largest start speed (m/s).
        dtype, device: of the returned tensors (device default: the generator's).

    Returns:
        ``starts (B, 4)`` and ``goals (B, 3)``.
    """
    if B < 1:
        raise ValueError(f"B must be positive, got {B}")
    if not region > 0:
        raise ValueError(f"region must be positive, got {region}")
    if not 0 <= min_goal_distance < 0.9 * region * math.sqrt(2):
        raise ValueError(
            f"min_goal_distance must lie in [0, {0.9 * region * math.sqrt(2):.2f}) m for a "
            f"{region} m region, got {min_goal_distance}"
        )
    if not 0 <= max_start_speed:
        raise ValueError(f"max_start_speed must be >= 0, got {max_start_speed}")
    generator = _as_generator(generator)
    gdev = generator.device if generator is not None else torch.device(device or "cpu")
    out_dev = device if device is not None else gdev

    def rand(*shape):
        return torch.rand(shape, generator=generator, dtype=torch.float64, device=gdev)

    start_xy = rand(B, 2) * region
    start_th = (rand(B) * 2 - 1) * math.pi
    start_v = rand(B) * max_start_speed
    goal_xy = torch.empty(B, 2, dtype=torch.float64, device=gdev)
    todo = torch.ones(B, dtype=torch.bool, device=gdev)
    for _ in range(1000):
        cand = rand(B, 16, 2) * region
        ok = (cand - start_xy[:, None]).norm(dim=-1) >= min_goal_distance  # (B, 16)
        first = torch.argmax(ok.to(torch.int8), dim=1)
        hit = ok.any(1) & todo
        goal_xy[hit] = cand[hit, first[hit]]
        todo = todo & ~hit
        if not bool(todo.any()):
            break
    else:  # pragma: no cover - needs a start with almost no admissible goal
        raise RuntimeError("could not draw goals far enough from the starts")
    goal_th = (rand(B) * 2 - 1) * math.pi
    starts = torch.cat([start_xy, start_th[:, None], start_v[:, None]], 1)
    goals = torch.cat([goal_xy, goal_th[:, None]], 1)
    return starts.to(device=out_dev, dtype=dtype), goals.to(device=out_dev, dtype=dtype)


def make_dataset(
    n: int,
    seed: int,
    beta_choices=(0.1, 10.0),
    gamma_choices=(0.9, 0.99),
    fixed: tuple[float, float] | None = None,
    policy=None,
    t_max: float = 20.0,
    arrival: str = "position",
    arrive_radius: float | None = None,
    progress: bool = False,
    **scenario_kwargs,
) -> SyntheticBatch:
    """``n`` random scenarios simulated with random (or fixed) ``(beta, gamma)``.

    Args:
        n: number of trajectories.
        seed: one seed for everything (scenarios, parameters, controls).
        beta_choices, gamma_choices: each trajectory's ``beta`` and ``gamma``
            are drawn uniformly and independently from these.
        fixed: ``(beta, gamma)`` for every trajectory (overrides the choices).
        policy: the :class:`~navintent_torch.model.policy.BoltzmannPolicy`; default
            one on the ``default`` TTR table (built and cached on first use).
        t_max, arrival, arrive_radius, progress: passed to :func:`simulate`.
        **scenario_kwargs: passed to :func:`random_scenarios` (region, min_goal_distance, ...).

    Returns:
        A :class:`SyntheticBatch` in the policy's dtype, on its device.
    """
    if policy is None:
        policy = _default_policy(None, progress)
    dtype = policy.controls.dtype
    device = policy.controls.device
    g = torch.Generator().manual_seed(int(seed))
    starts, goals = random_scenarios(n, g, dtype=dtype, **scenario_kwargs)
    if fixed is not None:
        if len(fixed) != 2:
            raise ValueError(f"fixed must be a (beta, gamma) pair, got {fixed}")
        betas = torch.full((n,), float(fixed[0]), dtype=dtype)
        gammas = torch.full((n,), float(fixed[1]), dtype=dtype)
    else:
        bc = torch.as_tensor(beta_choices, dtype=dtype).reshape(-1)
        gc = torch.as_tensor(gamma_choices, dtype=dtype).reshape(-1)
        if bc.numel() == 0 or gc.numel() == 0:
            raise ValueError("beta_choices and gamma_choices must not be empty")
        betas = bc[torch.randint(bc.numel(), (n,), generator=g)]
        gammas = gc[torch.randint(gc.numel(), (n,), generator=g)]
    # control draws: the same CPU generator on the CPU, else a generator on the policy's device
    sim_gen = g if device.type == "cpu" else torch.Generator(device=device).manual_seed(int(seed) + 1)
    return simulate(
        policy,
        starts.to(device),
        goals.to(device),
        betas.to(device),
        gammas.to(device),
        t_max=t_max,
        generator=sim_gen,
        arrival=arrival,
        arrive_radius=arrive_radius,
        progress=progress,
    )


def _default_policy(table, progress: bool):
    from ..model.policy import BoltzmannPolicy
    from ..model.ttr import load_or_build
    from ..model.value import QFunction

    if table is None:
        table = load_or_build(progress=progress)
    return BoltzmannPolicy(QFunction(table))


# -- persistence -------------------------------------------------------------
_TENSOR_KEYS = (
    "states",
    "control_indices",
    "controls",
    "mask",
    "lengths",
    "arrived",
    "goals",
    "betas",
    "gammas",
    "control_set",
)


def save_synthetic(path: str | os.PathLike, batch: SyntheticBatch, info: dict | None = None) -> None:
    """Write ``batch`` (tensors moved to the CPU) with a format/version key; atomic replace.

    Args:
        path: file to write (parents are created).
        batch: the :class:`SyntheticBatch`.
        info: optional JSON-like metadata (e.g. the seed and table key).
    """
    if not isinstance(batch, SyntheticBatch):
        raise TypeError(f"batch must be a SyntheticBatch, got {type(batch).__name__}")
    payload = {"format": SYNTH_FORMAT, "version": SYNTH_VERSION, "h": float(batch.h), "info": dict(info or {})}
    for k in _TENSOR_KEYS:
        payload[k] = getattr(batch, k).detach().cpu().contiguous()
    atomic_save(payload, path)


def load_synthetic(path: str | os.PathLike, with_info: bool = False):
    """Read a file written by :func:`save_synthetic`.

    Returns:
        The :class:`SyntheticBatch` (CPU tensors), or ``(batch, info)`` when ``with_info``.

    Raises:
        FileNotFoundError: no such file.
        SyntheticFileError: the file is unreadable, not a synthetic-data file,
            of another version, or has missing or inconsistent tensors.
    """
    path = Path(path)
    payload = read_versioned(
        path,
        SYNTH_FORMAT,
        SYNTH_VERSION,
        SyntheticFileError,
        "synthetic-data file",
        "generate it again (navintent synth)",
    )
    missing = [k for k in _TENSOR_KEYS + ("h",) if k not in payload]
    if missing:
        raise SyntheticFileError(f"{path} lacks {missing}")
    try:
        batch = SyntheticBatch(**{k: payload[k] for k in _TENSOR_KEYS}, h=float(payload["h"]))
        if not torch.isfinite(batch.states).all() or not torch.isfinite(batch.controls).all():
            raise ValueError("states or controls contain NaN or inf")
        T = batch.num_steps
        if ((batch.lengths < 0) | (batch.lengths > T)).any():
            raise ValueError("lengths out of range")
        if not torch.equal(batch.mask, torch.arange(T)[None, :] < batch.lengths[:, None]):
            raise ValueError("mask does not match lengths")
        U = batch.control_set.shape[0]
        ci = batch.control_indices
        if ((ci[batch.mask] < 0) | (ci[batch.mask] >= U)).any() or (ci[~batch.mask] != -1).any():
            raise ValueError("control indices out of range")
    except (ValueError, TypeError) as exc:
        raise SyntheticFileError(f"{path} is inconsistent: {exc}") from exc
    return (batch, payload.get("info", {})) if with_info else batch


def synth_command(
    out_path: str | os.PathLike,
    n: int,
    seed: int,
    table=None,
    progress: bool = True,
    beta_choices=(0.1, 10.0),
    gamma_choices=(0.9, 0.99),
    t_max: float = 20.0,
    force: bool = False,
) -> dict:
    """Generate ``n`` synthetic trajectories and save them: the body of ``navintent synth``.

    Args:
        out_path: output file (written with :func:`save_synthetic`).
        n: number of trajectories.
        seed: random seed.
        table: the :class:`~navintent_torch.model.ttr.TTRTable`; default the cached ``default`` table.
        progress: progress bars (table build, simulation).
        beta_choices, gamma_choices, t_max: see :func:`make_dataset`.
        force: allow overwriting a file tracked by git.

    Returns:
        A JSON-serializable summary: path, n, seed, table key, steps, mean
        duration (s), share arrived, and the count of each ``(beta, gamma)``.
    """
    from ..utils.outputs import check_output_file
    from ..utils.validation import check_int, check_seed

    check_int(n, "--n", 1)
    check_seed(seed, "--seed")
    check_output_file(out_path, force=force, what="--out file")
    t0 = time.perf_counter()
    policy = _default_policy(table, progress)
    batch = make_dataset(
        n, seed, beta_choices=beta_choices, gamma_choices=gamma_choices, policy=policy, t_max=t_max, progress=progress
    )
    key = policy.q.table.settings.key()
    info = {
        "seed": int(seed),
        "table_key": key,
        "beta_choices": list(map(float, beta_choices)),
        "gamma_choices": list(map(float, gamma_choices)),
        "t_max": float(t_max),
    }
    save_synthetic(out_path, batch, info=info)
    pairs = {}
    for b, g in zip(batch.betas.tolist(), batch.gammas.tolist()):
        k = f"beta={b:g},gamma={g:g}"
        pairs[k] = pairs.get(k, 0) + 1
    return {
        "path": str(out_path),
        "n": int(n),
        "seed": int(seed),
        "table_key": key,
        "steps": int(batch.num_steps),
        "mean_duration_s": float(batch.lengths.double().mean()) * batch.h,
        "arrived_fraction": float(batch.arrived.double().mean()),
        "counts": pairs,
        "seconds": round(time.perf_counter() - t0, 3),
    }
