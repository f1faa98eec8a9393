"""Sizes of the benchmark runs (:class:`PerfConfig`, :data:`FULL`, :data:`QUICK`) and the
performance targets (:data:`TARGETS`).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PerfConfig", "FULL", "QUICK", "TARGETS"]


@dataclass(frozen=True)
class PerfConfig:
    """Sizes of a benchmark run.

    Attributes:
        batch_sizes: trajectories per filter update ``B``.
        n_goals: goal particles ``N_g``.
        reference_trajectories: most trajectories the ``B = 1`` reference loop is timed on.
        latency_particles: forecast particles ``M`` of the latency case.
        horizon_s: forecast horizon (s) of the latency case.
        latency_repeats: timed steps of the latency case (after ``warmup``).
        latency_people: people tracked together (one batch) in the latency case; 1 must be among them.
        bf_steps: horizons ``k`` of the exact prediction.
        bf_repeats: timed calls per horizon.
        memory_batch: ``B`` of the peak-memory case.
        lookup_batch: ``B`` of the look-up bound.
        scaling_batch: ``B`` of the ``N_g`` sweep.
        scaling_goals: ``N_g`` values of the sweep.
        scaling_particles: ``M`` values of the forecast sweep (one person, ``horizon_s``).
        warmup: untimed calls before each measurement.
        repeats: timed calls (steps) per measurement.
        seed: of the synthetic data and the filter's random streams.
        online_people: people in view in the streaming predictor's latency case.
        online_particles: forecast particles ``M`` of the streaming cases.
        online_frames: timed frames (observe + predict ``horizon_s`` ahead) per thread count.
        online_warmup_frames: untimed frames before them (the people's tracks and beliefs start).
        online_memory_s: simulated length (s) of the streaming memory case.
        online_memory_people: people in view on average in it (coming and going).
        online_memory_stay_s: mean time (s) a person stays in it.
        online_memory_predict_every: frames between forecasts in it (every frame is observed).
        online_memory_sample_s: simulated time (s) between memory samples.
    """

    batch_sizes: tuple[int, ...] = (1, 64, 1024, 4096)
    n_goals: int = 50
    reference_trajectories: int = 64
    latency_particles: int = 200
    horizon_s: float = 3.0
    latency_repeats: int = 100
    latency_people: tuple[int, ...] = (1, 10)
    bf_steps: tuple[int, ...] = (1, 2, 3)
    bf_repeats: int = 3
    memory_batch: int = 1024
    lookup_batch: int = 1024
    scaling_batch: int = 64
    scaling_goals: tuple[int, ...] = (10, 25, 50, 100, 200)
    scaling_particles: tuple[int, ...] = (50, 100, 200, 400, 800, 1600)
    warmup: int = 2
    repeats: int = 9
    seed: int = 0
    online_people: int = 50
    online_particles: int = 200
    online_frames: int = 40
    online_warmup_frames: int = 16
    online_memory_s: float = 600.0
    online_memory_people: int = 30
    online_memory_stay_s: float = 30.0
    online_memory_predict_every: int = 10
    online_memory_sample_s: float = 30.0

    def __post_init__(self):
        for name in ("batch_sizes", "scaling_goals", "scaling_particles", "bf_steps", "latency_people"):
            v = getattr(self, name)
            if len(v) == 0 or any(int(b) < 1 for b in v):
                raise ValueError(f"{name} must be positive integers, got {v}")
        for name in (
            "n_goals",
            "reference_trajectories",
            "latency_particles",
            "latency_repeats",
            "bf_repeats",
            "memory_batch",
            "lookup_batch",
            "scaling_batch",
            "repeats",
            "online_people",
            "online_particles",
            "online_frames",
            "online_memory_people",
            "online_memory_predict_every",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.warmup < 0:
            raise ValueError(f"warmup must be >= 0, got {self.warmup}")
        if not self.horizon_s > 0:
            raise ValueError(f"horizon_s must be positive, got {self.horizon_s}")
        if self.online_warmup_frames < 0:
            raise ValueError(f"online_warmup_frames must be >= 0, got {self.online_warmup_frames}")
        for name in ("online_memory_s", "online_memory_stay_s", "online_memory_sample_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if 1 not in self.latency_people:
            raise ValueError(f"latency_people must include 1 (the one-person latency), got {self.latency_people}")
        if self.lookup_batch not in self.batch_sizes:
            raise ValueError(f"lookup_batch {self.lookup_batch} must be one of batch_sizes {self.batch_sizes}")


FULL = PerfConfig()
"""The sizes of issue 7."""

QUICK = PerfConfig(
    batch_sizes=(1, 8),
    n_goals=10,
    reference_trajectories=4,
    latency_particles=50,
    latency_repeats=5,
    latency_people=(1, 2),
    bf_repeats=1,
    memory_batch=8,
    lookup_batch=8,
    scaling_batch=4,
    scaling_goals=(5, 10),
    scaling_particles=(20, 50),
    warmup=1,
    repeats=2,
    online_people=4,
    online_particles=20,
    online_frames=3,
    online_warmup_frames=3,
    online_memory_s=20.0,
    online_memory_people=4,
    online_memory_stay_s=4.0,
    online_memory_predict_every=5,
    online_memory_sample_s=5.0,
)
"""A tiny run (seconds, small table) that produces every figure: for tests."""

TARGETS = {
    "speedup_at_1024": (">=", 20.0, "batched update at B = 1024 vs the B = 1 reference loop"),
    "latency_median_ms": (
        "<=",
        20.0,
        "one person: update + 3 s PF prediction (M = 200), median, on one core (one thread)",
    ),
    "lookup_ratio": (">=", 0.5, "TTR look-ups per second inside the filter / look-up alone, B = 1024"),
    "peak_memory_mb": ("<", 2048.0, "peak resident memory of the B = 1024 case"),
    "online_median_ms": (
        "<=",
        100.0,
        "streaming predictor, 50 people in view: observe + predict 3 s ahead (M = 200) per frame, median, 2 threads",
    ),
}
"""Targets of issue 7 and, for the streaming predictor, issue 15 (on 2 CPU cores, full sizes, default
table): name -> (comparison, bound, meaning)."""
