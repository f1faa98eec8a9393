"""Performance benchmark: ``navintent bench --out FILE.json``.

Measures, in one run on the machine at hand (wall-clock ``time.perf_counter``,
after warm-up calls, medians of repeated calls), on synthetic people walking to
goals (:func:`~navintent_torch.synth.make_dataset`, continuous controls):

* **update**: filter update throughput in trajectory-steps per second for each
  batch size ``B`` (``N_g`` goal particles, the filter's 2 betas and 2 gammas,
  35 controls), and the same work done by the **reference path**: the same
  :meth:`~navintent_torch.filter.IntentFilter.update` with ``B = 1`` in a Python
  loop over the trajectories. The reference is timed on the first
  ``min(B, reference_trajectories)`` trajectories of the batch and scaled (its
  cost per trajectory-step does not depend on ``B``); with per-trajectory random
  streams (:class:`~navintent_torch.filter.TrajectoryRNG`) it computes the
  same beliefs, and the largest difference of the joint probabilities is
  reported (``reference_max_abs_diff``) to show that it is the same work.
* **latency** of one person: one update plus a particle forecast
  (:func:`~navintent_torch.predict.predict_pf`, ``M`` particles) ``horizon_s``
  seconds ahead (all steps returned), median and 95th percentile over
  consecutive steps of a walk, at the run's threads (``latency_ms``) and on one
  core, i.e. one thread (``latency_per_core_ms``, the figure of the target:
  people per core); the same for several people in one batched
  call (``latency_people_ms``); ``people_realtime`` is how many people one
  process serves within one step of ``h = 0.2`` s, one at a time or batched.
* **bf_ms**: the exact prediction (:func:`~navintent_torch.predict.predict_bf`)
  for ``k = 1, 2, 3`` steps, one person.
* **peak_memory_mb**: peak resident memory (``getrusage`` ``ru_maxrss``) of a
  child process that loads the table and the data and runs only the filter
  updates of the ``memory_batch`` case (``B = 1024``); the child's memory
  before the first update is reported beside it.
* **scaling**: update time against ``B`` and against ``N_g``, and forecast time
  against ``M``, plotted (log-log) in ``<out stem>_scaling.png``.
* **lookup bound**: TTR look-ups per second achieved inside the filter at
  ``B = lookup_batch`` (``B N_g U`` look-ups per update over the update time,
  i.e. counting only the look-ups, not the rest of the update) over the rate of
  the look-up alone: the filter's look-up routine
  (:meth:`~navintent_torch.ttr.TTRTable.lookup_product`, the successors of a
  state under the 7 turn rates x 5 accelerations, on whichever backend the
  filter uses) on ``B N_g`` random goal-frame states, uniform over the grid box:
  ``lookup_ratio``. Beside it the point-wise look-up
  (:meth:`~navintent_torch.ttr.TTRTable.forward`, ``grid_sample``, on as many
  independent random states), the rate of the filter's own look-up call
  (:meth:`~navintent_torch.value.QFunction.ttr_next`) alone on its states, and
  its share of the update time.

The JSON also holds the machine (cores, CPU model, torch version, threads, the
load average before and after, and which successor look-up ran: the fused C++
kernel of :mod:`navintent_torch.fused` or ``grid_sample``), the settings, the targets of issue 7 with
whether they were met, and the top operators of one profiled update.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

__all__ = ["BenchSettings", "FULL", "QUICK", "run_bench", "add_bench", "main_from_args", "TARGETS"]


@dataclass(frozen=True)
class BenchSettings:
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

    def __post_init__(self):
        for name in ("batch_sizes", "scaling_goals", "scaling_particles", "bf_steps", "latency_people"):
            v = getattr(self, name)
            if len(v) == 0 or any(int(b) < 1 for b in v):
                raise ValueError(f"{name} must be positive integers, got {v}")
        for name in ("n_goals", "reference_trajectories", "latency_particles", "latency_repeats", "bf_repeats",
                     "memory_batch", "lookup_batch", "scaling_batch", "repeats"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.warmup < 0:
            raise ValueError(f"warmup must be >= 0, got {self.warmup}")
        if not self.horizon_s > 0:
            raise ValueError(f"horizon_s must be positive, got {self.horizon_s}")
        if 1 not in self.latency_people:
            raise ValueError(f"latency_people must include 1 (the one-person latency), got {self.latency_people}")
        if self.lookup_batch not in self.batch_sizes:
            raise ValueError(f"lookup_batch {self.lookup_batch} must be one of batch_sizes {self.batch_sizes}")


FULL = BenchSettings()
"""The sizes of issue 7."""

QUICK = BenchSettings(batch_sizes=(1, 8), n_goals=10, reference_trajectories=4, latency_particles=50,
                      latency_repeats=5, latency_people=(1, 2), bf_repeats=1, memory_batch=8, lookup_batch=8, scaling_batch=4,
                      scaling_goals=(5, 10), scaling_particles=(20, 50), warmup=1, repeats=2)
"""A tiny run (seconds, small table) that produces every figure: for tests."""

TARGETS = {
    "speedup_at_1024": (">=", 20.0, "batched update at B = 1024 vs the B = 1 reference loop"),
    "latency_median_ms": ("<=", 20.0, "one person: update + 3 s PF prediction (M = 200), median, on one core "
                                      "(one thread)"),
    "lookup_ratio": (">=", 0.5, "TTR look-ups per second inside the filter / look-up alone, B = 1024"),
    "peak_memory_mb": ("<", 2048.0, "peak resident memory of the B = 1024 case"),
}
"""Targets of issue 7 (on 2 CPU cores, full sizes, default table): name -> (comparison, bound, meaning)."""


# -- timing helpers ----------------------------------------------------------------
def _timed(fn, warmup: int, repeats: int) -> list[float]:
    """Seconds of ``repeats`` calls of ``fn()`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _percentile(xs: list[float], q: float) -> float:
    """The ``q``-quantile (0..1) of ``xs`` by linear interpolation between order statistics."""
    s = sorted(xs)
    if len(s) == 1:
        return s[0]
    pos = q * (len(s) - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (pos - lo) * (s[hi] - s[lo])


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _machine(threads: int) -> dict:
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        affinity = os.cpu_count()
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {"cpu_count": os.cpu_count(), "cores_available": affinity, "cpu_model": _cpu_model(),
            "platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
            "threads": threads, "interop_threads": torch.get_num_interop_threads(),
            "env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OMP_WAIT_POLICY")},
            "loadavg_start": load}


# -- the workload ----------------------------------------------------------------
class _Workload:
    """The table, policy and synthetic trajectories shared by every measurement."""

    def __init__(self, table, settings: BenchSettings, progress: bool):
        from .policy import BoltzmannPolicy
        from .synth import make_dataset
        from .value import QFunction
        self.table = table
        self.settings = settings
        self.policy = BoltzmannPolicy(QFunction(table))
        h = self.policy.q.h
        n = max(max(settings.batch_sizes), settings.memory_batch, settings.scaling_batch)
        steps = settings.warmup + settings.repeats + 1
        with torch.no_grad():
            # short walks, goals far enough that few arrive before the timed steps
            self.data = make_dataset(n, settings.seed, policy=self.policy, t_max=steps * h, min_goal_distance=4.0)
            # long walks for the latency case (restarted when they end)
            self.walk = make_dataset(max(settings.latency_people), settings.seed + 1, policy=self.policy,
                                     fixed=(10.0, 0.99), region=10.0, min_goal_distance=6.0,
                                     t_max=max(8.0, (settings.latency_repeats + settings.warmup + 2) * h))
        self.h = h

    def filt(self, n_goals: int):
        from .filter import FilterConfig, IntentFilter
        return IntentFilter(self.policy, FilterConfig(n_goals=n_goals))

    def slice(self, B: int):
        """``states (B, T+1, 4)``, ``controls (B, T, 2)``, ``mask (B, T)`` of the first ``B`` trajectories."""
        d = self.data
        return d.states[:B], d.controls[:B], d.mask[:B]


def _warm_up(w: _Workload) -> None:
    """Untimed first calls (allocator, caches, lazy initialisation) before any measurement."""
    from .filter import TrajectoryRNG
    from .predict import predict_pf
    states, controls, mask = w.slice(min(64, w.data.states.shape[0]))
    filt = w.filt(w.settings.n_goals)
    with torch.no_grad():
        rng = TrajectoryRNG.from_seed(0, states.shape[0])
        belief = filt.init(states[:, 0], rng)
        for t in range(2):
            belief = filt.update(belief, states[:, t], controls[:, t], mask[:, t], rng)
        predict_pf(w.policy, states[:1, 2], belief.index([0]), 2, n_particles=w.settings.latency_particles,
                   generator=torch.Generator().manual_seed(0))


def _update_case(w: _Workload, B: int, n_goals: int, with_reference: bool, alone=None):
    """Time the batched update (and the ``B = 1`` loop, and ``alone()``) over consecutive steps.

    The measurements are interleaved step by step (batched update, then the reference loop on
    the same step, then ``alone``), so that a slow spell of the machine falls on both sides of
    a ratio; ratios are medians of the per-step ratios."""
    from .filter import TrajectoryRNG
    s = w.settings
    states, controls, mask = w.slice(B)
    filt = w.filt(n_goals)
    seed = s.seed + 17
    out = {}
    n = min(B, s.reference_trajectories)
    with torch.no_grad():
        rng = TrajectoryRNG.from_seed(seed, B)
        belief = filt.init(states[:, 0], rng)
        if with_reference:
            streams = [TrajectoryRNG.from_seed(seed, B).index([b]) for b in range(n)]
            beliefs = [filt.init(states[b:b + 1, 0], streams[b]) for b in range(n)]
        times, rtimes, atimes = [], [], []
        for t in range(s.warmup + s.repeats):
            t0 = time.perf_counter()
            belief = filt.update(belief, states[:, t], controls[:, t], mask[:, t], rng)
            dt = time.perf_counter() - t0
            if with_reference:
                t0 = time.perf_counter()
                for b in range(n):  # the reference path: one trajectory at a time
                    beliefs[b] = filt.update(beliefs[b], states[b:b + 1, t], controls[b:b + 1, t],
                                             mask[b:b + 1, t], streams[b])
                rt = time.perf_counter() - t0
            if alone is not None:
                t0 = time.perf_counter()
                alone()
                at = time.perf_counter() - t0
            if t >= s.warmup:
                times.append(dt)
                if with_reference:
                    rtimes.append(rt)
                if alone is not None:
                    atimes.append(at)
        med = statistics.median(times)
        out.update(batched_step_ms=1e3 * med, batched_steps_per_s=B / med,
                   batched_step_ms_each=[1e3 * x for x in times])
        if alone is not None:
            out.update(alone_ms=1e3 * statistics.median(atimes), alone_ms_each=[1e3 * x for x in atimes],
                       alone_over_update=statistics.median([a / b for a, b in zip(atimes, times)]))
        if not with_reference:
            return out, belief
        rmed = statistics.median(rtimes)
        ref_p = torch.cat([bel.log_w for bel in beliefs], 0).exp()
        diff = float((ref_p - belief.log_w[:n].exp()).abs().max())
        out.update(reference_steps_per_s=n / rmed, reference_trajectories_timed=n,
                   reference_step_ms_per_trajectory=1e3 * rmed / n,
                   reference_loop_ms_each=[1e3 * x for x in rtimes],
                   speedup=statistics.median([(B / b) / (n / r) for b, r in zip(times, rtimes)]),
                   reference_max_abs_diff=diff)
    return out, belief


def _latency_case(w: _Workload, n_particles: int, repeats: int, warmup: int, people: int = 1):
    """Update + PF forecast of ``people`` people (one batch) at consecutive steps; per-call seconds.

    The walks restart (untimed) when the shortest of them ends."""
    from .filter import TrajectoryRNG
    from .predict import predict_pf
    s = w.settings
    filt = w.filt(s.n_goals)
    k = max(1, round(s.horizon_s / w.h))
    walk = w.walk
    states, controls = walk.states[:people], walk.controls[:people]
    length = int(walk.lengths[:people].min())
    gen = torch.Generator().manual_seed(s.seed + 5)
    times = []
    with torch.no_grad():
        rng = TrajectoryRNG.from_seed(s.seed + 3, people)
        belief = filt.init(states[:, 0], rng)
        t = 0
        for i in range(warmup + repeats):
            if t >= length:  # a walk ended: start them again (untimed)
                belief, t = filt.init(states[:, 0], rng), 0
            t0 = time.perf_counter()
            belief = filt.update(belief, states[:, t], controls[:, t], generator=rng)
            z = states[:, t + 1]
            predict_pf(w.policy, z, belief, k, n_particles=n_particles, generator=gen, return_all_steps=True)
            dt = time.perf_counter() - t0
            if i >= warmup:
                times.append(dt)
            t += 1
    return times, belief, z, k


def _pf_only(w: _Workload, belief, z, n_particles: int, k: int):
    from .predict import predict_pf
    gen = torch.Generator().manual_seed(w.settings.seed + 7)
    with torch.no_grad():
        return _timed(lambda: predict_pf(w.policy, z, belief, k, n_particles=n_particles, generator=gen,
                                         return_all_steps=True), w.settings.warmup, w.settings.repeats)


def _bf_case(w: _Workload, belief, z, k: int):
    from .predict import predict_bf
    s = w.settings
    with torch.no_grad():
        return _timed(lambda: predict_bf(w.policy, z, belief, k), 1, s.bf_repeats)


def _pointwise_fn(w: _Workload, n: int):
    """A callable running ``table(states)`` (point-wise, ``grid_sample``) on ``n`` random goal-frame
    states, uniform over the grid box."""
    st = w.table.settings
    g = torch.Generator().manual_seed(w.settings.seed + 11)
    dtype = w.table.values.dtype

    def u(lo, hi):
        return lo + (hi - lo) * torch.rand(n, generator=g, dtype=dtype)

    z = torch.stack([u(-st.extent, st.extent), u(-st.extent, st.extent), u(-math.pi, math.pi), u(0.0, st.v_max)],
                    -1)

    def run():
        with torch.no_grad():
            return w.table(z)
    return run


def _lookup_alone(w: _Workload, n: int) -> list[float]:
    """Seconds of ``table(states)`` on ``n`` random goal-frame states, uniform over the grid box."""
    return _timed(_pointwise_fn(w, n), w.settings.warmup, w.settings.repeats)


def _lookup_alone_product_fn(w: _Workload, n_states: int):
    """A callable that runs the filter's look-up routine alone on ``n_states`` random goal-frame
    states (uniform over the grid box): ``table.lookup_product`` with the successor headings and
    speeds of the policy's product control set, or the point-wise look-up for another control set."""
    if not w.policy.q._product:
        return _pointwise_fn(w, n_states * w.policy.controls.shape[0])
    st = w.table.settings
    q = w.policy.q
    g = torch.Generator().manual_seed(w.settings.seed + 13)
    dtype = w.table.values.dtype

    def u(lo, hi, *shape):
        return lo + (hi - lo) * torch.rand(shape or (n_states,), generator=g, dtype=dtype)

    x, y = u(-st.extent, st.extent), u(-st.extent, st.extent)
    th = u(-math.pi, math.pi)[:, None] + q.h * q._omegas.to(dtype)
    v = (u(0.0, st.v_max)[:, None] + q.h * q._accels.to(dtype)).clamp(0.0, st.v_max)
    def run():
        with torch.no_grad():
            return w.table.lookup_product(x, y, th, v)
    return run


def _profile_update(w: _Workload, B: int, n_goals: int, top: int = 10) -> list[dict]:
    """Self CPU time of the top operators of one update at ``B`` (torch.profiler)."""
    from torch.profiler import ProfilerActivity, profile
    from .filter import TrajectoryRNG
    states, controls, mask = w.slice(B)
    filt = w.filt(n_goals)
    with torch.no_grad():
        rng = TrajectoryRNG.from_seed(w.settings.seed, B)
        belief = filt.init(states[:, 0], rng)
        belief = filt.update(belief, states[:, 0], controls[:, 0], mask[:, 0], rng)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            filt.update(belief, states[:, 1], controls[:, 1], mask[:, 1], rng)
    rows = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in rows) or 1.0
    return [{"op": e.key, "self_ms": e.self_cpu_time_total / 1e3, "share": e.self_cpu_time_total / total,
             "calls": e.count} for e in rows[:top]]


# -- peak memory in a child process -------------------------------------------------------
def _rss_mb() -> float:
    """Current resident memory (MB) of this process (Linux ``/proc``), else the peak so far."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except (OSError, ValueError, IndexError):
        return _peak_rss_mb()


def _peak_rss_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2 ** 20 if sys.platform == "darwin" else peak / 1024.0  # bytes on macOS, KiB on Linux


def _memory_child(spec_path: str) -> dict:
    """Run only the updates of the memory case described in ``spec_path`` (see :func:`_memory_case`)."""
    from .filter import FilterConfig, IntentFilter, TrajectoryRNG
    from .policy import BoltzmannPolicy
    from .ttr import TTRTable
    from .value import QFunction
    spec = torch.load(spec_path, weights_only=True)
    torch.set_num_threads(int(spec["threads"]))
    table = TTRTable.load(spec["table"])
    filt = IntentFilter(BoltzmannPolicy(QFunction(table)), FilterConfig(n_goals=int(spec["n_goals"])))
    states, controls, mask = spec["states"], spec["controls"], spec["mask"]
    B = states.shape[0]
    with torch.no_grad():
        rng = TrajectoryRNG.from_seed(int(spec["seed"]), B)
        belief = filt.init(states[:, 0], rng)
        before = _rss_mb()
        for t in range(int(spec["steps"])):
            belief = filt.update(belief, states[:, t], controls[:, t], mask[:, t], rng)
    return {"batch": B, "peak_memory_mb": _peak_rss_mb(), "before_updates_mb": before}


def _memory_case(w: _Workload, B: int, threads: int) -> dict:
    states, controls, mask = w.slice(B)
    steps = min(w.settings.warmup + w.settings.repeats, controls.shape[1])
    with tempfile.TemporaryDirectory(prefix="navintent-bench-") as tmp:
        table_path = Path(tmp) / "table.pt"
        w.table.save(table_path)
        spec = {"table": str(table_path), "states": states.clone(), "controls": controls.clone(),
                "mask": mask.clone(), "n_goals": w.settings.n_goals, "threads": threads,
                "seed": w.settings.seed, "steps": steps}
        spec_path = Path(tmp) / "spec.pt"
        torch.save(spec, spec_path)
        proc = subprocess.run([sys.executable, "-m", "navintent_torch.bench", "--_memory-child", str(spec_path)],
                              capture_output=True, text=True, cwd=str(Path(__file__).resolve().parent.parent))
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"the peak-memory child process failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    res = json.loads(lines[-1][len("RESULT "):])
    res["steps"] = steps
    res["method"] = ("ru_maxrss of a child process that loads the table and the data and runs only "
                     f"{steps} filter updates at B = {B}")
    return res


# -- the plot ----------------------------------------------------------------------------
def _plot(result: dict, path: Path) -> Path:
    from .plotting import make_figure, save_figure
    sc = result["scaling"]
    fig, axes = make_figure(1, 3, figsize=(13.0, 3.8))
    panels = [
        (axes[0], sc["batch"]["values"], sc["batch"]["ms"], "trajectories B", "update time (ms)",
         f"filter update, N_g = {result['settings']['n_goals']}"),
        (axes[1], sc["goals"]["values"], sc["goals"]["ms"], "goal particles N_g", "update time (ms)",
         f"filter update, B = {sc['goals']['batch']}"),
        (axes[2], sc["particles"]["values"], sc["particles"]["ms"], "forecast particles M", "forecast time (ms)",
         f"PF forecast, {sc['particles']['horizon_steps']} steps, one person"),
    ]
    from matplotlib.ticker import NullFormatter, ScalarFormatter
    for ax, xs, ys, xl, yl, title in panels:
        ax.loglog(xs, ys, "o-", label="measured")
        # linear growth through the largest point, for reference
        ax.loglog(xs, [ys[-1] * x / xs[-1] for x in xs], ":", color="gray", label="linear")
        ax.set_xticks(xs)
        for axis in (ax.xaxis, ax.yaxis):
            axis.set_major_formatter(ScalarFormatter())
            axis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_title(title, fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"navintent bench: {result['machine']['cpu_model']}, {result['machine']['threads']} thread(s), "
                 f"torch {result['machine']['torch']}", fontsize=9)
    return save_figure(fig, path)


# -- the whole run ----------------------------------------------------------------------
def _targets(result: dict) -> dict:
    values = {"speedup_at_1024": result["update"].get("1024", {}).get("speedup"),
              "latency_median_ms": result["latency_per_core_ms"]["median"],
              "lookup_ratio": result["lookup_ratio"],
              "peak_memory_mb": result["peak_memory_mb"] if result["peak_memory_batch"] == 1024 else None}
    out = {}
    for name, (op, bound, meaning) in TARGETS.items():
        v = values[name]
        met = None if v is None else {">=": v >= bound, "<=": v <= bound, "<": v < bound}[op]
        out[name] = {"value": v, "target": f"{op} {bound:g}", "met": met, "meaning": meaning}
    return out


def run_bench(out_path, quick: bool = False, table=None, progress: bool = True, preset: str | None = None,
              threads: int | None = None, settings: BenchSettings | None = None) -> dict:
    """Run the benchmark, write the JSON (and the scaling plot beside it), return the result.

    Args:
        out_path: the JSON file to write; the plot goes to ``<stem>_scaling.png`` beside it.
        quick: tiny sizes (:data:`QUICK`) on the ``small`` table, for tests.
        table: the :class:`~navintent_torch.ttr.TTRTable` to use; default the
            cached table of ``preset``.
        progress: show a tqdm bar over the measurements.
        preset: table preset (``small`` or ``default``); default ``small`` when
            ``quick``, else ``default`` (built and cached on first use, minutes).
        threads: torch intra-op threads for the run (restored afterwards);
            ``None`` keeps the current setting.
        settings: the sizes; default :data:`QUICK` or :data:`FULL`.

    Returns:
        The result dict (see the module docstring), as written to ``out_path``.
    """
    from tqdm.auto import tqdm
    from .ttr import PRESETS, load_or_build
    out_path = Path(out_path)
    if out_path.suffix.lower() != ".json":
        raise ValueError(f"the output must be a .json file, got {out_path}")
    if settings is None:
        settings = QUICK if quick else FULL
    if preset is None:
        preset = "small" if quick else "default"
    if preset not in PRESETS:
        raise ValueError(f"unknown table preset {preset!r}; choose one of {sorted(PRESETS)}")
    if threads is not None and int(threads) < 1:
        raise ValueError(f"threads must be positive, got {threads}")
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        if table is None:
            table = load_or_build(PRESETS[preset], progress=progress)
            table_name = preset
        else:
            table_name = "given"
        result = _run(out_path, table, settings, progress, tqdm)
        result["settings"]["table"] = {"preset": table_name, "shape": list(table.settings.shape),
                                       "key": table.settings.key(), "dtype": str(table.values.dtype).replace("torch.", "")}
        result["settings"]["quick"] = bool(quick)
    finally:
        torch.set_num_threads(old_threads)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    plot = _plot(result, out_path.with_name(out_path.stem + "_scaling.png"))
    result["plot"] = plot.name
    tmp = out_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, out_path)
    return result


def _run(out_path: Path, table, s: BenchSettings, progress: bool, tqdm) -> dict:
    threads = torch.get_num_threads()
    result = {"machine": _machine(threads), "settings": asdict(s)}
    stages = (["data"] + [f"update B={B}" for B in s.batch_sizes] + ["latency", "bf", "lookup alone",
              "scaling N_g", "scaling M", "memory", "profile"])
    bar = tqdm(total=len(stages), desc="bench", disable=not progress)

    def stage(name):
        bar.set_postfix_str(name)

    stage("data")
    w = _Workload(table, s, progress=False)
    U = w.policy.controls.shape[0]
    result["settings"]["controls"] = U
    result["settings"]["betas"] = list(w.filt(1).config.betas)
    result["settings"]["gammas"] = list(w.filt(1).config.gammas)
    bar.update(1)

    _warm_up(w)  # also builds (or loads) the fused look-up
    from .fused import filter_terms_available, successor_lookup_available
    result["machine"]["lookup_backend"] = ("fused C++ kernel (navintent_torch.fused)"
                                           if successor_lookup_available(w.table) else "grid_sample")
    result["machine"]["bayes_step_backend"] = ("fused C++ kernel (navintent_torch.fused.filter_terms)"
                                               if filter_terms_available(w.policy) else "tensor operations")
    update = {}
    for B in s.batch_sizes:
        stage(f"update B={B}")
        alone = _lookup_alone_product_fn(w, B * s.n_goals) if B == s.lookup_batch else None
        fig, belief = _update_case(w, B, s.n_goals, with_reference=True, alone=alone)
        fig["lookups_per_update"] = B * s.n_goals * U
        update[str(B)] = fig
        if B == s.lookup_batch:
            lookup_belief = belief
        bar.update(1)
    result["update"] = update

    stage("latency")
    times, belief1, z1, k = _latency_case(w, s.latency_particles, s.latency_repeats, s.warmup, 1)
    med = statistics.median(times)
    result["latency_ms"] = {"median": 1e3 * med, "p95": 1e3 * _percentile(times, 0.95), "min": 1e3 * min(times),
                            "max": 1e3 * max(times), "calls": len(times), "particles": s.latency_particles,
                            "horizon_steps": k, "horizon_s": k * w.h, "goals": s.n_goals}
    # the target is per core: the same case on one thread (small tensors gain nothing from
    # more threads, and waking them costs)
    if threads > 1:
        torch.set_num_threads(1)
        try:
            t1, _, _, _ = _latency_case(w, s.latency_particles, s.latency_repeats, s.warmup, 1)
        finally:
            torch.set_num_threads(threads)
    else:
        t1 = times
    result["latency_per_core_ms"] = {"median": 1e3 * statistics.median(t1), "p95": 1e3 * _percentile(t1, 0.95),
                                     "min": 1e3 * min(t1), "max": 1e3 * max(t1), "calls": len(t1), "threads": 1}
    realtime = {"one_at_a_time": w.h / med}
    together = {}
    for P in s.latency_people:
        if P == 1:
            continue
        tp, _, _, _ = _latency_case(w, s.latency_particles, s.latency_repeats, s.warmup, P)
        mp = statistics.median(tp)
        together[str(P)] = {"median": 1e3 * mp, "p95": 1e3 * _percentile(tp, 0.95)}
        realtime[f"batched_{P}"] = P * w.h / mp
    result["latency_people_ms"] = together
    result["people_realtime"] = {"per_process": max(realtime.values()), **realtime,
                                 "per_core_one_at_a_time": w.h / statistics.median(t1), "step_s": w.h,
                                 "threads": threads,
                                 "note": "people whose update + forecast fit in one step of h s in one process: "
                                         "one at a time (B = 1 calls) or P people per batched call"}
    bar.update(1)

    stage("bf")
    result["bf_ms"] = {str(k): 1e3 * statistics.median(_bf_case(w, belief1, z1, k)) for k in s.bf_steps}
    bar.update(1)

    stage("lookup alone")
    LB = s.lookup_batch
    n_lookups = LB * s.n_goals * U
    pointwise = statistics.median(_lookup_alone(w, n_lookups))
    fig = update[str(LB)]
    alone = 1e-3 * fig.pop("alone_ms")  # timed step by step beside the batched update
    alone_each = fig.pop("alone_ms_each")
    step_s = 1e-3 * fig["batched_step_ms"]
    in_filter = n_lookups / step_s
    z_lb = w.slice(LB)[0][:, s.warmup + s.repeats]
    with torch.no_grad():
        ttr_next = statistics.median(_timed(lambda: w.policy.q.ttr_next(z_lb[:, None], lookup_belief.goals),
                                            s.warmup, s.repeats))
    result["lookup"] = {"batch": LB, "lookups": n_lookups, "alone_per_s": n_lookups / alone,
                        "alone_ms": 1e3 * alone, "pointwise_alone_per_s": n_lookups / pointwise,
                        "in_filter_per_s": in_filter,
                        "ttr_next_per_s": n_lookups / ttr_next, "ttr_next_share_of_update": ttr_next / step_s,
                        "backend": result["machine"]["lookup_backend"], "alone_ms_each": alone_each,
                        "update_ms_each": fig["batched_step_ms_each"],
                        "note": "in_filter counts only the B N_g U look-ups of an update, over the whole update time; "
                                "lookup_ratio is the median over the timed steps of (time of the look-up alone / "
                                "time of the update), both timed on the same step; "
                                "alone is the filter's look-up routine (TTRTable.lookup_product: successors under "
                                "the product control set) on B N_g random goal-frame states (uniform over the grid); "
                                "pointwise_alone is TTRTable.forward (grid_sample) on B N_g U independent random "
                                "states; ttr_next is the filter's own look-up call (QFunction.ttr_next: goal frame, "
                                "successors and look-ups) on its states, alone"}
    result["lookup_ratio"] = fig.pop("alone_over_update")  # median over the steps of (alone time / update time)
    bar.update(1)

    stage("scaling N_g")
    goals_ms = []
    for G in s.scaling_goals:
        fig, _ = _update_case(w, s.scaling_batch, G, with_reference=False)
        goals_ms.append(fig["batched_step_ms"])
    bar.update(1)
    stage("scaling M")
    parts_ms = [1e3 * statistics.median(_pf_only(w, belief1, z1, M, k)) for M in s.scaling_particles]
    bar.update(1)
    result["scaling"] = {
        "batch": {"values": list(s.batch_sizes), "ms": [update[str(B)]["batched_step_ms"] for B in s.batch_sizes],
                  "goals": s.n_goals},
        "goals": {"values": list(s.scaling_goals), "ms": goals_ms, "batch": s.scaling_batch},
        "particles": {"values": list(s.scaling_particles), "ms": parts_ms, "horizon_steps": k},
    }

    stage("memory")
    mem = _memory_case(w, s.memory_batch, threads)
    result["peak_memory_mb"] = mem["peak_memory_mb"]
    result["peak_memory_batch"] = mem["batch"]
    result["memory"] = mem
    bar.update(1)

    stage("profile")
    result["profile_top_ops"] = {"batch": LB, "ops": _profile_update(w, LB, s.n_goals)}
    bar.update(1)
    bar.close()
    try:
        result["machine"]["loadavg_end"] = list(os.getloadavg())
    except OSError:
        result["machine"]["loadavg_end"] = None
    result["targets"] = _targets(result)
    return result


# -- command line -------------------------------------------------------------------------
def summary(result: dict) -> str:
    """A Markdown summary of a result (the tables for the README)."""
    m = result["machine"]
    lines = [f"Machine: {m['cpu_model']}, {m['cores_available']} core(s) available, torch {m['torch']}, "
             f"{m['threads']} thread(s); load average at start {m['loadavg_start']}, at end {m.get('loadavg_end')}; "
             f"successor look-up: {m.get('lookup_backend')}; filter's Bayes step: {m.get('bayes_step_backend')}.",
             "", "| B | batched (steps/s) | reference B=1 loop (steps/s) | speedup |", "|---|---|---|---|"]
    for B, f in result["update"].items():
        lines.append(f"| {B} | {f['batched_steps_per_s']:,.0f} | {f['reference_steps_per_s']:,.0f} | "
                     f"{f['speedup']:.1f}x |")
    lat = result["latency_ms"]
    core = result["latency_per_core_ms"]
    lines += ["", f"One person, update + PF {lat['horizon_s']:g} s ahead (M = {lat['particles']}): median "
              f"{lat['median']:.1f} ms, p95 {lat['p95']:.1f} ms at {m['threads']} thread(s); on one core (one thread) "
              f"median {core['median']:.1f} ms, p95 {core['p95']:.1f} ms "
              f"({result['people_realtime']['one_at_a_time']:.1f} people in real time one at a time" +
              "".join(f"; {P} people in one batch: {v['median']:.1f} ms"
                      for P, v in result["latency_people_ms"].items()) + ").",
              "BF prediction: " + ", ".join(f"k = {k}: {v:.1f} ms" for k, v in result["bf_ms"].items()) + ".",
              f"Peak memory (B = {result['peak_memory_batch']}): {result['peak_memory_mb']:.0f} MB "
              f"({result['memory']['before_updates_mb']:.0f} MB before the first update).",
              f"Look-up bound at B = {result['lookup']['batch']}: {result['lookup']['in_filter_per_s'] / 1e6:.1f} M/s in "
              f"the filter vs {result['lookup']['alone_per_s'] / 1e6:.1f} M/s alone, ratio {result['lookup_ratio']:.2f} "
              f"(point-wise grid_sample look-up alone: {result['lookup']['pointwise_alone_per_s'] / 1e6:.1f} M/s).",
              "", "| target | value | bound | met |", "|---|---|---|---|"]
    for name, t in result["targets"].items():
        v = "n/a" if t["value"] is None else f"{t['value']:.3g}"
        lines.append(f"| {name} | {v} | {t['target']} | {t['met']} |")
    return "\n".join(lines)


def _cmd_bench(args) -> int:
    res = run_bench(args.out, quick=args.quick, progress=not args.quiet, preset=args.preset, threads=args.threads)
    print(summary(res))
    print(f"wrote {args.out} and {res['plot']}")
    return 0


def add_bench(subparsers) -> None:
    """Register ``bench`` on an ``argparse`` sub-parser collection."""
    p = subparsers.add_parser("bench", help="measure filter throughput, latency, memory and scaling (JSON)",
                              description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="JSON file to write (the scaling plot goes beside it)")
    p.add_argument("--quick", action="store_true", help="tiny sizes on the small table (seconds)")
    p.add_argument("--preset", default=None, choices=["small", "default"],
                   help="TTR table (default: small with --quick, else default)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's setting)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_bench)


def main_from_args(argv: list[str] | None = None) -> int:
    """``navintent bench ...`` without the rest of the command line: ``argv`` holds the bench options."""
    parser = argparse.ArgumentParser(prog="navintent")
    sub = parser.add_subparsers(dest="cmd", required=True)
    add_bench(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "bench":
        argv = ["bench"] + argv
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--_memory-child":
        print("RESULT " + json.dumps(_memory_child(sys.argv[2])))
        sys.exit(0)
    sys.exit(main_from_args(sys.argv[1:]))
