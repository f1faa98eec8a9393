"""The benchmark's workload (synthetic people walking to goals) and its timed cases: filter updates
against the B = 1 reference loop, latency, BF, look-ups alone, a profile and peak memory (in a
child process: ``python -m navintent_torch.perf.workload --_memory-child SPEC``).
"""

from __future__ import annotations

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
from dataclasses import replace
from pathlib import Path

import torch

from .settings import PerfConfig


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
    return {
        "cpu_count": os.cpu_count(),
        "cores_available": affinity,
        "cpu_model": _cpu_model(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "threads": threads,
        "interop_threads": torch.get_num_interop_threads(),
        "env": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OMP_WAIT_POLICY")},
        "loadavg_start": load,
    }


# -- the workload ----------------------------------------------------------------
class _Workload:
    """The table, policy and synthetic trajectories shared by every measurement."""

    def __init__(self, table, settings: PerfConfig, progress: bool, model=None):
        from ..data.synthetic import make_dataset
        from ..inference.filter import FilterConfig
        from ..model.policy import BoltzmannPolicy
        from ..model.value import QFunction

        self.table = table if model is None else model.policy.q.table
        self.settings = settings
        # the model's policy (a fitted model's habit prior and table) and filter settings, or the thesis's
        self.policy = BoltzmannPolicy(QFunction(table)) if model is None else model.policy
        self.filter_config = FilterConfig() if model is None else model.config
        h = self.policy.q.h
        n = max(max(settings.batch_sizes), settings.memory_batch, settings.scaling_batch)
        steps = settings.warmup + settings.repeats + 1
        with torch.no_grad():
            # short walks, goals far enough that few arrive before the timed steps
            self.data = make_dataset(n, settings.seed, policy=self.policy, t_max=steps * h, min_goal_distance=4.0)
            # long walks for the latency case (restarted when they end)
            self.walk = make_dataset(
                max(settings.latency_people),
                settings.seed + 1,
                policy=self.policy,
                fixed=(10.0, 0.99),
                region=10.0,
                min_goal_distance=6.0,
                t_max=max(8.0, (settings.latency_repeats + settings.warmup + 2) * h),
            )
        self.h = h

    def filt(self, n_goals: int):
        from ..inference.filter import IntentFilter

        return IntentFilter(self.policy, replace(self.filter_config, n_goals=n_goals))

    def slice(self, B: int):
        """``states (B, T+1, 4)``, ``controls (B, T, 2)``, ``mask (B, T)`` of the first ``B`` trajectories."""
        d = self.data
        return d.states[:B], d.controls[:B], d.mask[:B]


def _warm_up(w: _Workload) -> None:
    """Untimed first calls (allocator, caches, lazy initialisation) before any measurement."""
    from ..inference.predict import predict_pf
    from ..inference.rng import TrajectoryRNG

    states, controls, mask = w.slice(min(64, w.data.states.shape[0]))
    filt = w.filt(w.settings.n_goals)
    with torch.no_grad():
        rng = TrajectoryRNG.from_seed(0, states.shape[0])
        belief = filt.init(states[:, 0], rng)
        for t in range(2):
            belief = filt.update(belief, states[:, t], controls[:, t], mask[:, t], rng)
        predict_pf(
            w.policy,
            states[:1, 2],
            belief.index([0]),
            2,
            n_particles=w.settings.latency_particles,
            generator=torch.Generator().manual_seed(0),
        )


def _update_case(w: _Workload, B: int, n_goals: int, with_reference: bool, alone=None):
    """Time the batched update (and the ``B = 1`` loop, and ``alone()``) over consecutive steps.

    The measurements are interleaved step by step (batched update, then the reference loop on
    the same step, then ``alone``), so that a slow spell of the machine falls on both sides of
    a ratio; ratios are medians of the per-step ratios."""
    from ..inference.rng import TrajectoryRNG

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
            beliefs = [filt.init(states[b : b + 1, 0], streams[b]) for b in range(n)]
        times, rtimes, atimes = [], [], []
        for t in range(s.warmup + s.repeats):
            t0 = time.perf_counter()
            belief = filt.update(belief, states[:, t], controls[:, t], mask[:, t], rng)
            dt = time.perf_counter() - t0
            if with_reference:
                t0 = time.perf_counter()
                for b in range(n):  # the reference path: one trajectory at a time
                    beliefs[b] = filt.update(
                        beliefs[b], states[b : b + 1, t], controls[b : b + 1, t], mask[b : b + 1, t], streams[b]
                    )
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
        out.update(
            batched_step_ms=1e3 * med, batched_steps_per_s=B / med, batched_step_ms_each=[1e3 * x for x in times]
        )
        if alone is not None:
            out.update(
                alone_ms=1e3 * statistics.median(atimes),
                alone_ms_each=[1e3 * x for x in atimes],
                alone_over_update=statistics.median([a / b for a, b in zip(atimes, times)]),
            )
        if not with_reference:
            return out, belief
        rmed = statistics.median(rtimes)
        ref_p = torch.cat([bel.log_w for bel in beliefs], 0).exp()
        diff = float((ref_p - belief.log_w[:n].exp()).abs().max())
        out.update(
            reference_steps_per_s=n / rmed,
            reference_trajectories_timed=n,
            reference_step_ms_per_trajectory=1e3 * rmed / n,
            reference_loop_ms_each=[1e3 * x for x in rtimes],
            speedup=statistics.median([(B / b) / (n / r) for b, r in zip(times, rtimes)]),
            reference_max_abs_diff=diff,
        )
    return out, belief


def _latency_case(w: _Workload, n_particles: int, repeats: int, warmup: int, people: int = 1):
    """Update + PF forecast of ``people`` people (one batch) at consecutive steps; per-call seconds.

    The walks restart (untimed) when the shortest of them ends."""
    from ..inference.predict import predict_pf
    from ..inference.rng import TrajectoryRNG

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
    from ..inference.predict import predict_pf

    gen = torch.Generator().manual_seed(w.settings.seed + 7)
    with torch.no_grad():
        return _timed(
            lambda: predict_pf(w.policy, z, belief, k, n_particles=n_particles, generator=gen, return_all_steps=True),
            w.settings.warmup,
            w.settings.repeats,
        )


def _bf_case(w: _Workload, belief, z, k: int):
    from ..inference.predict import predict_bf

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

    z = torch.stack([u(-st.extent, st.extent), u(-st.extent, st.extent), u(-math.pi, math.pi), u(0.0, st.v_max)], -1)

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

    from ..inference.rng import TrajectoryRNG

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
    return [
        {"op": e.key, "self_ms": e.self_cpu_time_total / 1e3, "share": e.self_cpu_time_total / total, "calls": e.count}
        for e in rows[:top]
    ]


# -- the streaming predictor ---------------------------------------------------------------
def _online_model(w: _Workload):
    from ..inference.human_model import ForecastConfig, HumanModel

    s = w.settings
    return HumanModel(
        w.policy,
        replace(w.filter_config, n_goals=s.n_goals),
        ForecastConfig(n_particles=s.online_particles),
        name="perf",
    )


def _online_horizons(w: _Workload) -> tuple:
    """Three horizons, the last ``horizon_s`` (whole steps of ``h``)."""
    k = max(1, round(w.settings.horizon_s / w.h))
    return tuple(sorted({round(max(1, round(k * j / 3)) * w.h, 9) for j in (1, 2, 3)}))


def _online_latency(w: _Workload, threads: int) -> dict:
    """Per-frame seconds of ``observe`` + ``predict`` (everyone, ``horizon_s`` ahead) of an
    :class:`~navintent_torch.online.OnlinePredictor` with ``online_people`` people in view, at
    ``threads`` torch threads; beside each frame, the reference: the same model work done directly
    (one ``HumanModel.update`` and one ``HumanModel.predict`` on exactly the people present)."""
    from ..inference.rng import SlotRNG
    from ..online.crowd import synthetic_crowd
    from ..online.predictor import OnlineConfig, OnlinePredictor

    s = w.settings
    P = s.online_people
    model = _online_model(w)
    horizons = _online_horizons(w)
    steps = [round(x / w.h) for x in horizons]
    n = s.online_warmup_frames + s.online_frames
    frames = list(
        synthetic_crowd(n_people=P, duration=(n - 1) * w.h, frame_dt=w.h, area=4.0 * math.sqrt(P), seed=s.seed + 21)
    )
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        pred = OnlinePredictor(model, horizons, OnlineConfig(seed=s.seed, capacity=16))
        times, cpu, ref, people = [], [], [], []
        with torch.no_grad():
            for i, (t, ids, xy) in enumerate(frames):
                c0 = time.process_time()
                t0 = time.perf_counter()
                pred.observe(t, ids, xy)
                fc = pred.predict()
                dt = time.perf_counter() - t0
                dc = time.process_time() - c0
                if i < s.online_warmup_frames:
                    continue
                times.append(dt)
                cpu.append(dc)
                people.append(len(fc))
                # the reference: the model's own batched calls on the people present, nothing else
                bel = pred.belief()
                z = fc.states
                B = z.shape[0]
                rng = SlotRNG(torch.arange(B, dtype=torch.int64), torch.zeros(B, dtype=torch.int64))
                t0 = time.perf_counter()
                model.update(bel, z, torch.zeros(B, 2, dtype=z.dtype), generator=rng)
                model.predict(z, bel, steps, generator=rng, state_std=torch.full_like(z, 0.05), return_all_steps=False)
                ref.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(old)
    med = statistics.median(times)
    return {
        "threads": threads,
        "median_ms": 1e3 * med,
        "p95_ms": 1e3 * _percentile(times, 0.95),
        "min_ms": 1e3 * min(times),
        "max_ms": 1e3 * max(times),
        "frames": len(times),
        "people": {"min": min(people), "max": max(people)},
        "cpu_median_ms": 1e3 * statistics.median(cpu),
        "reference_median_ms": 1e3 * statistics.median(ref),
        "overhead": statistics.median([a / b for a, b in zip(times, ref)]),
        "frame_ms_each": [1e3 * x for x in times],
        "reference_ms_each": [1e3 * x for x in ref],
    }


def _online_memory(w: _Workload) -> dict:
    """Resident memory over a long stream of people coming and going (``online_memory_s`` simulated
    seconds, every frame observed, a forecast of everyone every ``online_memory_predict_every``
    frames), sampled every ``online_memory_sample_s`` simulated seconds."""
    from ..online.crowd import synthetic_crowd
    from ..online.predictor import OnlineConfig, OnlinePredictor

    s = w.settings
    model = _online_model(w)
    pred = OnlinePredictor(model, _online_horizons(w), OnlineConfig(seed=s.seed, capacity=16))
    P = s.online_memory_people
    samples, t_next = [], 0.0
    t_wall = time.perf_counter()
    with torch.no_grad():
        for i, (t, ids, xy) in enumerate(
            synthetic_crowd(
                n_people=P,
                duration=s.online_memory_s,
                frame_dt=w.h,
                stay=s.online_memory_stay_s,
                dropout=0.05,
                area=4.0 * math.sqrt(P),
                seed=s.seed + 23,
            )
        ):
            pred.observe(t, ids, xy)
            if i % s.online_memory_predict_every == 0:
                pred.predict()
            if t >= t_next - 1e-9:
                samples.append(
                    {
                        "t_s": round(t, 3),
                        "rss_mb": _rss_mb(),
                        "present": pred.num_present,
                        "capacity": pred.capacity,
                        "people_seen": pred.stats["people_created"],
                    }
                )
                t_next += s.online_memory_sample_s
    base = samples[min(2, len(samples) - 1)]["rss_mb"]  # after the first minute (full settings): warm
    return {
        "simulated_s": s.online_memory_s,
        "wall_s": time.perf_counter() - t_wall,
        "samples": samples,
        "rss_growth_mb": samples[-1]["rss_mb"] - base,
        "rss_base_mb": base,
        "rss_max_mb": max(x["rss_mb"] for x in samples),
        "people_seen": pred.stats["people_created"],
        "present_max": max(x["present"] for x in samples),
        "capacity_max": max(x["capacity"] for x in samples),
        "stats": dict(pred.stats),
    }


# -- peak memory in a child process -------------------------------------------------------
def _rss_mb() -> float:
    """Current resident memory (MB) of this process (Linux ``/proc``), else the peak so far."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return _peak_rss_mb()


def _peak_rss_mb() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024.0  # bytes on macOS, KiB on Linux


def _memory_child(spec_path: str) -> dict:
    """Run only the updates of the memory case described in ``spec_path`` (see :func:`_memory_case`)."""
    from ..inference.filter import FilterConfig, IntentFilter
    from ..inference.rng import TrajectoryRNG
    from ..model.habit import HabitConfig, HabitPrior
    from ..model.policy import BoltzmannPolicy
    from ..model.ttr import TTRTable
    from ..model.value import QFunction

    spec = torch.load(spec_path, weights_only=True)
    torch.set_num_threads(int(spec["threads"]))
    table = TTRTable.load(spec["table"])
    q = QFunction(table, h=float(spec["h"]))
    habit = None
    if spec["habit"]:
        hb = spec["habit"]
        habit = HabitPrior(
            hb["log_table"],
            hb["controls"],
            HabitConfig(
                kind=hb["kind"],
                speed_edges=tuple(hb["speed_edges"]),
                pseudo_count=float(hb["pseudo_count"]),
                floor=float(hb["floor"]),
                persistence=float(hb["persistence"]),
            ),
        )
    cfg = FilterConfig(n_goals=int(spec["n_goals"]), betas=tuple(spec["betas"]), gammas=tuple(spec["gammas"]))
    filt = IntentFilter(BoltzmannPolicy(q, habit=habit), cfg)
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
        hp = getattr(w.policy, "habit", None)
        habit = (
            {}
            if hp is None
            else {
                "log_table": hp.chain_log_table.clone(),
                "controls": hp.controls.clone(),
                "persistence": float(hp.settings.persistence),
                "kind": hp.settings.kind,
                "speed_edges": list(hp.settings.speed_edges),
                "pseudo_count": float(hp.settings.pseudo_count),
                "floor": float(hp.settings.floor),
            }
        )
        spec = {
            "table": str(table_path),
            "states": states.clone(),
            "controls": controls.clone(),
            "mask": mask.clone(),
            "n_goals": w.settings.n_goals,
            "threads": threads,
            "seed": w.settings.seed,
            "steps": steps,
            "h": float(w.h),
            "habit": habit,
            "betas": list(w.filter_config.betas),
            "gammas": list(w.filter_config.gammas),
        }
        spec_path = Path(tmp) / "spec.pt"
        torch.save(spec, spec_path)
        proc = subprocess.run(
            [sys.executable, "-m", "navintent_torch.perf.workload", "--_memory-child", str(spec_path)],
            capture_output=True,
            text=True,
            cwd=str(Path(__file__).resolve().parents[2]),
        )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"the peak-memory child process failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    res = json.loads(lines[-1][len("RESULT ") :])
    res["steps"] = steps
    res["method"] = (
        "ru_maxrss of a child process that loads the table and the data and runs only "
        f"{steps} filter updates at B = {B}"
    )
    return res


if __name__ == "__main__":  # the peak-memory child process of _memory_case
    if len(sys.argv) == 3 and sys.argv[1] == "--_memory-child":
        print("RESULT " + json.dumps(_memory_child(sys.argv[2])))
        sys.exit(0)
    sys.exit("usage: python -m navintent_torch.perf.workload --_memory-child SPEC")
