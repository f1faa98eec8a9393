"""Performance benchmark: ``navintent perf --out FILE.json``.

Measures, in one run on the machine at hand (wall-clock ``time.perf_counter``,
after warm-up calls, medians of repeated calls), on synthetic people walking to
goals (:func:`~navintent_torch.data.synthetic.make_dataset`, continuous controls):

* **update**: filter update throughput in trajectory-steps per second for each
  batch size ``B`` (``N_g`` goal particles, the filter's 2 betas and 2 gammas,
  35 controls), and the same work done by the **reference path**: the same
  :meth:`~navintent_torch.inference.filter.IntentFilter.update` with ``B = 1`` in a Python
  loop over the trajectories. The reference is timed on the first
  ``min(B, reference_trajectories)`` trajectories of the batch and scaled (its
  cost per trajectory-step does not depend on ``B``); with per-trajectory random
  streams (:class:`~navintent_torch.inference.rng.TrajectoryRNG`) it computes the
  same beliefs, and the largest difference of the joint probabilities is
  reported (``reference_max_abs_diff``) to show that it is the same work.
* **latency** of one person: one update plus a particle forecast
  (:func:`~navintent_torch.inference.predict.predict_pf`, ``M`` particles) ``horizon_s``
  seconds ahead (all steps returned), median and 95th percentile over
  consecutive steps of a walk, at the run's threads (``latency_ms``) and on one
  core, i.e. one thread (``latency_per_core_ms``, the figure of the target:
  people per core); the same for several people in one batched
  call (``latency_people_ms``); ``people_realtime`` is how many people one
  process serves within one step of ``h = 0.2`` s, one at a time or batched.
* **bf_ms**: the exact prediction (:func:`~navintent_torch.inference.predict.predict_bf`)
  for ``k = 1, 2, 3`` steps, one person.
* **peak_memory_mb**: peak resident memory (``getrusage`` ``ru_maxrss``) of a
  child process that loads the table and the data and runs only the filter
  updates of the ``memory_batch`` case (``B = 1024``); the child's memory
  before the first update is reported beside it.
* **scaling**: update time against ``B`` and against ``N_g``, and forecast time
  against ``M``, plotted (log-log) in ``<out stem>_scaling.png``.
* **online**: the streaming predictor (:class:`~navintent_torch.online.OnlinePredictor`):
  per-frame latency of one ``observe`` + one ``predict`` ``horizon_s`` ahead with
  ``online_people`` people in view (``online_particles`` particles), median and p95 at 2 threads
  and at 1, beside the model's own update + predict on the same people (its reference path);
  and the resident memory sampled over ``online_memory_s`` simulated seconds of people coming
  and going (``rss_growth_mb`` from the third sample to the last).
* **lookup bound**: TTR look-ups per second achieved inside the filter at
  ``B = lookup_batch`` (``B N_g U`` look-ups per update over the update time,
  i.e. counting only the look-ups, not the rest of the update) over the rate of
  the look-up alone: the filter's look-up routine
  (:meth:`~navintent_torch.model.ttr.TTRTable.lookup_product`, the successors of a
  state under the 7 turn rates x 5 accelerations, on whichever backend the
  filter uses) on ``B N_g`` random goal-frame states, uniform over the grid box:
  ``lookup_ratio``. Beside it the point-wise look-up
  (:meth:`~navintent_torch.model.ttr.TTRTable.forward`, ``grid_sample``, on as many
  independent random states), the rate of the filter's own look-up call
  (:meth:`~navintent_torch.model.value.QFunction.ttr_next`) alone on its states, and
  its share of the update time.

The JSON also holds the machine (cores, CPU model, torch version, threads, the
load average before and after, and which successor look-up ran: the fused C++
kernel of :mod:`navintent_torch.kernels` or ``grid_sample``), the settings, the targets of issue 7 with
whether they were met, and the top operators of one profiled update.
"""

from __future__ import annotations

import json
import os
import statistics
from dataclasses import asdict
from pathlib import Path

import torch

from .settings import FULL, QUICK, TARGETS, PerfConfig
from .workload import (
    _bf_case,
    _latency_case,
    _lookup_alone,
    _lookup_alone_product_fn,
    _machine,
    _memory_case,
    _online_horizons,
    _online_latency,
    _online_memory,
    _percentile,
    _pf_only,
    _profile_update,
    _timed,
    _update_case,
    _warm_up,
    _Workload,
)

__all__ = ["run_perf"]


# -- the plot ----------------------------------------------------------------------------
def _plot(result: dict, path: Path) -> Path:
    from ..utils.plotting import make_figure, save_figure

    sc = result["scaling"]
    fig, axes = make_figure(1, 3, figsize=(13.0, 3.8))
    panels = [
        (
            axes[0],
            sc["batch"]["values"],
            sc["batch"]["ms"],
            "trajectories B",
            "update time (ms)",
            f"filter update, N_g = {result['settings']['n_goals']}",
        ),
        (
            axes[1],
            sc["goals"]["values"],
            sc["goals"]["ms"],
            "goal particles N_g",
            "update time (ms)",
            f"filter update, B = {sc['goals']['batch']}",
        ),
        (
            axes[2],
            sc["particles"]["values"],
            sc["particles"]["ms"],
            "forecast particles M",
            "forecast time (ms)",
            f"PF forecast, {sc['particles']['horizon_steps']} steps, one person",
        ),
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
    model = result["settings"].get("model") or {}
    fig.suptitle(
        f"navintent perf, model {model.get('name', 'thesis')}: {result['machine']['cpu_model']}, "
        f"{result['machine']['threads']} thread(s), torch {result['machine']['torch']}",
        fontsize=9,
    )
    return save_figure(fig, path)


# -- the whole run ----------------------------------------------------------------------
def _targets(result: dict) -> dict:
    values = {
        "speedup_at_1024": result["update"].get("1024", {}).get("speedup"),
        "latency_median_ms": result["latency_per_core_ms"]["median"],
        "lookup_ratio": result["lookup_ratio"],
        "peak_memory_mb": result["peak_memory_mb"] if result["peak_memory_batch"] == 1024 else None,
        "online_median_ms": (
            result["online"]["latency"]["2"]["median_ms"]
            if result["online"]["people"] == 50 and "2" in result["online"]["latency"]
            else None
        ),
    }
    out = {}
    for name, (op, bound, meaning) in TARGETS.items():
        v = values[name]
        met = None if v is None else {">=": v >= bound, "<=": v <= bound, "<": v < bound}[op]
        out[name] = {"value": v, "target": f"{op} {bound:g}", "met": met, "meaning": meaning}
    return out


def run_perf(
    out_path,
    quick: bool = False,
    table=None,
    progress: bool = True,
    preset: str | None = None,
    threads: int | None = None,
    settings: PerfConfig | None = None,
    force: bool = False,
    model=None,
) -> dict:
    """Run the benchmark, write the JSON (and the scaling plot beside it), return the result.

    Args:
        out_path: the JSON file to write; the plot goes to ``<stem>_scaling.png`` beside it.
        quick: tiny sizes (:data:`QUICK`) on the ``small`` table, for tests.
        table: the :class:`~navintent_torch.model.ttr.TTRTable` to use; default the
            cached table of ``preset``.
        progress: show a tqdm bar over the measurements.
        preset: table preset (``small`` or ``default``); default ``small`` when
            ``quick``, else ``default`` (built and cached on first use, minutes).
        threads: torch intra-op threads for the run (restored afterwards);
            ``None`` keeps the current setting.
        settings: the sizes; default :data:`QUICK` or :data:`FULL`.
        force: allow overwriting files tracked by git (the JSON and the plot are checked first).
        model: ``None`` or ``"thesis"``: the thesis's policy and filter settings on the preset's
            table; a :class:`~navintent_torch.inference.human_model.HumanModel` or the path of
            one saved by ``navintent fit-model``: its policy (habit prior included), table and
            filter grids (``n_goals`` stays the bench's). The result records which
            (``settings.model``).

    Returns:
        The result dict (see the module docstring), as written to ``out_path``.
    """
    from ..model.ttr import PRESETS, load_or_build
    from ..utils.outputs import check_output_file
    from ..utils.progress import progress_bar

    out_path = check_output_file(out_path, force=force, what="--out file", suffix=".json")
    check_output_file(out_path.with_name(out_path.stem + "_scaling.png"), force=force, what="the scaling plot")
    if settings is None:
        settings = QUICK if quick else FULL
    if preset is None:
        preset = "small" if quick else "default"
    if preset not in PRESETS:
        raise ValueError(f"unknown table preset {preset!r}; choose one of {sorted(PRESETS)}")
    if threads is not None:
        from ..utils.validation import check_int

        threads = check_int(threads, "--threads", 1)
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        model_obj, model_rec = _bench_model(model, progress)
        if model_obj is not None:
            table, table_name = model_obj.policy.q.table, "the model's"
        elif table is None:
            table = load_or_build(PRESETS[preset], progress=progress)
            table_name = preset
        else:
            table_name = "given"
        result = _run(out_path, table, settings, progress, progress_bar, model_obj)
        result["settings"]["model"] = model_rec
        result["settings"]["table"] = {
            "preset": table_name,
            "shape": list(table.settings.shape),
            "key": table.settings.key(),
            "dtype": str(table.values.dtype).replace("torch.", ""),
        }
        result["settings"]["quick"] = bool(quick)
    finally:
        torch.set_num_threads(old_threads)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    plot = _plot(result, out_path.with_name(out_path.stem + "_scaling.png"))
    result["plot"] = plot.name
    tmp = out_path.with_suffix(".json.tmp")
    try:
        tmp.write_text(json.dumps(result, indent=2))
        os.replace(tmp, out_path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return result


def _bench_model(model, progress: bool):
    """``(HumanModel or None, record)`` for :func:`run_perf`'s ``model``."""
    if model is None or (isinstance(model, str) and model == "thesis"):
        return None, {"spec": "thesis", "name": "thesis", "habit": None}
    from ..inference.human_model import HumanModel

    spec = "given"
    if not isinstance(model, HumanModel):
        from ..learn.fit_model import load_human_model

        path = Path(model)
        if not path.is_file():
            raise FileNotFoundError(f"--model {model}: no such file (thesis, or a file from navintent fit-model)")
        spec = str(path)
        model = load_human_model(path, progress=progress)
    habit = getattr(model.policy, "habit", None)
    tab = model.policy.q.table.settings
    return model, {
        "spec": spec,
        "name": model.name,
        "h": model.h,
        "habit": None if habit is None else habit.settings.kind,
        "betas": list(model.config.betas),
        "gammas": list(model.config.gammas),
        "target": getattr(tab, "target", "pose"),
        "v_max": tab.v_max,
        "table_key": tab.key(),
    }


def _run(out_path: Path, table, s: PerfConfig, progress: bool, progress_bar, model=None) -> dict:
    threads = torch.get_num_threads()
    result = {"machine": _machine(threads), "settings": asdict(s)}
    stages = (
        ["data"]
        + [f"update B={B}" for B in s.batch_sizes]
        + [
            "latency",
            "bf",
            "lookup alone",
            "scaling N_g",
            "scaling M",
            "memory",
            "profile",
            "online latency",
            "online memory",
        ]
    )
    bar = progress_bar(total=len(stages), desc="perf", disable=not progress)

    def stage(name):
        bar.set_postfix_str(name)

    stage("data")
    w = _Workload(table, s, progress=False, model=model)
    U = w.policy.controls.shape[0]
    result["settings"]["controls"] = U
    result["settings"]["betas"] = list(w.filt(1).config.betas)
    result["settings"]["gammas"] = list(w.filt(1).config.gammas)
    bar.update(1)

    _warm_up(w)  # also builds (or loads) the fused look-up
    from ..inference.fused_step import filter_terms_available
    from ..model.ttr import successor_lookup_available

    result["machine"]["lookup_backend"] = (
        "fused C++ kernel (navintent_torch.kernels)" if successor_lookup_available(w.table) else "grid_sample"
    )
    result["machine"]["bayes_step_backend"] = (
        "fused C++ kernel (navintent_torch.kernels.filter_terms)"
        if filter_terms_available(w.policy)
        else "tensor operations"
    )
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
    result["latency_ms"] = {
        "median": 1e3 * med,
        "p95": 1e3 * _percentile(times, 0.95),
        "min": 1e3 * min(times),
        "max": 1e3 * max(times),
        "calls": len(times),
        "particles": s.latency_particles,
        "horizon_steps": k,
        "horizon_s": k * w.h,
        "goals": s.n_goals,
    }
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
    result["latency_per_core_ms"] = {
        "median": 1e3 * statistics.median(t1),
        "p95": 1e3 * _percentile(t1, 0.95),
        "min": 1e3 * min(t1),
        "max": 1e3 * max(t1),
        "calls": len(t1),
        "threads": 1,
    }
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
    result["people_realtime"] = {
        "per_process": max(realtime.values()),
        **realtime,
        "per_core_one_at_a_time": w.h / statistics.median(t1),
        "step_s": w.h,
        "threads": threads,
        "note": "people whose update + forecast fit in one step of h s in one process: "
        "one at a time (B = 1 calls) or P people per batched call",
    }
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
        ttr_next = statistics.median(
            _timed(lambda: w.policy.q.ttr_next(z_lb[:, None], lookup_belief.goals), s.warmup, s.repeats)
        )
    result["lookup"] = {
        "batch": LB,
        "lookups": n_lookups,
        "alone_per_s": n_lookups / alone,
        "alone_ms": 1e3 * alone,
        "pointwise_alone_per_s": n_lookups / pointwise,
        "in_filter_per_s": in_filter,
        "ttr_next_per_s": n_lookups / ttr_next,
        "ttr_next_share_of_update": ttr_next / step_s,
        "backend": result["machine"]["lookup_backend"],
        "alone_ms_each": alone_each,
        "update_ms_each": fig["batched_step_ms_each"],
        "note": "in_filter counts only the B N_g U look-ups of an update, over the whole update time; "
        "lookup_ratio is the median over the timed steps of (time of the look-up alone / "
        "time of the update), both timed on the same step; "
        "alone is the filter's look-up routine (TTRTable.lookup_product: successors under "
        "the product control set) on B N_g random goal-frame states (uniform over the grid); "
        "pointwise_alone is TTRTable.forward (grid_sample) on B N_g U independent random "
        "states; ttr_next is the filter's own look-up call (QFunction.ttr_next: goal frame, "
        "successors and look-ups) on its states, alone",
    }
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
        "batch": {
            "values": list(s.batch_sizes),
            "ms": [update[str(B)]["batched_step_ms"] for B in s.batch_sizes],
            "goals": s.n_goals,
        },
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

    stage("online latency")
    cores = result["machine"]["cores_available"] or 1
    lat = {}
    for th in sorted({min(2, cores), 1}, reverse=True):
        lat[str(th)] = _online_latency(w, th)
    bar.update(1)
    stage("online memory")
    result["online"] = {
        "people": s.online_people,
        "particles": s.online_particles,
        "horizons_s": list(_online_horizons(w)),
        "goals": s.n_goals,
        "latency": lat,
        "memory": _online_memory(w),
        "note": "latency: one OnlinePredictor.observe (the frame's detections of everyone in view) + one predict "
        "(everyone, particles, mean, covariance; no occupancy grid) per frame at the model's step, timed "
        "after warm-up frames, at 2 threads (where 2 cores are available) and at 1; reference: the model's "
        "own update + predict on exactly the people present (the streaming layer's overhead is "
        "overhead = frame / reference). memory: RSS of this process over a simulated stream of people "
        "coming and going. cpu_median_ms: the process's CPU time per frame (all threads); at 1 thread on a "
        "machine shared with other jobs it is close to what the frame takes on an idle core",
    }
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
    lines = [
        f"Machine: {m['cpu_model']}, {m['cores_available']} core(s) available, torch {m['torch']}, "
        f"{m['threads']} thread(s); load average at start {m['loadavg_start']}, at end {m.get('loadavg_end')}; "
        f"successor look-up: {m.get('lookup_backend')}; filter's Bayes step: {m.get('bayes_step_backend')}.",
        "",
        "| B | batched (steps/s) | reference B=1 loop (steps/s) | speedup |",
        "|---|---|---|---|",
    ]
    for B, f in result["update"].items():
        lines.append(
            f"| {B} | {f['batched_steps_per_s']:,.0f} | {f['reference_steps_per_s']:,.0f} | {f['speedup']:.1f}x |"
        )
    lat = result["latency_ms"]
    core = result["latency_per_core_ms"]
    lines += [
        "",
        f"One person, update + PF {lat['horizon_s']:g} s ahead (M = {lat['particles']}): median "
        f"{lat['median']:.1f} ms, p95 {lat['p95']:.1f} ms at {m['threads']} thread(s); on one core (one thread) "
        f"median {core['median']:.1f} ms, p95 {core['p95']:.1f} ms "
        f"({result['people_realtime']['one_at_a_time']:.1f} people in real time one at a time"
        + "".join(f"; {P} people in one batch: {v['median']:.1f} ms" for P, v in result["latency_people_ms"].items())
        + ").",
        "BF prediction: " + ", ".join(f"k = {k}: {v:.1f} ms" for k, v in result["bf_ms"].items()) + ".",
        f"Peak memory (B = {result['peak_memory_batch']}): {result['peak_memory_mb']:.0f} MB "
        f"({result['memory']['before_updates_mb']:.0f} MB before the first update).",
        f"Look-up bound at B = {result['lookup']['batch']}: {result['lookup']['in_filter_per_s'] / 1e6:.1f} M/s in "
        f"the filter vs {result['lookup']['alone_per_s'] / 1e6:.1f} M/s alone, ratio {result['lookup_ratio']:.2f} "
        f"(point-wise grid_sample look-up alone: {result['lookup']['pointwise_alone_per_s'] / 1e6:.1f} M/s).",
    ]
    on = result.get("online")
    if on:
        lines.append(
            f"Streaming predictor, {on['people']} people in view, observe + predict "
            f"{on['horizons_s'][-1]:g} s ahead (M = {on['particles']}) per frame: "
            + "; ".join(
                f"{th} thread(s) median {v['median_ms']:.1f} ms, p95 {v['p95_ms']:.1f} ms, CPU time "
                f"{v['cpu_median_ms']:.1f} ms (model calls alone {v['reference_median_ms']:.1f} ms)"
                for th, v in on["latency"].items()
            )
            + f". Memory over {on['memory']['simulated_s']:g} s of people coming and going "
            f"({on['memory']['people_seen']} seen, at most {on['memory']['present_max']} in view): RSS "
            f"{on['memory']['rss_base_mb']:.0f} -> {on['memory']['samples'][-1]['rss_mb']:.0f} MB "
            f"(growth {on['memory']['rss_growth_mb']:+.1f} MB)."
        )
    lines += ["", "| target | value | bound | met |", "|---|---|---|---|"]
    for name, t in result["targets"].items():
        v = "n/a" if t["value"] is None else f"{t['value']:.3g}"
        lines.append(f"| {name} | {v} | {t['target']} | {t['met']} |")
    return "\n".join(lines)
