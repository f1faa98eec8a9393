"""The streaming multi-person predictor: detections in, per-person forecasts out.

:class:`OnlinePredictor` is the one object a robot's code needs. It takes detections of any
subset of people at irregular times (:meth:`~OnlinePredictor.observe`) and gives, on demand,
each person's forecast at fixed horizons (:meth:`~OnlinePredictor.predict`): particles, mean and
covariance of the position, and an occupancy grid on a map grid of the caller's.

How it works
------------
* **Clock.** Model steps ("ticks") are at ``T_n = t_origin + n h`` (``h`` the model's step,
  ``t_origin`` the first frame's time unless given). A tick is processed once the clock has
  passed it: when a frame at ``t >= T_n + 1 us`` arrives, or when :meth:`~OnlinePredictor.predict`
  (or :meth:`~OnlinePredictor.flush`) is called after a frame within 1 us of ``T_n``, so every
  detection up to ``T_n`` (within 1 us, as the loaders read a grid time off a sample) counts.
  Frames must come in increasing time order (see *Faults*); a frame within 1 us after a tick
  that ``predict`` already processed counts toward the next tick.
* **Front end.** Each person has a causal Kalman filter fed with their detections
  (:class:`~navintent_torch.online.tracker.StreamingTracker`, the loaders' filter); at a tick it
  gives their state on the model's grid and the control from their previous state, exactly as
  :func:`~navintent_torch.data.load_paired`'s causal tracks are made (a person's first state is at
  the first tick at or after their first detection).
* **People** are created at their first detection and dropped once the clock (a tick or a
  frame) is more than ``drop_after`` seconds past their last one (a detection after a longer
  gap starts a new person, as the loaders cut a track at a gap); in between a missed detection is predicted through
  (the Kalman prediction is the state, as in the loaders' tracking gaps), never a restart. Each
  person holds one slot of a batch of ``capacity`` slots: freed slots are reused, the capacity
  doubles when the slots run out and halves when fewer than a quarter are in use, so memory is
  bounded by the number of people present, not seen.
* **Model.** At each tick, one :meth:`HumanModel.update <navintent_torch.inference.human_model.HumanModel.update>`
  over all slots (masked to the people with a new control: the fused kernels apply) and one
  :meth:`~navintent_torch.inference.human_model.HumanModel.init` for the people whose first state it is,
  both given the states' standard deviations as the evaluation harness gives them (for the
  model's motion proposals) and the optional ``scene_goals``.
  :meth:`~OnlinePredictor.predict` makes one :meth:`HumanModel.predict
  <navintent_torch.inference.human_model.HumanModel.predict>` call for everyone asked for, from
  their state at the last tick (``OnlinePrediction.t``), started from the tracker's uncertainty
  (``position_std``, the tracker's heading standard deviation, ``speed_std``: as
  :meth:`EvalData.from_tracks <navintent_torch.evaluation.harness.EvalData.from_tracks>`).
* **Randomness.** Every person has their own streams (:mod:`navintent_torch.inference.rng`), keyed by
  the predictor's seed, their id and the tick of their first state, so a person's beliefs and
  forecasts do not depend on who else is present, on the slot they hold or on the capacity: they
  are those of :func:`~navintent_torch.inference.filter.run_filter` on the person's track with
  ``TrajectoryRNG(torch.tensor([person_seed(seed, id, birth)]))`` and of the model's forecast
  with ``TrajectoryRNG(torch.tensor([forecast_seed(...)]), counter=k * FORECAST_COUNTER_STRIDE)``
  from their ``k``-th state (tested against that batch path on ETH/UCY).

Faults (each counted in :attr:`OnlinePredictor.stats`)
------------------------------------------------------
* a frame at or before the last frame's time (out of order): dropped whole (``late_frames``,
  ``late_detections``) with ``late="drop"`` (default), or ``ValueError`` with ``late="raise"``;
  nothing is changed by it;
* a non-finite time: ``ValueError``; a repeated id within a frame, or ids and positions that do
  not match: ``ValueError`` before anything changes;
* a detection with a NaN/inf position: ignored, as a missed detection (``nan_detections``);
* a ghost (a detection far off the person's predicted path, e.g. a swapped track): held back by
  the front end's innovation gate, the loaders' (``detections_held_back``); the
  ``gate_max_rejections``-th outlier in a row re-starts that person's filter on them
  (``gate_resets``), and a suspect detection shown to be the ghost by the next one is taken back
  (``gate_retractions``);
* an empty frame: the clock advances (ticks are processed, people predicted through and dropped
  when unseen too long; ``empty_frames``);
* a jump of the clock (a gap between frames longer than ``drop_after``, e.g. the robot paused):
  counted (``clock_jumps``); the people then unseen too long are dropped at the ticks in the gap,
  ticks with nobody present cost nothing, and whoever is detected after the jump starts afresh;
* an id seen again after it was dropped: a new person with fresh beliefs and streams
  (``ids_reused``, among the last ``reuse_memory`` dropped ids).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import asdict, dataclass, fields, replace

import torch

from ..data.kalman import GATE_MAX_REJECTIONS, GATE_QUANTILE, GATE_STD
from ..inference.belief import Belief
from ..inference.human_model import HumanModel
from ..inference.predict import occupancy_grid
from ..inference.predictions import ParticlePrediction
from ..inference.rng import FORECAST_COUNTER_STRIDE, SlotRNG, forecast_seed, person_seed
from .tracker import SAME_TIME, StreamingTracker, TrackerConfig

__all__ = ["OnlineConfig", "OnlinePredictor", "OnlinePrediction", "STATE_VERSION"]

STATE_VERSION = 2
"""Version of :meth:`OnlinePredictor.state_dict`'s layout (2: with the noise bank's positions)."""

_STAT_KEYS = (
    "frames",
    "detections",
    "late_frames",
    "late_detections",
    "nan_detections",
    "empty_frames",
    "clock_jumps",
    "people_created",
    "people_dropped",
    "ids_reused",
    "ticks",
    "ticks_skipped_empty",
    "model_updates",
    "controls",
    "omega_clipped",
    "a_clipped",
    "v_clipped",
    "capacity_changes",
    "detections_held_back",
    "gate_resets",
    "gate_retractions",
)


@dataclass(frozen=True)
class OnlineConfig:
    """Settings of :class:`OnlinePredictor`.

    Attributes:
        drop_after: a person is dropped once the clock is more than this (s) past their last
            detection; also the gap between frames counted as a clock jump.
        late: ``"drop"`` (count and ignore a frame that is not after the previous one) or ``"raise"``.
        accel_std: jerk noise of the front end's Kalman filter (m/s^2 per sqrt(s)).
        meas_std: position noise (m) of detections that come without ``xy_std``.
        speed_threshold: speed (m/s) above which the velocity gives the heading.
        detected_heading_std: standard deviation (rad) of a detected heading.
        position_std: standard deviation (m) of the position the forecast starts from.
        speed_std: standard deviation (m/s) of the speed the forecast starts from.
        seed: the seed of every person's random streams.
        capacity: initial (and smallest) number of slots.
        t_origin: time (s) of tick 0; None: the first frame's time.
        bandwidth: occupancy grid kernel (m, see :func:`~navintent_torch.inference.predict.occupancy_grid`);
            None: a histogram of the particles.
        reuse_memory: how many dropped ids are remembered to count ``ids_reused``.
        gate_quantile, gate_max_rejections, gate_std: the front end's innovation gate against ghost
            detections, the loaders' (:class:`~navintent_torch.data.smoothing.TrackConfig`);
            ``gate_quantile`` None: no gate.

    The front-end defaults are the ETH/UCY loader's (:meth:`for_dataset` gives SFU-Store-Nav's).
    """

    drop_after: float = 1.0
    late: str = "drop"
    accel_std: float = 1.0
    meas_std: float = 0.05
    speed_threshold: float = 0.15
    detected_heading_std: float = 0.3
    position_std: float = 0.05
    speed_std: float = 0.1
    seed: int = 0
    capacity: int = 16
    t_origin: float | None = None
    bandwidth: float | None = None
    reuse_memory: int = 4096
    gate_quantile: float | None = GATE_QUANTILE
    gate_max_rejections: int = GATE_MAX_REJECTIONS
    gate_std: float = GATE_STD

    def __post_init__(self):
        if not (isinstance(self.drop_after, (int, float)) and math.isfinite(self.drop_after) and self.drop_after > 0):
            raise ValueError(f"drop_after must be a positive number of seconds, got {self.drop_after!r}")
        if self.late not in ("drop", "raise"):
            raise ValueError(f"late must be 'drop' or 'raise', got {self.late!r}")
        for k in ("position_std", "speed_std"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{k} must be >= 0, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"seed must be an int, got {self.seed!r}")
        if isinstance(self.capacity, bool) or not isinstance(self.capacity, int) or self.capacity < 1:
            raise ValueError(f"capacity must be a positive int, got {self.capacity!r}")
        if self.t_origin is not None and not math.isfinite(self.t_origin):
            raise ValueError(f"t_origin must be finite or None, got {self.t_origin!r}")
        if self.bandwidth is not None and not (math.isfinite(self.bandwidth) and self.bandwidth > 0):
            raise ValueError(f"bandwidth must be positive or None, got {self.bandwidth!r}")
        if isinstance(self.reuse_memory, bool) or not isinstance(self.reuse_memory, int) or self.reuse_memory < 0:
            raise ValueError(f"reuse_memory must be an int >= 0, got {self.reuse_memory!r}")
        self.tracker_settings(0.2)  # checks the front-end values

    def tracker_settings(self, h: float) -> TrackerConfig:
        """The front end's :class:`~navintent_torch.online.tracker.TrackerConfig` for the model step ``h`` (s)."""
        return TrackerConfig(
            h=h,
            accel_std=self.accel_std,
            meas_std=self.meas_std,
            speed_threshold=self.speed_threshold,
            detected_heading_std=self.detected_heading_std,
            gate_quantile=self.gate_quantile,
            gate_max_rejections=self.gate_max_rejections,
            gate_std=self.gate_std,
        )

    @classmethod
    def for_dataset(cls, name: str, **kw) -> OnlineConfig:
        """The front-end settings of a data set's loader (``"eth-ucy"`` or ``"sfu-store-nav"``), plus ``kw``."""
        from ..data.eth_ucy import ETH_UCY_DEFAULTS
        from ..data.sfu_store_nav import SFU_DEFAULTS

        key = str(name).strip().lower().replace("_", "-")
        table = {"eth-ucy": ETH_UCY_DEFAULTS, "sfu-store-nav": SFU_DEFAULTS}
        if key not in table:
            raise ValueError(f"unknown data set {name!r}; choose from {sorted(table)}")
        d = table[key]
        base = {
            k: d[k]
            for k in ("accel_std", "meas_std", "speed_threshold", "gate_quantile", "gate_max_rejections", "gate_std")
        }
        base.update(kw)
        return cls(**base)


@dataclass
class OnlinePrediction:
    """Forecasts of ``P`` people at ``K`` horizons, from their states at the tick time ``t``.

    Attributes:
        ids: the ``P`` person ids (row order of every tensor).
        t: time (s) of the states the forecasts start from (the last tick).
        horizons: the ``K`` horizons (s after ``t``); ``steps`` the same in model steps.
        states: ``(P, 4)`` the people's states at ``t`` (m, m, rad, m/s).
        particles: ``(P, K, M, 4)`` forecast particles (m, m, rad, m/s).
        log_w: ``(P, K, M)`` their normalized log-weights.
        mean: ``(P, K, 2)`` mean position (m).
        cov: ``(P, K, 2, 2)`` covariance of the position (m^2).
        occupancy: ``(P, K, Hx, Wy)`` probability of each map cell (``x_edges`` along ``Hx``), or
            None without a map grid; the mass off the map is left out.
        x_edges, y_edges: the map grid's cell edges (m), or None.
        pending: ids detected but without a state yet (their first tick has not come).
        point: ``(P, K, 2)`` the model's point forecast (m): ``mean`` itself, or the particles'
            geometric median where the model's ``forecast.point`` is ``"median"``.
    """

    ids: list
    t: float
    horizons: tuple
    steps: tuple
    states: torch.Tensor
    particles: torch.Tensor
    log_w: torch.Tensor
    mean: torch.Tensor
    cov: torch.Tensor
    occupancy: torch.Tensor | None = None
    x_edges: torch.Tensor | None = None
    y_edges: torch.Tensor | None = None
    pending: list | None = None
    point: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.ids)

    def row(self, person_id: int) -> int:
        """The row of ``person_id`` (KeyError if not forecast)."""
        try:
            return self.ids.index(int(person_id))
        except ValueError:
            raise KeyError(f"no forecast for person {person_id!r}; forecast: {self.ids}") from None

    def __getitem__(self, person_id: int) -> dict:
        """One person's forecast: ``{"state" (4,), "particles" (K, M, 4), "log_w" (K, M), "mean" (K, 2),
        "point" (K, 2), "cov" (K, 2, 2), "occupancy" (K, Hx, Wy) or None}``, keyed by field."""
        i = self.row(person_id)
        return {
            "state": self.states[i],
            "particles": self.particles[i],
            "log_w": self.log_w[i],
            "mean": self.mean[i],
            "point": None if self.point is None else self.point[i],
            "cov": self.cov[i],
            "occupancy": None if self.occupancy is None else self.occupancy[i],
        }


def _batched_fields(belief: Belief) -> list[str]:
    """Names of the per-person (batch-first) fields of ``belief``."""
    return list(type(belief).per_trajectory())


def _as_time(t) -> float:
    try:
        v = float(t)
    except (TypeError, ValueError):
        raise ValueError(f"t must be a number of seconds, got {t!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"t must be finite, got {v}")
    return v


class OnlinePredictor:
    """Streaming forecasts of everyone in view (see the module docstring).

    Args:
        model: the :class:`~navintent_torch.inference.human_model.HumanModel`; its step ``model.h``
            is the predictor's tick. Forecasts start from the streaming tracker's states, or, for a
            model whose ``forecast.start`` is ``"noise_bank"``, from the noise bank over each
            person's positions at the last ``model.forecast.noise_bank.window`` ticks: at a tick, the
            person's latest detection the gate accepted since the tick before, moved to the tick's
            time with the tracker's velocity (the detection itself where it is at the tick, as
            ETH/UCY's are), a missed measurement where there was none; people with fewer than two
            such positions start from the tracker, as the harness starts them at a track's first
            state (:meth:`HumanModel.predict <navintent_torch.inference.human_model.HumanModel.predict>`
            forecasts the two groups apart). A model whose start is ``"last_step"`` starts from the
            last two of those positions (at a person's first state the one position twice, as the
            harness does; the tracker's state where either is missed).
        horizons: forecast horizons (s), each a whole number of model steps (e.g. ``(1.2, 2.4)``
            for ``h = 0.4``).
        config: :class:`OnlineConfig`.
        x_edges, y_edges: optional ``(Hx + 1,)``, ``(Wy + 1,)`` increasing cell edges (m) of the
            map grid of :meth:`predict`'s occupancy.
        dtype: floating dtype of the model's computations (the front end is float64).
        device: torch device of the model's computations.
        scene_goals: optional ``(K, 3)`` goal poses (m, m, rad) of the scene (a prior the model's
            proposals may draw from, :meth:`HumanModel.init
            <navintent_torch.inference.human_model.HumanModel.init>`).

    Example::

        predictor = OnlinePredictor(HumanModel.thesis(), horizons=(1.0, 2.0, 3.0))
        predictor.observe(t, ids, xy)        # each frame: detections (N,), (N, 2)
        forecast = predictor.predict()       # everyone present: forecast[pid]["occupancy"], ...
    """

    def __init__(
        self,
        model: HumanModel,
        horizons,
        config: OnlineConfig = OnlineConfig(),
        x_edges=None,
        y_edges=None,
        dtype: torch.dtype = torch.float32,
        device=None,
        scene_goals=None,
    ):
        if not isinstance(model, HumanModel):
            raise TypeError(f"model must be a navintent_torch.HumanModel, got {type(model).__name__}")
        if not isinstance(config, OnlineConfig):
            raise TypeError(f"config must be an OnlineConfig, got {type(config).__name__}")
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise ValueError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        self.model = model
        self.config = config
        self.h = float(model.h)
        self.horizons, self.steps = self._check_horizons(horizons)
        self.dtype = dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.x_edges, self.y_edges = self._check_edges(x_edges, y_edges)
        self.scene_goals = None
        if scene_goals is not None:
            sg = torch.as_tensor(scene_goals, dtype=dtype).to(self.device)
            if sg.dim() != 2 or sg.shape[1] != 3 or sg.shape[0] < 1 or not bool(torch.isfinite(sg).all()):
                raise ValueError(f"scene_goals must be a finite (K, 3) tensor of goal poses, got {tuple(sg.shape)}")
            self.scene_goals = sg
        self._tracker = StreamingTracker(config.tracker_settings(self.h), config.capacity, self.device)
        self._reset_slots(config.capacity)
        self._belief: Belief | None = None
        self._bfields: list[str] | None = None
        self.t_origin: float | None = config.t_origin
        self.last_t: float | None = None
        self._next_tick = 0
        self.last_tick: int | None = None
        self.stats = {k: 0 for k in _STAT_KEYS}
        self._dropped: OrderedDict = OrderedDict()

    # -- checks -------------------------------------------------------------------------------
    def _check_horizons(self, horizons):
        try:
            hs = tuple(float(x) for x in horizons)
        except TypeError:
            hs = (float(horizons),)
        if not hs or any(not (math.isfinite(x) and x > 0) for x in hs):
            raise ValueError(f"horizons must be positive numbers of seconds, got {horizons!r}")
        steps = []
        for x in hs:
            k = round(x / self.h)
            if k < 1 or abs(x - k * self.h) > 1e-6 * max(1.0, x):
                raise ValueError(f"horizon {x:g} s is not a whole number of model steps of h = {self.h:g} s")
            steps.append(k)
        if len(set(steps)) != len(steps):
            raise ValueError(f"horizons repeat a step: {hs}")
        return hs, tuple(steps)

    @staticmethod
    def _check_edges(x_edges, y_edges):
        if (x_edges is None) != (y_edges is None):
            raise ValueError("give both x_edges and y_edges, or neither")
        if x_edges is None:
            return None, None
        out = []
        for name, e in (("x_edges", x_edges), ("y_edges", y_edges)):
            e = torch.as_tensor(e, dtype=torch.float64).cpu()
            if e.dim() != 1 or e.numel() < 2 or not torch.isfinite(e).all() or not (e[1:] > e[:-1]).all():
                raise ValueError(f"{name} must be a 1-D increasing tensor of at least 2 finite edges (m)")
            out.append(e)
        return out[0], out[1]

    # -- slots ----------------------------------------------------------------------------------
    def _reset_slots(self, capacity: int) -> None:
        dev = self.device
        self._ids = torch.zeros(capacity, dtype=torch.int64, device=dev)
        self._occupied = torch.zeros(capacity, dtype=torch.bool, device=dev)
        self._birth = torch.zeros(capacity, dtype=torch.int64, device=dev)
        self._seeds = torch.zeros(capacity, dtype=torch.int64, device=dev)
        self._fseeds = torch.zeros(capacity, dtype=torch.int64, device=dev)
        self._counters = torch.zeros(capacity, dtype=torch.int64, device=dev)
        self._last_seen = torch.zeros(capacity, dtype=torch.float64, device=dev)
        # the noise bank's positions at the last ticks (NaN: none measured), and each person's latest
        # accepted detection since the last tick (t, x, y; NaN: none)
        self._recent = torch.full(
            (capacity, self.model.forecast.noise_bank.window, 2), math.nan, dtype=torch.float64, device=dev
        )
        self._det = torch.full((capacity, 3), math.nan, dtype=torch.float64, device=dev)

    _SLOT_FIELDS = ("_ids", "_occupied", "_birth", "_seeds", "_fseeds", "_counters", "_last_seen", "_recent", "_det")

    @property
    def capacity(self) -> int:
        """Number of slots of the batch."""
        return int(self._occupied.numel())

    @property
    def num_present(self) -> int:
        """Number of people present (created and not dropped)."""
        return int(self._occupied.sum())

    def present_ids(self) -> list[int]:
        """The ids of the people present, in slot order."""
        return self._ids[self._occupied].tolist()

    def _filler(self, n: int) -> dict:
        """Belief fields of ``n`` placeholder rows (a valid prior at the origin)."""
        z = torch.zeros(n, 4, dtype=self.dtype, device=self.device)
        rng = SlotRNG(
            torch.zeros(n, dtype=torch.int64, device=self.device), torch.zeros(n, dtype=torch.int64, device=self.device)
        )
        b = self.model.init(z, generator=rng)
        if self._bfields is None:
            self._bfields = _batched_fields(b)
        return {f: getattr(b, f) for f in self._bfields}, b

    def _relayout(self, keep: torch.Tensor, capacity: int) -> None:
        """Move slot ``keep[i]`` to slot ``i`` of a batch of ``capacity`` slots (the rest empty)."""
        k = keep.numel()
        old = {name: getattr(self, name) for name in self._SLOT_FIELDS}
        self._reset_slots(capacity)
        for name in self._SLOT_FIELDS:
            getattr(self, name)[:k] = old[name][keep]
        self._tracker.resize(keep, capacity)
        if self._belief is not None:
            fill, _ = self._filler(capacity - k)
            parts = {f: torch.cat([getattr(self._belief, f)[keep], fill[f]], 0) for f in self._bfields}
            self._belief = replace(self._belief, **parts)
        self.stats["capacity_changes"] += 1

    def _allocate(self, n: int) -> torch.Tensor:
        """``n`` free slots (the batch grows by doubling when needed)."""
        free = (~self._occupied).nonzero().squeeze(1)
        if free.numel() < n:
            need = self.num_present + n
            cap = self.capacity
            while cap < need:
                cap *= 2
            order = torch.cat([self._occupied.nonzero().squeeze(1), free])
            self._relayout(order[: self.num_present], cap)
            free = (~self._occupied).nonzero().squeeze(1)
        return free[:n]

    def _maybe_shrink(self) -> None:
        cap, n = self.capacity, self.num_present
        if cap > self.config.capacity and n <= cap // 4:
            new = max(self.config.capacity, cap // 2)
            self._relayout(self._occupied.nonzero().squeeze(1), new)

    def _state_std(self, heading_std: torch.Tensor) -> torch.Tensor:
        """``(n, 4)`` standard deviations (m, m, rad, m/s) of states with ``heading_std (n,)``: the
        configured position and speed deviations (as :meth:`EvalData.from_tracks
        <navintent_torch.evaluation.harness.EvalData.from_tracks>`) and the tracker's heading one."""
        n = heading_std.shape[0]
        pos = torch.full((n,), self.config.position_std, dtype=torch.float64, device=self.device)
        spd = torch.full((n,), self.config.speed_std, dtype=torch.float64, device=self.device)
        return torch.stack([pos, pos, heading_std.to(torch.float64), spd], -1).to(self.dtype)

    # -- time -----------------------------------------------------------------------------------
    def tick_time(self, n: int) -> float:
        """Time (s) of tick ``n``."""
        return self.t_origin + n * self.h

    def _advance(self, limit: float) -> None:
        """Process every tick before ``limit`` (s)."""
        while self.tick_time(self._next_tick) < limit:
            if self.num_present == 0:  # nothing to do until the next detection: skip the empty ticks
                n = max(self._next_tick, math.ceil((limit - self.t_origin) / self.h) - 1)
                while self.tick_time(n) >= limit and n > self._next_tick:
                    n -= 1
                while self.tick_time(n) < limit:
                    n += 1
                self.stats["ticks_skipped_empty"] += n - self._next_tick
                self._next_tick = n
                return
            self._tick(self._next_tick)

    def _count_gate(self, flags: dict) -> None:
        for key, stat in (
            ("gated", "detections_held_back"),
            ("reset", "gate_resets"),
            ("retracted", "gate_retractions"),
        ):
            if key in flags:
                self.stats[stat] += int(flags[key].sum())

    def _drop_unseen(self, now: float) -> None:
        """Drop the people last seen more than ``drop_after`` before ``now`` (s)."""
        cfg = self.config
        gone = self._occupied & (now - self._last_seen > cfg.drop_after)
        if bool(gone.any()):
            for pid in self._ids[gone].tolist():  # bookkeeping of dropped ids (bounded), not numerics
                self._dropped[pid] = None
                self._dropped.move_to_end(pid)
            while len(self._dropped) > cfg.reuse_memory:
                self._dropped.popitem(last=False)
            self._occupied &= ~gone
            self.stats["people_dropped"] += int(gone.sum())

    def _tick(self, n: int) -> None:
        T = self.tick_time(n)
        cfg = self.config
        self._drop_unseen(T)
        rows = self._occupied.nonzero().squeeze(1)
        self._next_tick = n + 1
        self.stats["ticks"] += 1
        if rows.numel() == 0:
            self._maybe_shrink()
            return
        out = self._tracker.tick(rows, T)
        first = out["first"]
        self._bank_tick(rows, T)
        for k in ("omega_clipped", "a_clipped", "v_clipped"):
            self.stats[k] += int(out[k].sum())
        C = self.capacity
        if self._belief is None:
            _, self._belief = self._filler(C)
        upd = torch.zeros(C, dtype=torch.bool, device=self.device)
        upd[rows[~first]] = True
        if bool(upd.any()):
            tr = self._tracker.t
            rng = SlotRNG(self._seeds, self._counters, active=upd)
            self._belief = self.model.update(
                self._belief,
                tr["prev_state"].to(self.dtype),
                tr["control"].to(self.dtype),
                mask=upd,
                generator=rng,
                state_std=self._state_std(tr["prev_heading_std"]),
                scene_goals=self.scene_goals,
            )
            self._counters = rng.counters
            self.stats["model_updates"] += 1
            self.stats["controls"] += int(upd.sum())
        new = rows[first]
        if new.numel():
            self._birth[new] = n
            seeds = torch.tensor(
                [person_seed(cfg.seed, pid, n) for pid in self._ids[new].tolist()],
                dtype=torch.int64,
                device=self.device,
            )
            self._seeds[new] = seeds
            self._fseeds[new] = torch.tensor(
                [forecast_seed(x) for x in seeds.tolist()], dtype=torch.int64, device=self.device
            )
            rng = SlotRNG(seeds, torch.zeros_like(seeds))
            b = self.model.init(
                self._tracker.t["state"][new].to(self.dtype),
                generator=rng,
                state_std=self._state_std(self._tracker.t["heading_std"][new]),
                scene_goals=self.scene_goals,
            )
            self._counters[new] = rng.counters
            self._belief = self._belief.put(new, b)
        self.last_tick = n
        self._maybe_shrink()

    def _bank_tick(self, rows: torch.Tensor, T: float) -> None:
        """Append each person's position at tick ``T`` to their bank window: the latest accepted
        detection since the last tick, moved to ``T`` with the tracker's velocity (itself within
        1 us of ``T``); NaN where none."""
        det = self._det[rows]
        dt = T - det[:, 0]
        vel = self._tracker.t["kf_x"][rows][:, :, 1]  # (n, 2) the tracker's velocity at T
        moved = det[:, 1:] + torch.where((dt.abs() < SAME_TIME)[:, None], torch.zeros_like(vel), dt[:, None] * vel)
        moved = torch.where(torch.isnan(det[:, :1]), torch.full_like(moved, math.nan), moved)
        self._recent[rows] = torch.cat([self._recent[rows, 1:], moved[:, None]], 1)
        self._det[rows] = math.nan

    def _record_detections(self, rows: torch.Tensor, t: float, xy: torch.Tensor, flags: dict) -> None:
        """Keep the detections the gate accepted as the people's latest (for the bank's window)."""
        ok = ~flags["gated"] if "gated" in flags else torch.ones(rows.numel(), dtype=torch.bool, device=self.device)
        r = rows[ok]
        if r.numel():
            self._det[r] = torch.cat(
                [torch.full((r.numel(), 1), t, dtype=torch.float64, device=self.device), xy[ok].to(torch.float64)], 1
            )

    # -- the public loop --------------------------------------------------------------------------
    def observe(self, t, ids, xy, heading=None, xy_std=None) -> None:
        """Detections at time ``t``.

        Args:
            t: the frame's time (s); frames must come in increasing time order (irregular
                spacing is normal). A frame not after the previous one is dropped and counted
                (``late="drop"``) or raises (``late="raise"``).
            ids: ``(N,)`` integer person ids (any subset of the people; N = 0 is an empty frame).
            xy: ``(N, 2)`` positions (m), world frame; a row with NaN/inf is ignored (counted in
                ``stats["nan_detections"]``) as a missed detection.
            heading: optional ``(N,)`` detected headings (rad; NaN: none), used where the
                person's speed gives no heading.
            xy_std: optional ``(N,)`` position standard deviations (m) of the detections
                (default ``config.meas_std``).

        Raises:
            ValueError: a non-finite ``t``, a repeated id, mismatched shapes, a bad ``xy_std``,
                or (``late="raise"``) a frame out of time order. Nothing is changed then.
        """
        t = _as_time(t)
        ids_t, xy_t, head_t, std_t = self._check_frame(ids, xy, heading, xy_std)
        N = int(ids_t.numel())
        if self.last_t is not None and t <= self.last_t:
            if self.config.late == "raise":
                raise ValueError(f"frame at t = {t!r} s is not after the previous frame (t = {self.last_t!r} s)")
            self.stats["late_frames"] += 1
            self.stats["late_detections"] += N
            return
        self.stats["frames"] += 1
        self.stats["detections"] += N
        if N == 0:
            self.stats["empty_frames"] += 1
        if self.t_origin is None:
            self.t_origin = t
        if self.last_t is not None and t - self.last_t > self.config.drop_after:
            self.stats["clock_jumps"] += 1
        self._advance(t - SAME_TIME)
        self._drop_unseen(t)  # a detection after more than drop_after unseen starts a new person
        ok = torch.isfinite(xy_t).all(-1)
        if not bool(ok.all()):
            self.stats["nan_detections"] += int((~ok).sum())
            ids_t, xy_t, head_t, std_t = ids_t[ok], xy_t[ok], head_t[ok], std_t[ok]
        if ids_t.numel():
            # which slot each detection belongs to: (N, C) comparison, no loop over people
            match = (ids_t[:, None] == self._ids[None, :]) & self._occupied[None, :]
            known = match.any(1)
            slots = match.to(torch.int8).argmax(1)
            old = slots[known]
            flags = self._tracker.measure(old, t, xy_t[known], std_t[known], head_t[known])
            self._count_gate(flags)
            self._record_detections(old, t, xy_t[known], flags)
            newcomers = ~known
            if bool(newcomers.any()):
                nid = ids_t[newcomers]
                rows = self._allocate(int(nid.numel()))
                for pid in nid.tolist():  # reuse bookkeeping (bounded dict), not numerics
                    if pid in self._dropped:
                        self.stats["ids_reused"] += 1
                        del self._dropped[pid]
                self._ids[rows] = nid
                self._occupied[rows] = True
                self._counters[rows] = 0
                self._recent[rows] = math.nan
                self._det[rows] = math.nan
                flags = self._tracker.start(rows, t, xy_t[newcomers], std_t[newcomers], head_t[newcomers])
                self._count_gate(flags)
                self._record_detections(rows, t, xy_t[newcomers], flags)
                self.stats["people_created"] += int(nid.numel())
                old = torch.cat([old, rows])
                # slots may have moved when the batch grew: find everyone again
                match = (ids_t[:, None] == self._ids[None, :]) & self._occupied[None, :]
                old = match.to(torch.int8).argmax(1)
            self._last_seen[old] = t
        self.last_t = t

    def flush(self) -> bool:
        """Process the model step at the last frame's time (within 1 us) if it is still pending
        (:meth:`predict` does this first; otherwise a step is processed when a later frame comes,
        so that every frame within 1 us of it counts). Returns whether a step was processed."""
        if self.last_t is None:
            return False
        n = self._next_tick
        self._advance(self.last_t + SAME_TIME)
        return self._next_tick != n and self.last_tick is not None and self.last_tick >= n

    def _check_frame(self, ids, xy, heading, xy_std):
        try:
            ids_t = torch.as_tensor(ids if not isinstance(ids, torch.Tensor) else ids.cpu())
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"ids must be a sequence of integer ids, got {type(ids).__name__}") from None
        ids_t = ids_t.reshape(-1) if ids_t.dim() <= 1 else ids_t
        if ids_t.dim() != 1:
            raise ValueError(f"ids must be (N,), got shape {tuple(ids_t.shape)}")
        if ids_t.numel() and (ids_t.is_floating_point() or ids_t.dtype == torch.bool):
            if ids_t.dtype == torch.bool or not bool((ids_t == ids_t.round()).all()):
                raise ValueError("ids must be integers")
        ids_t = ids_t.to(torch.int64).to(self.device)
        N = ids_t.numel()
        xy_t = torch.as_tensor(xy if not isinstance(xy, torch.Tensor) else xy.detach(), dtype=torch.float64)
        if N == 0 and xy_t.numel() == 0:
            xy_t = xy_t.reshape(0, 2)
        if tuple(xy_t.shape) != (N, 2):
            raise ValueError(f"xy must be ({N}, 2) for {N} ids, got {tuple(xy_t.shape)}")
        xy_t = xy_t.to(self.device)
        if N > 1:
            srt = torch.sort(ids_t).values
            rep = srt[1:] == srt[:-1]
            if bool(rep.any()):
                raise ValueError(f"person id {int(srt[1:][rep][0])} appears more than once in the frame")
        if heading is None:
            head_t = torch.full((N,), math.nan, dtype=torch.float64, device=self.device)
        else:
            head_t = torch.as_tensor(heading, dtype=torch.float64).reshape(-1).to(self.device)
            if head_t.numel() != N:
                raise ValueError(f"heading must be ({N},), got {head_t.numel()} values")
        if xy_std is None:
            std_t = torch.full((N,), self.config.meas_std, dtype=torch.float64, device=self.device)
        else:
            sd = torch.as_tensor(xy_std, dtype=torch.float64).reshape(-1).to(self.device)
            if sd.numel() == 1 and N != 1:
                sd = sd.expand(N)
            if sd.numel() != N:
                raise ValueError(f"xy_std must be ({N},) or a number, got {sd.numel()} values")
            if not bool((torch.isfinite(sd) & (sd > 0)).all()):
                raise ValueError("xy_std must be positive and finite (m)")
            std_t = sd
        return ids_t, xy_t, head_t, std_t

    def _rows(self, ids) -> torch.Tensor:
        """Slots of the people ``ids`` (None: everyone with a state), checked."""
        has_state = self._occupied & (self._tracker.t["steps"] > 0)
        if ids is None:
            return has_state.nonzero().squeeze(1)
        want = torch.as_tensor(ids, dtype=torch.int64).reshape(-1).to(self.device)
        match = (want[:, None] == self._ids[None, :]) & self._occupied[None, :]
        if not bool(match.any(1).all()):
            missing = want[~match.any(1)].tolist()
            raise KeyError(f"person(s) {missing} not present; present: {self.present_ids()}")
        rows = match.to(torch.int8).argmax(1)
        if not bool(has_state[rows].all()):
            raise KeyError(f"person(s) {want[~has_state[rows]].tolist()} have no state yet (first tick to come)")
        return rows

    def predict(self, ids=None, x_edges=None, y_edges=None) -> OnlinePrediction:
        """Forecasts at the horizons for ``ids`` (default: everyone with a state), from the last tick.

        One :meth:`HumanModel.predict <navintent_torch.inference.human_model.HumanModel.predict>` call
        for all of them. ``x_edges``, ``y_edges`` override the map grid given at construction.

        Returns:
            :class:`OnlinePrediction` (``P = 0`` rows before anyone has a state).

        Raises:
            KeyError: an id that is not present or has no state yet.
        """
        xe, ye = (
            (self.x_edges, self.y_edges) if x_edges is None and y_edges is None else self._check_edges(x_edges, y_edges)
        )
        self.flush()
        rows = self._rows(ids)
        P, K, M = int(rows.numel()), len(self.steps), self.model.forecast.n_particles
        pending = self._ids[self._occupied & (self._tracker.t["steps"] == 0)].tolist() if ids is None else []
        t0 = self.tick_time(self.last_tick) if self.last_tick is not None else math.nan
        dt, dev = self.dtype, self.device
        if P == 0:
            occ = None if xe is None else torch.zeros(0, K, xe.numel() - 1, ye.numel() - 1, dtype=dt, device=dev)
            return OnlinePrediction(
                [],
                t0,
                self.horizons,
                self.steps,
                torch.zeros(0, 4, dtype=dt, device=dev),
                torch.zeros(0, K, M, 4, dtype=dt, device=dev),
                torch.zeros(0, K, M, dtype=dt, device=dev),
                torch.zeros(0, K, 2, dtype=dt, device=dev),
                torch.zeros(0, K, 2, 2, dtype=dt, device=dev),
                occ,
                xe,
                ye,
                pending,
                torch.zeros(0, K, 2, dtype=dt, device=dev),
            )
        tr = self._tracker.t
        z = tr["state"][rows].to(dt)
        std = self._state_std(tr["heading_std"][rows])
        counters = (tr["steps"][rows] - 1) * FORECAST_COUNTER_STRIDE
        bel = self._belief.index(rows)
        recent = None  # the positions a forecast from measured positions starts from (HumanModel.predict)
        if self.model.forecast.start == "noise_bank":  # the window (fewer than two: the tracker's start)
            recent = self._recent[rows].to(dt)
        elif self.model.forecast.start == "last_step":  # the last two; at the first state the one twice
            w = self._recent[rows]
            first = (tr["steps"][rows] == 1)[:, None]
            recent = torch.stack([torch.where(first, w[:, -1], w[:, -2]), w[:, -1]], 1).to(dt)
        with torch.no_grad():
            preds = self.model.predict(
                z,
                bel,
                list(self.steps),
                generator=SlotRNG(self._fseeds[rows], counters),
                state_std=std,
                return_all_steps=False,
                recent_xy=recent,
                recent_dt=self.h,
            )
            parts = torch.stack([preds[k].states for k in self.steps], 1)  # (P, K, M, 4)
            log_w = torch.stack([preds[k].log_w for k in self.steps], 1)
            flat = ParticlePrediction(parts.reshape(P * K, M, 4), log_w.reshape(P * K, M))
            mean = flat.mean_xy().reshape(P, K, 2)
            point = mean if self.model.forecast.point == "mean" else self.model.point_xy(flat).reshape(P, K, 2)
            cov = flat.cov_xy().reshape(P, K, 2, 2)
            occ = None
            if xe is not None:
                occ = occupancy_grid(flat, xe.to(dt), ye.to(dt), bandwidth=self.config.bandwidth)
                occ = occ.reshape(P, K, xe.numel() - 1, ye.numel() - 1)
        return OnlinePrediction(
            self._ids[rows].tolist(),
            t0,
            self.horizons,
            self.steps,
            z,
            parts,
            log_w,
            mean,
            cov,
            occ,
            xe,
            ye,
            pending,
            point,
        )

    # -- inspection ---------------------------------------------------------------------------------
    def belief(self, ids=None) -> Belief:
        """The current :class:`~navintent_torch.inference.belief.Belief` of ``ids`` (default: everyone with a
        state), rows in the order of ``ids`` (or of :meth:`predict`'s ``ids``); a copy (after :meth:`flush`)."""
        self.flush()
        return self._belief.index(self._rows(ids)) if self._belief is not None else None

    def person(self, person_id: int) -> dict:
        """What the predictor holds about one person present: ``seed`` (their filter stream's),
        ``birth_tick``, ``steps`` (states so far), ``state`` (4,) and ``heading_std`` at the last tick,
        ``last_seen`` (s); after :meth:`flush`."""
        self.flush()
        rows = (self._ids == int(person_id)) & self._occupied
        if not bool(rows.any()):
            raise KeyError(f"person {person_id!r} not present; present: {self.present_ids()}")
        r = int(rows.nonzero()[0])
        tr = self._tracker.t
        return {
            "id": int(person_id),
            "seed": int(self._seeds[r]),
            "birth_tick": int(self._birth[r]),
            "steps": int(tr["steps"][r]),
            "state": tr["state"][r].clone(),
            "heading_std": float(tr["heading_std"][r]),
            "last_seen": float(self._last_seen[r]),
        }

    # -- persistence ---------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything the predictor knows (clock, slots, trackers, beliefs, random counters, stats),
        as plain tensors and numbers (``torch.save``-able); with the model's and the settings'
        descriptions, which :meth:`load_state_dict` checks."""
        b = None
        if self._belief is not None:
            b = {fl.name: getattr(self._belief, fl.name).clone() for fl in fields(self._belief)}
        return {
            "version": STATE_VERSION,
            "model": self.model.describe(),
            "config": asdict(self.config),
            "horizons": list(self.horizons),
            "dtype": str(self.dtype),
            "clock": {
                "t_origin": self.t_origin,
                "last_t": self.last_t,
                "next_tick": self._next_tick,
                "last_tick": self.last_tick,
            },
            "slots": {name.lstrip("_"): getattr(self, name).clone() for name in self._SLOT_FIELDS},
            "tracker": self._tracker.state_dict(),
            "belief": b,
            "belief_fields": self._bfields,
            "stats": dict(self.stats),
            "dropped_ids": list(self._dropped),
            "scene_goals": None if self.scene_goals is None else self.scene_goals.clone(),
        }

    def load_state_dict(self, sd: dict) -> None:
        """Restore a :meth:`state_dict` of a predictor with the same model, settings, horizons and dtype.

        Raises:
            ValueError: another version, model, configuration, horizons or dtype, or a malformed state.
        """
        if not isinstance(sd, dict) or sd.get("version") != STATE_VERSION:
            raise ValueError(
                f"not an OnlinePredictor state of version {STATE_VERSION} "
                f"(got version {sd.get('version') if isinstance(sd, dict) else type(sd).__name__})"
            )
        for key, mine in (
            ("model", self.model.describe()),
            ("config", asdict(self.config)),
            ("horizons", list(self.horizons)),
            ("dtype", str(self.dtype)),
        ):
            if sd[key] != mine:
                raise ValueError(
                    f"the saved predictor's {key} differs from this one's: saved {sd[key]!r}, here {mine!r}"
                )
        mine, saved = self.scene_goals, sd.get("scene_goals")
        if (mine is None) != (saved is None) or (mine is not None and not torch.equal(mine.cpu(), saved.cpu())):
            raise ValueError("the saved predictor's scene_goals differ from this one's")
        slots = sd["slots"]
        cap = int(sd["tracker"]["capacity"])
        for name in self._SLOT_FIELDS:
            v = slots[name.lstrip("_")]
            want = tuple(getattr(self, name).shape[1:])
            if v.shape[0] != cap or tuple(v.shape[1:]) != want:
                raise ValueError(
                    f"slot field {name.lstrip('_')} is {tuple(v.shape)}, expected {(cap, *want)} for capacity {cap}"
                )
        self._tracker.load_state_dict(sd["tracker"])
        for name in self._SLOT_FIELDS:
            setattr(self, name, slots[name.lstrip("_")].clone().to(self.device))
        if sd["belief"] is None:
            self._belief = None
        else:
            self._belief = Belief(**{k: v.clone().to(self.device) for k, v in sd["belief"].items()})
            if self._belief.batch_size != cap:
                raise ValueError(f"the saved belief has {self._belief.batch_size} rows for capacity {cap}")
        self._bfields = None if sd["belief_fields"] is None else list(sd["belief_fields"])
        c = sd["clock"]
        self.t_origin, self.last_t = c["t_origin"], c["last_t"]
        self._next_tick, self.last_tick = int(c["next_tick"]), c["last_tick"]
        self.stats = {k: int(sd["stats"].get(k, 0)) for k in _STAT_KEYS}
        self._dropped = OrderedDict((int(i), None) for i in sd["dropped_ids"])
