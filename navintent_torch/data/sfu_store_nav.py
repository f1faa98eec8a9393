"""SFU-Store-Nav Vicon trajectories as Dubins-car tracks.

File format (``*_translation.csv``): no header; comma-separated
``unix_time [s], x [m], y [m], z [m]`` (``z``, the marker height, is ignored;
three columns are accepted too). The orientation file is not used: it is the
head's orientation, not the walking direction. Sampling is irregular (about
116 Hz) with tracking gaps.

Processing, per file:

1. Time stamps: an exact repeat of the previous time stamp is dropped (the
   later row; counted in ``stats["duplicate_times"]``); a time stamp earlier
   than the previous one raises :class:`DataError` naming the line.
2. Segments: the recording is cut at every gap longer than ``max_gap``
   (default 0.5 s: shorter gaps are bridged by the smoother, whose
   constant-acceleration interpolation over a couple of 0.2 s steps is sound;
   on the shipped 180 s recording this gives 2 segments; gaps cut are counted in
   ``stats["gaps_split"]``).
3. Smoothing (:func:`~navintent_torch.data.kalman.kalman_rts_smooth`),
   evaluated on the grid ``t_0 + k h`` of each segment, with ``meas_std``
   0.05 m and ``accel_std`` 0.5 m/s^2/sqrt(s). Vicon itself is mm-accurate, but
   the marker is on the hat and the head sways sideways by a few cm at the
   stride frequency (about 1 Hz), a motion the Dubins car does not have; the
   "measurement noise" is that sway. With these values the smoother's
   bandwidth, about ``(accel_std**2 * rate / meas_std**2) ** (1/6)`` = 4.7 rad/s
   (0.75 Hz) at 116 Hz, damps the sway and keeps turns and stops.
4. Heading, speed and controls (see :mod:`navintent_torch.data.smoothing`):
   heading held where the smoothed speed is below ``speed_threshold`` (0.15 m/s),
   ``heading_reliable`` False there and ``heading_std = pi/sqrt(3)``; speed
   clipped to ``[0, 2.2]`` m/s, ``omega`` to 1.5 rad/s and ``a`` to 1 m/s^2,
   clips counted per track (``clip_counts``) and in total (``stats``).

Two modes: ``causal=False`` (default) smooths with all samples of a segment
(RTS smoother): ground truth. ``causal=True`` uses, at each grid time, only the
samples up to that time (forward Kalman filter): the input of an online
predictor. Segments, names, grid times and lengths are the same in both, so the
two loads pair track by track (:func:`navintent_torch.data.load_paired`); see
:mod:`navintent_torch.data.smoothing`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .kalman import GATE_MAX_REJECTIONS, GATE_QUANTILE, GATE_STD
from .smoothing import TrackConfig, segment_durations, tracks_from_files
from .tracks import DataError, LoadResult, parse_files, read_numeric_table, resolve_files

__all__ = ["load_sfu_store_nav", "read_sfu_file", "SFU_DEFAULTS", "SOURCE"]

SOURCE = "sfu-store-nav"

SFU_DEFAULTS = dict(
    h=0.2,
    max_gap=0.5,
    accel_std=0.5,
    meas_std=0.05,
    speed_threshold=0.15,
    min_steps=2,
    causal=False,
    gate_quantile=GATE_QUANTILE,
    gate_std=GATE_STD,
    gate_max_rejections=GATE_MAX_REJECTIONS,
)
"""Default loader parameters (see :func:`load_sfu_store_nav`)."""


def _refuse_angles(path, vals: np.ndarray) -> None:
    """Refuse an orientation file under another name: all three value columns are angles in
    ``[-pi, pi]`` and the last one, which in a translation file is the marker's height (about
    1.2-1.9 m on a hat, one sign, a few cm of spread), takes both signs over more than a radian."""
    if vals.shape[1] != 4 or vals.shape[0] < 10:
        return
    v = vals[:, 1:]
    z = v[:, 2]
    if np.abs(v).max() <= np.pi + 1e-6 and z.min() < 0 < z.max() and z.max() - z.min() > 1.0:
        raise DataError(
            f"{path}: its three value columns all lie in [-pi, pi] and the last one (a marker height in "
            f"a translation file) spans {z.min():.2f} to {z.max():.2f}: this looks like an orientation "
            f"file (rotation angles, rad), not positions; pass the matching *_translation.csv"
        )


def read_sfu_file(path, max_gap: float = SFU_DEFAULTS["max_gap"]) -> dict:
    """Read and check one translation file and cut it into segments.

    Returns:
        dict with ``times (N,)`` float64 s, ``xy (N, 2)`` float64 m, ``seg (N,)``
        int64 segment index (0-based, contiguous), ``rows`` (data rows read),
        ``duplicate_times`` (rows dropped), ``gaps_split``.

    Raises:
        DataError: empty file, header, non-numeric field, wrong column count,
            decreasing time stamp, fewer than two distinct samples, or an orientation file
            (named so, or whose columns are angles: see :func:`_refuse_angles`).
    """
    if "orientation" in Path(path).name.lower():
        raise DataError(
            f"{path}: an orientation file (rotation angles of the marker), not positions; pass the "
            f"matching *_translation.csv"
        )
    vals, lines = read_numeric_table(path, (3, 4), ",", "unix_time, x, y, z")
    _refuse_angles(path, vals)
    t = vals[:, 0]
    if t.size < 2:
        raise DataError(f"{path}: only one sample (line {lines[0]}); a track needs at least two")
    dt = np.diff(t)
    back = np.nonzero(dt < 0)[0]
    if back.size:
        i = back[0] + 1
        raise DataError(
            f"{path}:{lines[i]}: time stamp {t[i]!r} is earlier than the previous one {t[i - 1]!r} "
            f"(line {lines[i - 1]}); time stamps must increase"
        )
    keep = np.r_[True, dt > 0]
    dup = int((~keep).sum())
    t, xy = t[keep], vals[keep, 1:3]
    if t.size < 2:
        raise DataError(f"{path}: only one distinct time stamp; a track needs at least two samples")
    brk = np.diff(t) > max_gap
    seg = np.r_[0, np.cumsum(brk)]
    return dict(
        times=t,
        xy=xy,
        seg=seg.astype(np.int64),
        rows=int(vals.shape[0]),
        duplicate_times=dup,
        gaps_split=int(brk.sum()),
    )


def load_sfu_store_nav(
    path: str | os.PathLike,
    h: float = SFU_DEFAULTS["h"],
    max_gap: float = SFU_DEFAULTS["max_gap"],
    accel_std: float = SFU_DEFAULTS["accel_std"],
    meas_std: float = SFU_DEFAULTS["meas_std"],
    speed_threshold: float = SFU_DEFAULTS["speed_threshold"],
    min_steps: int = SFU_DEFAULTS["min_steps"],
    progress: bool = False,
    causal: bool = SFU_DEFAULTS["causal"],
    gate_quantile: float | None = SFU_DEFAULTS["gate_quantile"],
    gate_std: float = SFU_DEFAULTS["gate_std"],
    gate_max_rejections: int = SFU_DEFAULTS["gate_max_rejections"],
) -> LoadResult:
    """Load SFU-Store-Nav translation files as tracks on the step ``h``.

    Args:
        path: a translation CSV, or a directory (its ``*_translation.csv`` /
            ``*.csv`` files without ``orientation`` in the name).
        h: output time step (s).
        max_gap: recordings are cut at gaps between samples longer than this (s).
        accel_std: smoother jerk noise (m/s^2 per sqrt(s)).
        meas_std: smoother position noise (m).
        speed_threshold: smoothed speed (m/s) above which the heading is reliable.
        min_steps: shortest segment kept (states on the grid); shorter ones are
            dropped (``stats["dropped_short"]``).
        progress: show progress bars (files, smoother).
        causal: False: smoothed states (ground truth); True: states estimated
            from the samples up to each grid time only (an online predictor's
            input); the tracks' names, times and lengths are the same.

    Returns:
        :class:`LoadResult`; ``tracks`` named ``"<file>:seg<NNN>"`` with
        ``recording`` the file name and absolute Unix ``times``. ``stats`` adds
        ``rows``, ``duplicate_times`` and ``gaps_split`` to the common keys.

    Raises:
        DataError: a bad file passed explicitly (see :func:`read_sfu_file`), or
            one with no segment of ``min_steps`` steps; a directory with no good file.
    """
    if not (max_gap > 0):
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
        d = read_sfu_file(f, max_gap)
        dur = segment_durations(d["seg"], d["times"], int(d["seg"][-1]) + 1)
        if not (dur >= (settings.min_steps - 1) * h - 1e-9).any():
            raise DataError(
                f"{f}: no segment (cut at gaps > {max_gap} s) spans {settings.min_steps} steps of "
                f"{h} s; longest lasts {dur.max():.3g} s"
            )
        return d

    parsed, skipped = parse_files(files, explicit, parse, progress=progress, desc="SFU-Store-Nav files")
    names = [[f"{f.name}:seg{j:03d}" for j in range(int(d["seg"][-1]) + 1)] for f, d in parsed]
    tracks, st = tracks_from_files(parsed, names, settings, SOURCE, progress=progress)
    st.update(
        files_read=len(parsed),
        files_skipped=len(skipped),
        rows=sum(d["rows"] for _, d in parsed),
        duplicate_times=sum(d["duplicate_times"] for _, d in parsed),
        gaps_split=sum(d["gaps_split"] for _, d in parsed),
    )
    return LoadResult(tracks=tracks, skipped=skipped, stats=st)
