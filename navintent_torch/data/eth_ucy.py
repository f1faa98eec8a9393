"""ETH/UCY pedestrian trajectories as Dubins-car tracks.

File format (``*.txt``): no header; one row per pedestrian per annotated frame,
``frame  pedestrian_id  x [m]  y [m]`` separated by tabs or any whitespace;
frame numbers and ids may be written as floats (``780.0``). Annotated frames
are ``frame_step`` = 10 frame numbers (``annotation_step`` = 0.4 s) apart, so
a frame number ``f`` is at time ``f * 0.04`` s.

Processing, per file:

1. Rows are grouped by pedestrian and sorted by frame (the file's row order
   does not matter); a repeated ``(frame, pedestrian)`` pair raises
   :class:`DataError` naming both lines.
2. A pedestrian's track is cut wherever frames are missing (consecutive
   annotated frames more than ``max_gap`` apart; default 1.5 annotation steps,
   so any missing frame cuts; counted in ``stats["gaps_split"]``); parts are
   named ``"<file>:ped<id>"``, or ``"<file>:ped<id>.<part>"`` when cut.
3. Smoothing on the native step (``h`` = 0.4 s, the grid then coincides with
   the annotated frames) with ``meas_std`` 0.05 m (hand-annotated positions
   are good to several cm) and ``accel_std`` 1 m/s^2/sqrt(s); heading, speed,
   controls and clip counts as for SFU-Store-Nav (see
   :mod:`navintent_torch.data.smoothing`). Parts shorter than ``min_steps``
   (e.g. a pedestrian seen in a single frame) are dropped and counted in
   ``stats["dropped_short"]``.
4. Mode: ``causal=False`` (default) smooths with all annotations of a track
   (RTS smoother): ground truth. ``causal=True`` uses, at each frame, only the
   annotations up to that frame (forward Kalman filter): the input of an online
   predictor (e.g. the 8 observed steps of the usual protocol). Tracks, names,
   times and lengths are the same in both, so the two loads pair track by track
   (:func:`navintent_torch.data.load_paired`).

Known issue of the common ``biwi_eth.txt`` (the Social-LSTM/Social-GAN
release): its annotations were interpolated from the original 6-frame spacing
to a 10-frame one while the 0.4 s step was kept, so at 0.4 s its pedestrians
walk at a median 2.4 m/s and about 70 % of its speeds exceed 2.2 m/s (clipped
and counted in ``clip_counts["v"]``). The loader does not silently rescale it;
load that file with ``annotation_step=0.4 * 10 / 6`` (and ``h`` to match) for
the original time base.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .kalman import GATE_MAX_REJECTIONS, GATE_QUANTILE, GATE_STD
from .smoothing import TrackConfig, segment_durations, tracks_from_files
from .tracks import DataError, LoadResult, parse_files, read_numeric_table, resolve_files

__all__ = [
    "load_eth_ucy",
    "read_eth_ucy_file",
    "ETH_UCY_DEFAULTS",
    "SOURCE",
    "ETH_UCY_SCENES",
    "TRAINING_ONLY",
    "scene_files",
    "training_files",
]

ETH_UCY_SCENES = {
    "eth": ("biwi_eth",),
    "hotel": ("biwi_hotel",),
    "univ": ("students001", "students003"),
    "zara1": ("crowds_zara01",),
    "zara2": ("crowds_zara02",),
}
"""The five test scenes of the standard leave-one-scene-out protocol (Social-GAN, Trajectron++) and
their files (without ``.txt``)."""

TRAINING_ONLY = ("uni_examples", "crowds_zara03")
"""Files that are only ever trained on."""


def scene_files(root: str | os.PathLike, scene: str) -> list[Path]:
    """The whole-scene files of ``scene`` present in ``root`` (missing ones are left out)."""
    if scene not in ETH_UCY_SCENES:
        raise ValueError(f"unknown ETH/UCY scene {scene!r}; choose from {sorted(ETH_UCY_SCENES)}")
    return [Path(root) / f"{f}.txt" for f in ETH_UCY_SCENES[scene] if (Path(root) / f"{f}.txt").is_file()]


def training_files(root: str | os.PathLike, holdout: str | None) -> tuple[list[Path], list[Path]]:
    """``(train, val)`` files of every scene but ``holdout`` (leave one scene out): the
    ``train/<file>_train.txt`` and ``val/<file>_val.txt`` splits in ``root``, the training-only files
    included. ``holdout=None`` keeps every scene.

    Raises:
        DataError: ``root`` has no ``train/`` and ``val/`` splits, or nothing is left to train on.
    """
    root = Path(root)
    if holdout is not None and holdout not in ETH_UCY_SCENES:
        raise ValueError(f"unknown ETH/UCY scene {holdout!r}; choose from {sorted(ETH_UCY_SCENES)}")
    if not (root / "train").is_dir() or not (root / "val").is_dir():
        raise DataError(f"{root} has no train/ and val/ splits (see shared/data/README.md)")
    held = set(ETH_UCY_SCENES[holdout]) if holdout else set()
    names = [f for fs in ETH_UCY_SCENES.values() for f in fs] + list(TRAINING_ONLY)
    train = [
        root / "train" / f"{n}_train.txt"
        for n in names
        if n not in held and (root / "train" / f"{n}_train.txt").is_file()
    ]
    val = [root / "val" / f"{n}_val.txt" for n in names if n not in held and (root / "val" / f"{n}_val.txt").is_file()]
    if not train or not val:
        raise DataError(f"no training or validation files left in {root} without scene {holdout!r}")
    return train, val


SOURCE = "eth-ucy"

ETH_UCY_DEFAULTS = dict(
    h=0.4,
    annotation_step=0.4,
    frame_step=10.0,
    max_gap=None,
    accel_std=1.0,
    meas_std=0.05,
    speed_threshold=0.15,
    min_steps=2,
    causal=False,
    gate_quantile=GATE_QUANTILE,
    gate_std=GATE_STD,
    gate_max_rejections=GATE_MAX_REJECTIONS,
)
"""Default loader parameters (see :func:`load_eth_ucy`); ``max_gap=None`` means ``1.5 * annotation_step``."""


def _fmt_id(pid: float) -> str:
    return str(int(pid)) if float(pid).is_integer() else repr(float(pid))


def read_eth_ucy_file(
    path, annotation_step: float = 0.4, frame_step: float = 10.0, max_gap: float | None = None
) -> dict:
    """Read and check one ETH/UCY file and cut it into per-pedestrian segments.

    Returns:
        dict with ``times (N,)`` float64 s (``frame * annotation_step /
        frame_step``), ``xy (N, 2)`` float64 m, ``seg (N,)`` int64 segment index
        (rows sorted by segment then time), ``names`` (one per segment),
        ``rows``, ``pedestrians``, ``gaps_split``.

    Raises:
        DataError: empty file, header, non-numeric field, wrong column count,
            a repeated (frame, pedestrian), or a file of a single row.
    """
    gap = 1.5 * annotation_step if max_gap is None else float(max_gap)
    vals, lines = read_numeric_table(path, (4,), None, "frame, pedestrian_id, x, y")
    if vals.shape[0] < 2:
        raise DataError(f"{path}: only one row (line {lines[0]}); a track needs at least two samples")
    frame, pid = vals[:, 0], vals[:, 1]
    order = np.lexsort((frame, pid))  # by pedestrian, then frame
    frame, pid, xy, lines = frame[order], pid[order], vals[order, 2:4], lines[order]
    same_ped = pid[1:] == pid[:-1]
    dup = np.nonzero(same_ped & (frame[1:] == frame[:-1]))[0]
    if dup.size:
        i = dup[0]
        a, b = sorted((lines[i], lines[i + 1]))
        raise DataError(
            f"{path}:{b}: pedestrian {_fmt_id(pid[i])} appears twice in frame {frame[i]:g} (lines {a} and {b})"
        )
    times = frame * (annotation_step / frame_step)
    gap_cut = same_ped & (np.diff(times) > gap)
    brk = ~same_ped | gap_cut
    seg = np.r_[0, np.cumsum(brk)].astype(np.int64)
    n_seg = int(seg[-1]) + 1
    first = np.r_[0, np.nonzero(brk)[0] + 1]  # first row of each segment
    seg_pid = pid[first]
    new_ped = np.r_[True, seg_pid[1:] != seg_pid[:-1]]
    ped_start = np.maximum.accumulate(np.where(new_ped, np.arange(n_seg), 0))
    part = np.arange(n_seg) - ped_start
    n_parts = np.bincount(ped_start, minlength=n_seg)[ped_start]
    names = [
        f"{Path(path).name}:ped{_fmt_id(p)}" + (f".{k}" if n > 1 else "")
        for p, k, n in zip(seg_pid.tolist(), part.tolist(), n_parts.tolist())
    ]
    return dict(
        times=times,
        xy=xy,
        seg=seg,
        names=names,
        rows=int(vals.shape[0]),
        pedestrians=int(new_ped.sum()),
        gaps_split=int(gap_cut.sum()),
    )


def load_eth_ucy(
    path: str | os.PathLike,
    h: float = ETH_UCY_DEFAULTS["h"],
    annotation_step: float = ETH_UCY_DEFAULTS["annotation_step"],
    frame_step: float = ETH_UCY_DEFAULTS["frame_step"],
    max_gap: float | None = None,
    accel_std: float = ETH_UCY_DEFAULTS["accel_std"],
    meas_std: float = ETH_UCY_DEFAULTS["meas_std"],
    speed_threshold: float = ETH_UCY_DEFAULTS["speed_threshold"],
    min_steps: int = ETH_UCY_DEFAULTS["min_steps"],
    progress: bool = False,
    causal: bool = ETH_UCY_DEFAULTS["causal"],
    gate_quantile: float | None = ETH_UCY_DEFAULTS["gate_quantile"],
    gate_std: float = ETH_UCY_DEFAULTS["gate_std"],
    gate_max_rejections: int = ETH_UCY_DEFAULTS["gate_max_rejections"],
) -> LoadResult:
    """Load ETH/UCY files as per-pedestrian tracks on the step ``h``.

    Args:
        path: one ``.txt`` file, or a directory (its ``*.txt`` files, not those
            in sub-directories such as ``train/``).
        h: output time step (s); the native 0.4 s by default.
        annotation_step: time between annotated frames (s).
        frame_step: frame numbers between annotated frames.
        max_gap: a pedestrian's track is cut where consecutive annotations are
            more than this apart (s); None: ``1.5 * annotation_step``.
        accel_std: smoother jerk noise (m/s^2 per sqrt(s)).
        meas_std: smoother position noise (m).
        speed_threshold: smoothed speed (m/s) above which the heading is reliable.
        min_steps: shortest track kept (states); shorter parts are dropped.
        progress: show progress bars (files, smoother).
        causal: False: smoothed states (ground truth); True: states estimated
            from the annotations up to each frame only (an online predictor's
            input); the tracks' names, times and lengths are the same.

    Returns:
        :class:`LoadResult`; ``recording`` is the file name, ``times`` are
        ``frame * 0.04`` s. ``stats`` adds ``rows``, ``pedestrians`` and
        ``gaps_split`` to the common keys.

    Raises:
        DataError: a bad file passed explicitly (see :func:`read_eth_ucy_file`),
            or one with no track of ``min_steps`` steps; a directory with no good file.
    """
    if not (annotation_step > 0 and frame_step > 0):
        raise ValueError(f"annotation_step and frame_step must be positive, got {annotation_step}, {frame_step}")
    if max_gap is not None and not (max_gap > 0):
        raise ValueError(f"max_gap must be positive, got {max_gap}")
    settings = TrackConfig(
        h=h,
        accel_std=accel_std,
        meas_std=meas_std,
        speed_threshold=speed_threshold,
        min_steps=min_steps,
        causal=causal,
        gate_quantile=gate_quantile,
        gate_std=gate_std,
        gate_max_rejections=gate_max_rejections,
    )
    files, explicit = resolve_files(path, SOURCE)

    def parse(f):
        d = read_eth_ucy_file(f, annotation_step, frame_step, max_gap)
        dur = segment_durations(d["seg"], d["times"], len(d["names"]))
        if not (dur >= (settings.min_steps - 1) * h - 1e-9).any():
            raise DataError(
                f"{f}: no pedestrian track spans {settings.min_steps} steps of {h} s (longest lasts {dur.max():.3g} s)"
            )
        return d

    parsed, skipped = parse_files(files, explicit, parse, progress=progress, desc="ETH/UCY files")
    tracks, st = tracks_from_files(parsed, [d["names"] for _, d in parsed], settings, SOURCE, progress=progress)
    st.update(
        files_read=len(parsed),
        files_skipped=len(skipped),
        rows=sum(d["rows"] for _, d in parsed),
        pedestrians=sum(d["pedestrians"] for _, d in parsed),
        gaps_split=sum(d["gaps_split"] for _, d in parsed),
    )
    return LoadResult(tracks=tracks, skipped=skipped, stats=st)
