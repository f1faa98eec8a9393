"""``navintent replay``: a recorded file streamed frame by frame through :class:`OnlinePredictor`
at its own time stamps, drawn as an animation a person can watch.

* :func:`read_frames`: the detections of one ETH/UCY or SFU-Store-Nav file as frames
  ``(t, ids, xy)`` in time order, cut to ``[start, start + duration]`` (s from the file's first
  time stamp). ETH/UCY: one frame per annotated frame, the file's pedestrian ids; SFU-Store-Nav:
  one frame per Vicon sample, one person (id 0).
* :func:`run_replay`: feeds the frames to an :class:`OnlinePredictor`, forecasts everyone after
  every model step, times each frame (``observe`` and ``predict``) and keeps what the drawing needs.
* :func:`draw_frame`, :func:`replay`: the animation (``replay.gif`` with matplotlib's
  ``PillowWriter``; ``replay.mp4`` as well where ffmpeg is found), a few frames as PNG, and
  ``replay.json`` (per frame: time, people present, latency; the totals and the predictor's
  counters).

Each video frame shows the people present (dots, with their ids), their paths over the last
``trail`` seconds, everyone's predicted occupancy summed over people and averaged over the
horizons (the expected number of people per square metre in the next seconds), each person's
mean forecast, the goal particles of one chosen person (area proportional to weight) with their
belief over beta and gamma, and a clock.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..data.eth_ucy import ETH_UCY_DEFAULTS, read_eth_ucy_file
from ..data.sfu_store_nav import SFU_DEFAULTS, read_sfu_file
from ..data.tracks import DataError, read_numeric_table
from ..inference.human_model import HumanModel
from ..utils.outputs import write_text_atomic
from .predictor import OnlineConfig, OnlinePredictor

__all__ = ["read_frames", "run_replay", "ReplayRun", "draw_frame", "render_replay", "replay", "REPLAY_DATASETS"]

REPLAY_DATASETS = ("eth-ucy", "sfu-store-nav")

REPLAY_FILES = ("replay.json", "replay.gif", "replay.mp4", "frame_*.png")
"""The files :func:`replay` writes into its output folder."""

_STEP = {"eth-ucy": ETH_UCY_DEFAULTS["h"], "sfu-store-nav": SFU_DEFAULTS["h"]}


def _dataset_key(name: str) -> str:
    key = str(name).strip().lower().replace("_", "-")
    if key not in REPLAY_DATASETS:
        raise ValueError(f"unknown data set {name!r}; choose from {', '.join(REPLAY_DATASETS)}")
    return key


def read_frames(dataset: str, path, start: float = 0.0, duration: float | None = None) -> list:
    """The detections of one data file as frames.

    Args:
        dataset: ``"eth-ucy"`` or ``"sfu-store-nav"``.
        path: one file (checked by the data set's reader: :class:`~navintent_torch.data.DataError` if bad).
        start: seconds after the file's first time stamp where the cut begins.
        duration: length (s) of the cut; None: to the end.

    Returns:
        ``[(t, ids (N,) int64, xy (N, 2) float64), ...]`` in increasing ``t`` (s, the file's clock).

    Raises:
        ValueError: a directory instead of a file, a bad ``start``/``duration``, or an empty cut.
    """
    key = _dataset_key(dataset)
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path} is a directory: replay takes one data file (--data FILE)")
    if not path.exists():
        raise FileNotFoundError(f"{key} data file {path} not found")
    if not (math.isfinite(start) and start >= 0):
        raise ValueError(f"start must be >= 0 s, got {start}")
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be positive, got {duration}")
    if key == "eth-ucy":
        read_eth_ucy_file(path)  # the reader's checks (repeated pedestrian in a frame, ...)
        vals, _ = read_numeric_table(path, (4,), None, "frame, pedestrian_id, x, y")
        frame, pid, xy = vals[:, 0], vals[:, 1], vals[:, 2:4]
        if not np.all(pid == np.round(pid)):
            raise DataError(f"{path}: pedestrian ids must be integers for the replay")
        times = frame * (ETH_UCY_DEFAULTS["annotation_step"] / ETH_UCY_DEFAULTS["frame_step"])
        ids = pid.astype(np.int64)
    else:
        d = read_sfu_file(path)
        times, xy = d["times"], d["xy"]
        ids = np.zeros(times.shape[0], dtype=np.int64)
    t0 = float(times.min())
    lo = t0 + start
    hi = math.inf if duration is None else lo + duration
    keep = (times >= lo - 1e-9) & (times <= hi + 1e-9)
    if not keep.any():
        raise ValueError(
            f"{path}: no detection between {start:g} s and "
            f"{'the end' if duration is None else f'{start + duration:g} s'} (the file spans "
            f"{float(times.max()) - t0:.1f} s)"
        )
    times, ids, xy = times[keep], ids[keep], xy[keep]
    order = np.lexsort((ids, times))
    times, ids, xy = times[order], ids[order], xy[order]
    cuts = np.nonzero(np.diff(times) > 0)[0] + 1
    return [
        (float(tt[0]), ii, pp) for tt, ii, pp in zip(np.split(times, cuts), np.split(ids, cuts), np.split(xy, cuts))
    ]


@dataclass
class ReplayRun:
    """What :func:`run_replay` gives: the per-frame records and, for each model step, what is drawn.

    Attributes:
        records: one dict per data frame: ``t`` (s), ``people`` present, ``detections``,
            ``observe_ms``, and where a forecast was made ``predict_ms`` and ``latency_ms``
            (observe + predict).
        shots: one dict per model step with a forecast: ``t`` (s), ``ids``, ``xy (P, 2)``,
            ``mean (P, K, 2)``, ``occupancy (Hx, Wy)`` (summed over people, mean over horizons,
            probability per cell), ``person`` (the chosen one if present: ``goals (G, 3)``,
            ``goal_w (G,)``, ``beta``, ``gamma`` marginals), ``latency_ms``.
        trails: ``{id: [(t, x, y), ...]}`` detections so far (for the drawn paths).
        stats: the predictor's counters at the end.
        x_edges, y_edges: the map grid (m).
        person: the chosen person's id.
    """

    records: list = field(default_factory=list)
    shots: list = field(default_factory=list)
    trails: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    x_edges: torch.Tensor | None = None
    y_edges: torch.Tensor | None = None
    person: int | None = None


def _map_grid(frames, cell: float, margin: float = 2.0):
    xy = np.concatenate([f[2] for f in frames if f[2].size]) if any(f[2].size for f in frames) else np.zeros((1, 2))
    lo, hi = xy.min(0) - margin, xy.max(0) + margin
    nx = max(2, int(math.ceil((hi[0] - lo[0]) / cell)))
    ny = max(2, int(math.ceil((hi[1] - lo[1]) / cell)))
    return (
        torch.linspace(float(lo[0]), float(lo[0]) + nx * cell, nx + 1, dtype=torch.float64),
        torch.linspace(float(lo[1]), float(lo[1]) + ny * cell, ny + 1, dtype=torch.float64),
    )


def _most_seen(frames) -> int | None:
    ids = np.concatenate([f[1] for f in frames]) if frames else np.zeros(0, dtype=np.int64)
    if ids.size == 0:
        return None
    u, c = np.unique(ids, return_counts=True)
    return int(u[np.argmax(c)])


def run_replay(frames: list, predictor: OnlinePredictor, person: int | None = None, progress: bool = True) -> ReplayRun:
    """Stream ``frames`` (:func:`read_frames`) through ``predictor`` and forecast after each model step.

    Args:
        frames: ``[(t, ids, xy), ...]`` in time order.
        predictor: an :class:`OnlinePredictor` with a map grid (``x_edges``, ``y_edges``).
        person: the id whose goal particles are kept; None: the id detected most often.
        progress: tqdm bar over the frames.

    Returns:
        :class:`ReplayRun`.
    """
    from ..utils.progress import progress_bar

    if predictor.x_edges is None:
        raise ValueError("run_replay needs a predictor with a map grid (x_edges, y_edges)")
    run = ReplayRun(
        x_edges=predictor.x_edges,
        y_edges=predictor.y_edges,
        person=_most_seen(frames) if person is None else int(person),
    )
    cell = float((predictor.x_edges[1] - predictor.x_edges[0]) * (predictor.y_edges[1] - predictor.y_edges[0]))
    for t, ids, xy in progress_bar(frames, desc="replay", unit="frame", disable=not progress):
        tick = predictor.last_tick
        t0 = time.perf_counter()
        predictor.observe(t, ids, xy)
        predictor.flush()  # the model step at this frame's time, if any
        rec = {"t": t, "detections": int(len(ids)), "observe_ms": 1e3 * (time.perf_counter() - t0)}
        for i, p in zip(ids.tolist(), xy.tolist()):
            run.trails.setdefault(i, []).append((t, p[0], p[1]))
        if predictor.last_tick != tick and predictor.last_tick is not None:
            t1 = time.perf_counter()
            fc = predictor.predict()
            rec["predict_ms"] = 1e3 * (time.perf_counter() - t1)
            rec["latency_ms"] = rec["observe_ms"] + rec["predict_ms"]
            occ = (
                fc.occupancy.sum(0).mean(0)
                if len(fc)
                else torch.zeros(predictor.x_edges.numel() - 1, predictor.y_edges.numel() - 1)
            )
            shot = {
                "t": fc.t,
                "ids": list(fc.ids),
                "xy": fc.states[:, :2].double().numpy(),
                "mean": fc.mean.double().numpy(),
                "density": (occ.double() / cell).numpy(),
                "latency_ms": rec["latency_ms"],
                "person": None,
            }
            if run.person in fc.ids:
                b = predictor.belief([run.person])
                shot["person"] = {
                    "id": run.person,
                    "goals": b.goals[0].double().numpy(),
                    "goal_w": b.goal_marginal()[0].double().numpy(),
                    "beta": dict(zip(b.betas.tolist(), b.beta_marginal()[0].tolist())),
                    "gamma": dict(zip(b.gammas.tolist(), b.gamma_marginal()[0].tolist())),
                }
            run.shots.append(shot)
        rec["people"] = predictor.num_present
        run.records.append(rec)
    run.stats = dict(predictor.stats)
    return run


_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f")


def draw_frame(ax, run: ReplayRun, i: int, vmax: float, trail: float = 4.0, t_start: float = 0.0, title: str = ""):
    """Draw video frame ``i`` of ``run`` on ``ax`` (cleared first); ``vmax`` tops the density scale
    (people per m^2), ``trail`` is the length (s) of the drawn paths, ``t_start`` the clock's zero.
    Returns the density's ``AxesImage`` (the map grid's cells must be uniform)."""
    from matplotlib.colors import PowerNorm

    s = run.shots[i]
    ax.cla()
    xe, ye = run.x_edges.numpy(), run.y_edges.numpy()
    dens = np.ma.masked_less(s["density"].T, 0.02 * vmax)  # near-empty cells stay white
    mesh = ax.imshow(
        dens,
        cmap="YlOrRd",
        norm=PowerNorm(0.6, vmin=0.0, vmax=vmax),
        origin="lower",
        extent=(xe[0], xe[-1], ye[0], ye[-1]),
        interpolation="nearest",
        aspect="equal",
        zorder=1,
    )
    t = s["t"]
    p = s["person"]
    if p is not None:  # goal particles of the chosen person, under the people
        g, w = p["goals"], p["goal_w"]
        ax.scatter(
            g[:, 0],
            g[:, 1],
            s=2.0 + 50.0 * w / max(w.max(), 1e-12),
            c="#3b3b3b",
            alpha=0.5,
            marker="D",
            linewidths=0,
            zorder=2,
        )
    for j, pid in enumerate(s["ids"]):
        c = _COLORS[pid % len(_COLORS)]
        tr = [q for q in run.trails.get(pid, []) if t - trail <= q[0] <= t + 1e-9]
        if tr:
            a = np.array(tr)
            ax.plot(a[:, 1], a[:, 2], "-", color=c, lw=1.6, alpha=0.85, zorder=3)
        m = s["mean"][j]
        ax.plot(np.r_[s["xy"][j, 0], m[:, 0]], np.r_[s["xy"][j, 1], m[:, 1]], "--", color=c, lw=1.1, zorder=3)
        ax.plot(m[:, 0], m[:, 1], ".", color=c, ms=4, zorder=3)
        ax.plot(s["xy"][j, 0], s["xy"][j, 1], "o", color=c, ms=6.5, mec="black", mew=0.7, zorder=5)
        ax.annotate(
            str(pid),
            (s["xy"][j, 0], s["xy"][j, 1]),
            xytext=(5, 5),
            textcoords="offset points",
            fontsize=6.5,
            color="0.15",
            zorder=6,
        )
    info = ""
    if p is not None:
        j = s["ids"].index(p["id"])
        ax.plot(s["xy"][j, 0], s["xy"][j, 1], "o", ms=12, mfc="none", mec="black", mew=1.4, zorder=5)
        bh = max(p["beta"], key=float)
        gh = max(p["gamma"], key=float)
        info = (
            f"person {p['id']} (ringed), grey diamonds: its goal particles (area ~ weight); "
            f"P(beta={bh:g}) = {p['beta'][bh]:.2f}, P(gamma={gh:g}) = {p['gamma'][gh]:.2f}"
        )
    ax.set_xlim(xe[0], xe[-1])
    ax.set_ylim(ye[0], ye[-1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)", fontsize=8)
    ax.set_ylabel("y (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, alpha=0.15, lw=0.5)
    ax.text(
        0.01,
        0.99,
        f"t = {t - t_start:5.1f} s   people: {len(s['ids'])}   latency: {s['latency_ms']:.0f} ms",
        transform=ax.transAxes,
        ha="left",
        va="top",
        fontsize=8,
        family="monospace",
        bbox=dict(boxstyle="round,pad=0.25", fc="white", ec="0.6", alpha=0.9),
        zorder=7,
    )
    legend = f"solid: last {trail:g} s; dashed with dots: mean forecast at the horizons"
    ax.set_title("\n".join(x for x in (title, legend, info) if x), fontsize=7, loc="left")
    return mesh


def render_replay(
    run: ReplayRun,
    out,
    frame_s: float,
    title: str = "",
    t_start: float = 0.0,
    snapshots: int = 3,
    dpi: int = 90,
    mp4: bool = True,
    progress: bool = True,
) -> list:
    """Draw every shot of ``run`` into ``out/replay.gif`` (and ``replay.mp4`` where ffmpeg is found),
    ``frame_s`` seconds per frame, plus ``snapshots`` evenly spaced frames as ``frame_<i>.png``.
    Returns the names of the files written."""
    from matplotlib.animation import FFMpegWriter, PillowWriter

    from ..utils.plotting import make_figure
    from ..utils.progress import progress_bar

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dens = np.concatenate([s["density"].ravel() for s in run.shots])
    vmax = float(np.quantile(dens[dens > 1e-3], 0.99)) if (dens > 1e-3).any() else 1.0
    span = (run.x_edges[-1] - run.x_edges[0]).item(), (run.y_edges[-1] - run.y_edges[0]).item()
    w = 7.5
    hgt = max(3.5, min(10.0, (w - 1.6) * span[1] / span[0] + 0.9))
    fig, ax = make_figure(1, 1, figsize=(w, hgt))
    mesh = draw_frame(ax, run, 0, vmax, t_start=t_start, title=title)
    cbar = fig.colorbar(mesh, ax=ax, shrink=0.85, pad=0.01, aspect=30)
    cbar.set_label("predicted people per m$^2$ (mean over the horizons)", fontsize=7)
    cbar.ax.tick_params(labelsize=6)
    fps = 1.0 / frame_s
    writers = [(PillowWriter(fps=fps), out / "replay.gif")]
    if mp4 and _ffmpeg_available():
        writers.append((FFMpegWriter(fps=fps), out / "replay.mp4"))
    snap_at = sorted({int(round(x)) for x in np.linspace(0, len(run.shots) - 1, snapshots)}) if snapshots > 0 else []
    tmp = [(wr, p, p.with_name(p.stem + ".partial" + p.suffix)) for wr, p in writers]
    outputs = []
    for wr, _, part in tmp:
        wr.setup(fig, str(part), dpi=dpi)
    try:
        for i in progress_bar(range(len(run.shots)), desc="draw", unit="frame", disable=not progress):
            draw_frame(ax, run, i, vmax, t_start=t_start, title=title)
            for wr, _, _ in tmp:
                wr.grab_frame()
            if i == 0:  # the layout of the first frame serves them all (a third of the drawing time)
                fig.set_layout_engine("none")
            if i in snap_at:
                p = out / f"frame_{i:04d}.png"
                fig.savefig(p, dpi=dpi)
                outputs.append(p.name)
    finally:
        for wr, _, _ in tmp:
            wr.finish()
    for _, p, part in tmp:
        os.replace(part, p)
        outputs.insert(0, p.name)
    return outputs


def _ffmpeg_available() -> bool:
    from matplotlib.animation import FFMpegWriter

    return shutil.which("ffmpeg") is not None and FFMpegWriter.isAvailable()


def replay(
    dataset: str,
    data,
    out,
    start: float = 0.0,
    duration: float | None = 30.0,
    person: int | None = None,
    model: HumanModel | None = None,
    preset: str = "default",
    horizons=None,
    particles: int | None = None,
    config: OnlineConfig | None = None,
    cell: float = 0.25,
    seed: int = 0,
    speed: float = 1.0,
    snapshots: int = 3,
    dpi: int = 90,
    mp4: bool = True,
    overwrite: bool = False,
    progress: bool = True,
    threads: int | None = None,
) -> dict:
    """Replay a recorded file through :class:`OnlinePredictor` and write the animation and ``replay.json``.

    Args:
        dataset: ``"eth-ucy"`` or ``"sfu-store-nav"``.
        data: the data file.
        out: output folder (``replay.gif``, ``replay.mp4`` where ffmpeg is found, ``replay.json``,
            ``frame_<i>.png`` snapshots).
        start, duration: the cut (s from the file's first time stamp; ``duration`` None: to the end).
        person: the id whose goal particles are drawn (default: the id seen most often).
        model: the :class:`HumanModel`; default :meth:`HumanModel.thesis` on the ``preset`` table at the
            data set's step (0.4 s ETH/UCY, 0.2 s SFU-Store-Nav).
        horizons: forecast horizons (s); default three multiples of the step up to about 3.6 s.
        particles: forecast particles ``M`` (default the model's).
        config: :class:`OnlineConfig`; default :meth:`OnlineConfig.for_dataset` with ``seed`` and a
            kernel of one cell.
        cell: map cell size (m).
        seed: the predictor's seed (when ``config`` is None).
        speed: playback speed (1 = real time).
        snapshots: how many evenly spaced frames to also write as PNG.
        dpi: resolution of the frames.
        mp4: also write ``replay.mp4`` when ffmpeg is available.
        overwrite: replace the outputs of an earlier replay in ``out`` (and files of it that git tracks).
        progress: progress bars.
        threads: torch threads for the run (None: as set).

    Returns:
        The ``replay.json`` dict (with ``outputs``: the files written).

    Raises:
        ValueError: bad arguments, or ``out`` holds an earlier replay and ``overwrite`` is false.
    """
    from ..model.ttr import PRESETS, load_or_build
    from ..utils.outputs import check_output_dir

    key = _dataset_key(dataset)
    out = check_output_dir(out, force=overwrite, what="replay output folder", writes=REPLAY_FILES)
    targets = [out / "replay.json", out / "replay.gif", out / "replay.mp4"]
    if not overwrite and any(p.exists() for p in targets):
        raise ValueError(
            f"{out} already holds a replay ({', '.join(p.name for p in targets if p.exists())}); "
            f"pass --overwrite or choose another --out"
        )
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be positive, got {speed}")
    if not (math.isfinite(cell) and cell > 0):
        raise ValueError(f"cell must be positive (m), got {cell}")
    frames = read_frames(key, data, start, duration)  # before the table: bad input fails fast
    out.mkdir(parents=True, exist_ok=True)
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        h = _STEP[key]
        if model is None:
            if preset not in PRESETS:
                raise ValueError(f"unknown table preset {preset!r}; choose from {sorted(PRESETS)}")
            model = HumanModel.thesis(load_or_build(PRESETS[preset], progress=progress), h=h)
        if abs(model.h - h) > 1e-9:
            raise ValueError(f"the model's step h = {model.h:g} s differs from {key}'s {h:g} s")
        if particles is not None:
            from dataclasses import replace as dc_replace

            model = HumanModel(
                model.policy,
                model.config,
                dc_replace(model.forecast, n_particles=int(particles)),
                name=model.name,
                info=model.info,
            )
        if horizons is None:
            k = max(1, int(round(1.2 / h)))
            horizons = tuple(round(k * j * h, 6) for j in (1, 2, 3))
        if config is None:
            config = OnlineConfig.for_dataset(key, seed=int(seed), bandwidth=float(cell))
        xe, ye = _map_grid(frames, cell)
        # untimed first calls (kernels, allocator, lazy imports), so the first frame's latency is the loop's
        warm = OnlinePredictor(model, horizons, config, x_edges=xe, y_edges=ye)
        for j in range(3):
            warm.observe(frames[0][0] + j * h, [0], frames[0][2][:1] if len(frames[0][2]) else [[0.0, 0.0]])
            warm.predict()
        predictor = OnlinePredictor(model, horizons, config, x_edges=xe, y_edges=ye)
        run = run_replay(frames, predictor, person=person, progress=progress)
    finally:
        torch.set_num_threads(old_threads)
    if not run.shots:
        raise ValueError("the cut holds no model step with anyone present: nothing to draw")

    title = (
        f"{Path(data).name} ({key}): forecasts {', '.join(f'{x:g}' for x in predictor.horizons)} s ahead, "
        f"M = {model.forecast.n_particles}"
    )
    outputs = render_replay(
        run, out, h / speed, title=title, t_start=frames[0][0], snapshots=snapshots, dpi=dpi, mp4=mp4, progress=progress
    )
    fps = speed / h
    lat = [r["latency_ms"] for r in run.records if "latency_ms" in r]
    obs = [r["observe_ms"] for r in run.records]
    result = {
        "dataset": key,
        "data": str(data),
        "start": start,
        "duration": duration,
        "h": h,
        "horizons": list(predictor.horizons),
        "person": run.person,
        "threads": threads or old_threads,
        "model": model.describe(),
        "config": asdict(config),
        "latency_ms": {
            "median": float(np.median(lat)),
            "p95": float(np.percentile(lat, 95)),
            "max": float(max(lat)),
            "what": "observe + predict (everyone present, occupancy grid included) per model step",
        },
        "observe_ms": {"median": float(np.median(obs)), "p95": float(np.percentile(obs, 95))},
        "people": {
            "max": max(r["people"] for r in run.records),
            "mean": float(np.mean([r["people"] for r in run.records])),
        },
        "frames": run.records,
        "video_frames": len(run.shots),
        "fps": fps,
        "stats": run.stats,
        "grid": {"cell_m": cell, "x": [float(xe[0]), float(xe[-1])], "y": [float(ye[0]), float(ye[-1])]},
        "outputs": outputs,
    }
    write_text_atomic(out / "replay.json", json.dumps(result, indent=1))
    return result
