"""Track container, batching, time splits, track files and data-file discovery.

A :class:`Track` is one continuous trajectory of one person resampled on a
fixed step ``h``: states ``z_k = (x, y, theta, v)`` at times ``t_k = t_0 + k h``
and the controls ``u_k = (omega, a)`` that take ``z_k`` to ``z_{k+1}`` under the
Euler dynamics of :mod:`navintent_torch.model.dynamics` (exactly for ``theta`` and
``v``; approximately for ``x, y``, which come from a smoother).

Everything here is plain data: tensors are float64 on the CPU as the loaders
make them (a :class:`Track` accepts any floating dtype/device and keeps it).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..model.dynamics import A_MAX, OMEGA_MAX, V_MAX
from ..utils.checkpoints import atomic_save, read_versioned

__all__ = [
    "common_step",
    "DataError",
    "Track",
    "LoadResult",
    "pad_tracks",
    "pad_measured",
    "split_tracks_by_time",
    "save_tracks",
    "load_tracks",
    "resolve_files",
    "read_numeric_table",
    "parse_files",
    "DATASETS",
    "TRACKS_FORMAT",
    "TRACKS_VERSION",
]

TRACKS_FORMAT = "navintent-tracks"
TRACKS_VERSION = 1

DATASETS = ("sfu-store-nav", "eth-ucy")
"""Names of the supported data sets (see :func:`resolve_files`)."""

_TIME_TOL = 1e-5
"""Tolerance (s) on ``times[k+1] - times[k] == h``; absolute Unix times in float64
carry about 2e-7 s of rounding."""

_BOUND_TOL = 1e-9


class DataError(ValueError):
    """A data file, track file or track is malformed; the message names the file
    (and line, where there is one) and the problem."""


@dataclass
class Track:
    """One person's trajectory on a fixed time step.

    Attributes:
        states: ``(T, 4)`` states ``(x [m], y [m], theta [rad], v [m/s])``,
            ``theta`` in ``[-pi, pi)``, ``v`` in ``[0, V_MAX]``.
        controls: ``(T-1, 2)`` controls ``(omega [rad/s], a [m/s^2])``; control
            ``k`` takes state ``k`` to state ``k+1`` (within the bounds
            ``|omega| <= OMEGA_MAX``, ``|a| <= A_MAX``).
        times: ``(T,)`` times (s; absolute, e.g. Unix time for SFU-Store-Nav,
            ``frame * 0.04`` for ETH/UCY), spaced by ``h``.
        h: time step (s).
        heading_reliable: ``(T,)`` bool; False where the person stood (smoothed
            speed below the loader's threshold) and ``theta`` is a held value.
        heading_std: ``(T,)`` heading standard deviation (rad); ``pi/sqrt(3)``
            (a uniform heading) where the heading is unreliable.
        name: file name plus segment or pedestrian id, e.g. ``"x_translation.csv:seg001"``.
        source: data set name (``"sfu-store-nav"``, ``"eth-ucy"``, ``"synthetic"``...).
        clip_counts: number of clipped values, keys ``"omega"``, ``"a"`` (controls
            clipped to their bounds) and ``"v"`` (speeds clipped to ``[0, V_MAX]``).
        recording: which recording (file) the track comes from; tracks with the
            same ``recording`` share a clock (see :func:`split_tracks_by_time`).
        control_clipped: optional ``(T-1, 2)`` bool, which ``(omega, a)`` were clipped.
        speed_clipped: optional ``(T,)`` bool, which speeds were clipped.
        meta: plain metadata (str/int/float/bool values), e.g. the position
            residual of the Euler dynamics ``position_residual_rms`` (m).
        measured: optional ``(T, 2)`` float the raw measured position (m) at each
            step: the latest sample the loader's gate let through as it came
            since the step before, moved to the step's time by the load's velocity
            estimate (the causal filter's in a causal load, as the online
            predictor moves its detections; the smoother's in a smoothed load),
            the sample itself where it falls on the step, NaN (both coordinates)
            where there was none; what a forecast that starts from the latest
            measured positions reads (``ForecastConfig.start``).

    Raises:
        DataError: on inconsistent shapes, non-finite values, times not spaced by
            ``h``, or states/controls outside the model's bounds.
    """

    states: torch.Tensor
    controls: torch.Tensor
    times: torch.Tensor
    h: float
    heading_reliable: torch.Tensor
    heading_std: torch.Tensor
    name: str
    source: str
    clip_counts: dict = field(default_factory=dict)
    recording: str = ""
    control_clipped: torch.Tensor | None = None
    speed_clipped: torch.Tensor | None = None
    meta: dict = field(default_factory=dict)
    measured: torch.Tensor | None = None

    def __post_init__(self):
        n = self.name
        for key in ("states", "controls", "times", "heading_std"):
            t = getattr(self, key)
            if not isinstance(t, torch.Tensor) or not t.is_floating_point():
                raise DataError(f"track {n!r}: {key} must be a floating-point tensor")
            if not torch.isfinite(t).all():
                raise DataError(f"track {n!r}: {key} contains NaN or inf")
        if self.states.dim() != 2 or self.states.shape[1] != 4 or self.states.shape[0] < 1:
            raise DataError(f"track {n!r}: states must have shape (T, 4), T >= 1, got {tuple(self.states.shape)}")
        T = self.states.shape[0]
        if tuple(self.controls.shape) != (T - 1, 2):
            raise DataError(f"track {n!r}: controls must have shape ({T - 1}, 2), got {tuple(self.controls.shape)}")
        for key in ("times", "heading_std"):
            if tuple(getattr(self, key).shape) != (T,):
                raise DataError(f"track {n!r}: {key} must have shape ({T},), got {tuple(getattr(self, key).shape)}")
        if (
            not isinstance(self.heading_reliable, torch.Tensor)
            or self.heading_reliable.dtype != torch.bool
            or tuple(self.heading_reliable.shape) != (T,)
        ):
            raise DataError(f"track {n!r}: heading_reliable must be a bool tensor of shape ({T},)")
        if self.control_clipped is not None and (
            self.control_clipped.dtype != torch.bool or tuple(self.control_clipped.shape) != (T - 1, 2)
        ):
            raise DataError(f"track {n!r}: control_clipped must be a bool tensor of shape ({T - 1}, 2)")
        if self.speed_clipped is not None and (
            self.speed_clipped.dtype != torch.bool or tuple(self.speed_clipped.shape) != (T,)
        ):
            raise DataError(f"track {n!r}: speed_clipped must be a bool tensor of shape ({T},)")
        if self.measured is not None:
            m = self.measured
            if (
                not isinstance(m, torch.Tensor)
                or not m.is_floating_point()
                or tuple(m.shape) != (T, 2)
                or m.device != self.states.device
            ):
                raise DataError(
                    f"track {n!r}: measured must be a floating-point tensor of shape ({T}, 2) on the states' device"
                )
            nan = torch.isnan(m)
            if bool(torch.isinf(m).any()) or bool((nan[:, 0] != nan[:, 1]).any()):
                raise DataError(f"track {n!r}: measured has inf or a row with one coordinate NaN (NaN in both: none)")
        self.h = float(self.h)
        if not (self.h > 0 and math.isfinite(self.h)):
            raise DataError(f"track {n!r}: h must be positive, got {self.h}")
        if T > 1:
            dt = torch.diff(self.times)
            worst = (dt - self.h).abs().max().item()
            if worst > _TIME_TOL:
                raise DataError(f"track {n!r}: times are not spaced by h={self.h} s (worst deviation {worst:.3g} s)")
        th, v = self.states[:, 2], self.states[:, 3]
        if (th < -math.pi - 1e-9).any() or (th >= math.pi + 1e-9).any():
            raise DataError(f"track {n!r}: theta must lie in [-pi, pi)")
        if (v < -_BOUND_TOL).any() or (v > V_MAX + _BOUND_TOL).any():
            raise DataError(f"track {n!r}: speeds must lie in [0, {V_MAX}] m/s, got [{v.min():.3g}, {v.max():.3g}]")
        if T > 1:
            w, a = self.controls[:, 0], self.controls[:, 1]
            if (w.abs() > OMEGA_MAX + _BOUND_TOL).any() or (a.abs() > A_MAX + _BOUND_TOL).any():
                raise DataError(f"track {n!r}: controls exceed |omega| <= {OMEGA_MAX} rad/s or |a| <= {A_MAX} m/s^2")
        if (self.heading_std < 0).any():
            raise DataError(f"track {n!r}: heading_std must be non-negative")
        self.clip_counts = {str(k): int(v) for k, v in dict(self.clip_counts).items()}

    def __len__(self) -> int:
        return self.states.shape[0]

    @property
    def duration(self) -> float:
        """``(T - 1) h`` (s)."""
        return (len(self) - 1) * self.h

    def slice(self, start: int, stop: int, name: str | None = None) -> Track:
        """The sub-track of states ``start:stop`` (and the controls between them).

        Clip counts are recomputed from ``control_clipped``/``speed_clipped``
        when present, otherwise the result has empty ``clip_counts``.
        """
        T = len(self)
        start, stop, _ = slice(start, stop).indices(T)
        if stop - start < 1:
            raise DataError(f"track {self.name!r}: empty slice {start}:{stop}")
        cc = None if self.control_clipped is None else self.control_clipped[start : stop - 1]
        sc = None if self.speed_clipped is None else self.speed_clipped[start:stop]
        counts = {}
        if cc is not None:
            counts["omega"] = int(cc[:, 0].sum())
            counts["a"] = int(cc[:, 1].sum())
        if sc is not None:
            counts["v"] = int(sc.sum())
        return Track(
            states=self.states[start:stop],
            controls=self.controls[start : stop - 1],
            times=self.times[start:stop],
            h=self.h,
            heading_reliable=self.heading_reliable[start:stop],
            heading_std=self.heading_std[start:stop],
            name=self.name if name is None else name,
            source=self.source,
            clip_counts=counts,
            recording=self.recording,
            control_clipped=cc,
            speed_clipped=sc,
            meta=dict(self.meta),
            measured=None if self.measured is None else self.measured[start:stop],
        )


@dataclass
class LoadResult:
    """What a loader returns.

    Attributes:
        tracks: the tracks, in file order then time (or pedestrian id) order.
        skipped: ``(file, reason)`` for every file of a directory that could not
            be read (a file passed explicitly raises :class:`DataError` instead).
        stats: totals: ``files_read``, ``files_skipped``, ``samples`` (raw rows
            used), ``segments`` (tracks), ``steps`` (states over all tracks),
            ``dropped_short`` (segments too short for ``min_steps``),
            ``clip_counts`` (dict, summed), ``position_residual_rms`` (m) and
            loader-specific counts (documented by each loader).
    """

    tracks: list
    skipped: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)


def common_step(tracks: list[Track], what: str = "tracks") -> float:
    """The time step ``h`` (s) shared by ``tracks``: the data's step, which the model's step must match.

    Raises:
        DataError: no tracks, or tracks with different steps.
    """
    if len(tracks) == 0:
        raise DataError(f"{what}: no tracks, so no time step")
    hs = {t.h for t in tracks}
    if max(hs) - min(hs) > 1e-12:
        raise DataError(f"{what}: tracks have different time steps {sorted(hs)}")
    return float(tracks[0].h)


def pad_tracks(tracks: list[Track]):
    """Stack tracks of different lengths into padded batch tensors.

    Args:
        tracks: non-empty list of :class:`Track` with the same ``h``, dtype and device.

    Returns:
        ``(states, controls, mask, lengths)``: ``states (B, Tmax, 4)``,
        ``controls (B, Tmax-1, 2)``, ``mask (B, Tmax)`` bool (True on real
        states), ``lengths (B,)`` int64. Padding repeats each track's last state
        and uses zero controls; control ``k`` of track ``b`` is real iff
        ``mask[b, k+1]``.
    """
    if len(tracks) == 0:
        raise DataError("pad_tracks needs at least one track")
    common_step(tracks, "pad_tracks")
    ref = tracks[0].states
    lengths = torch.tensor([len(t) for t in tracks], dtype=torch.int64, device=ref.device)
    Tmax = int(lengths.max())
    B = len(tracks)
    states = torch.nn.utils.rnn.pad_sequence([t.states for t in tracks], batch_first=True)
    controls = ref.new_zeros(B, max(Tmax - 1, 0), 2)
    if Tmax > 1:
        ctrl = torch.nn.utils.rnn.pad_sequence(
            [t.controls if len(t) > 1 else ref.new_zeros(0, 2) for t in tracks], batch_first=True
        )
        controls[:, : ctrl.shape[1]] = ctrl
    ar = torch.arange(Tmax, device=ref.device)
    mask = ar[None, :] < lengths[:, None]
    last = states[torch.arange(B, device=ref.device), lengths - 1]  # (B, 4)
    states = torch.where(mask[..., None], states, last[:, None, :])
    return states, controls, mask, lengths


def pad_measured(tracks: list[Track]) -> torch.Tensor | None:
    """``(B, Tmax, 2)`` the tracks' measured positions (m), NaN where none and past a track's end;
    ``None`` where no track has them (a track without them, among others with them, is all NaN)."""
    if not tracks or all(t.measured is None for t in tracks):
        return None
    ref = tracks[0].states
    Tmax = max(len(t) for t in tracks)
    out = torch.full((len(tracks), Tmax, 2), math.nan, dtype=ref.dtype, device=ref.device)
    for b, t in enumerate(tracks):  # set-up only
        if t.measured is not None:
            out[b, : len(t)] = t.measured.to(ref.dtype)
    return out


def split_tracks_by_time(tracks: list[Track], fraction: float, min_steps: int = 2):
    """Split tracks at a time cut: the first ``fraction`` of each recording to
    train, the rest to test (SFU-Store-Nav's "first 70 % to fit, last 30 % to report").

    The cut of a recording (tracks sharing ``recording``) is
    ``t_cut = t_start + fraction (t_end - t_start)`` over the times of all its
    tracks. States at ``times <= t_cut`` go to train, later ones to test; a track
    straddling the cut is cut in two (the one control across the cut is
    dropped; names get ``"@train"``/``"@test"``). Parts with fewer than
    ``min_steps`` states are dropped.

    Args:
        tracks: list of :class:`Track`.
        fraction: in ``(0, 1)``.
        min_steps: smallest part kept (states), >= 1.

    Returns:
        ``(train, test)``: two lists of :class:`Track`.
    """
    if not (0.0 < float(fraction) < 1.0):
        raise ValueError(f"fraction must lie in (0, 1), got {fraction}")
    if min_steps < 1:
        raise ValueError(f"min_steps must be >= 1, got {min_steps}")
    span: dict[str, list[float]] = {}
    for t in tracks:
        lo, hi = float(t.times[0]), float(t.times[-1])
        s = span.setdefault(t.recording, [lo, hi])
        s[0], s[1] = min(s[0], lo), max(s[1], hi)
    train, test = [], []
    for t in tracks:
        lo, hi = span[t.recording]
        cut = lo + float(fraction) * (hi - lo)
        m = int((t.times <= cut).sum())  # times are increasing: states [0, m) before the cut
        T = len(t)
        if m == T:
            parts = [(train, t)]
        elif m == 0:
            parts = [(test, t)]
        else:
            parts = [(train, t.slice(0, m, t.name + "@train")), (test, t.slice(m, T, t.name + "@test"))]
        for dest, part in parts:
            if len(part) >= min_steps:
                dest.append(part)
    return train, test


_TENSOR_FIELDS = ("states", "controls", "times", "heading_reliable", "heading_std")
_PLAIN_TYPES = (str, int, float, bool, type(None))


def save_tracks(path: str | os.PathLike, tracks: list[Track]) -> None:
    """Write tracks to ``path`` with ``torch.save`` (plain tensors and metadata;
    readable with ``weights_only=True``). Tensors are stored on the CPU.

    Raises:
        DataError: a track's ``meta`` holds something other than str/int/float/bool/None.
    """
    items = []
    for t in tracks:
        for k, v in t.meta.items():
            if not isinstance(v, _PLAIN_TYPES):
                raise DataError(f"track {t.name!r}: meta[{k!r}] is a {type(v).__name__}; only plain values are saved")
        d = {k: getattr(t, k).detach().cpu() for k in _TENSOR_FIELDS}
        d.update(
            h=float(t.h),
            name=str(t.name),
            source=str(t.source),
            recording=str(t.recording),
            clip_counts=dict(t.clip_counts),
            meta=dict(t.meta),
            control_clipped=None if t.control_clipped is None else t.control_clipped.cpu(),
            speed_clipped=None if t.speed_clipped is None else t.speed_clipped.cpu(),
            measured=None if t.measured is None else t.measured.detach().cpu(),
        )
        items.append(d)
    payload = {"format": TRACKS_FORMAT, "version": TRACKS_VERSION, "tracks": items}
    atomic_save(payload, path)


def load_tracks(path: str | os.PathLike) -> list[Track]:
    """Read a file written by :func:`save_tracks`.

    Raises:
        DataError: the file is missing, unreadable, of another format or
            version, or holds an invalid track.
    """
    path = Path(path)
    payload = read_versioned(path, TRACKS_FORMAT, TRACKS_VERSION, DataError, "track file", missing=DataError)
    items = payload.get("tracks")
    if not isinstance(items, list):
        raise DataError(f"{path} is corrupt: no track list")
    out = []
    for i, d in enumerate(items):
        try:
            out.append(
                Track(
                    **{
                        k: d[k]
                        for k in (
                            *_TENSOR_FIELDS,
                            "h",
                            "name",
                            "source",
                            "recording",
                            "clip_counts",
                            "meta",
                            "control_clipped",
                            "speed_clipped",
                        )
                    },
                    measured=d.get("measured"),
                )
            )
        except (KeyError, TypeError) as exc:
            raise DataError(f"{path}: track {i} is corrupt ({exc!r})") from exc
        except DataError as exc:
            raise DataError(f"{path}: track {i}: {exc}") from exc
    return out


def _is_sfu_file(p: Path) -> bool:
    n = p.name.lower()
    return n.endswith("_translation.csv") or (n.endswith(".csv") and "orientation" not in n)


def _is_eth_file(p: Path) -> bool:
    return p.name.lower().endswith(".txt")


_SELECTORS = {"sfu-store-nav": _is_sfu_file, "eth-ucy": _is_eth_file}


def resolve_files(path: str | os.PathLike, dataset: str) -> tuple[list[Path], bool]:
    """The data files that ``path`` names.

    Args:
        path: one file (taken as is, whatever its name) or a directory: the
            files directly in it (not in sub-directories) of the data set's
            kind: SFU-Store-Nav, names ending in ``_translation.csv`` or any
            ``.csv`` without ``orientation`` in the name; ETH/UCY, ``*.txt``.
        dataset: one of :data:`DATASETS`.

    Returns:
        ``(files, explicit)``: sorted paths, and True when ``path`` was a file.

    Raises:
        DataError: unknown data set, missing path, or a directory with no such file.
    """
    if dataset not in _SELECTORS:
        raise DataError(f"unknown data set {dataset!r}; known: {', '.join(DATASETS)}")
    p = Path(path)
    if p.is_file():
        return [p], True
    if not p.exists():
        raise DataError(f"data path {p} does not exist")
    if not p.is_dir():
        raise DataError(f"data path {p} is neither a file nor a directory")
    files = sorted(f for f in p.iterdir() if f.is_file() and _SELECTORS[dataset](f))
    if not files:
        kind = "*_translation.csv / *.csv" if dataset == "sfu-store-nav" else "*.txt"
        raise DataError(f"directory {p} holds no {dataset} files ({kind})")
    return files, False


def read_numeric_table(path: Path, ncols: tuple[int, ...], sep: str | None, what: str):
    """Read a headerless table of numbers.

    Args:
        path: the file.
        ncols: allowed numbers of columns (the same on every line).
        sep: field separator, or None for any whitespace.
        what: the expected layout, for messages (e.g. ``"time, x, y, z"``).

    Returns:
        ``(values (N, C) float64 ndarray, line_numbers (N,) int64 ndarray)``
        (1-based line numbers; blank lines are skipped).

    Raises:
        DataError: empty or non-text file, a header line, a non-numeric or
            non-finite field, or a wrong number of columns; the message names
            the file and line.
    """
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not a text file ({exc.reason} at byte {exc.start})") from exc
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc})") from exc
    rows, lines = [], []
    width = None
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s:
            continue
        fields = [f.strip() for f in s.split(sep)] if sep is not None else s.split()
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            bad = next(f for f in fields if not _is_float(f))
            if not rows:
                raise DataError(
                    f"{path}:{lineno}: non-numeric field {bad!r} on the first line; the format has no "
                    f"header (expected {what})"
                ) from None
            raise DataError(f"{path}:{lineno}: non-numeric field {bad!r} (expected {what})") from None
        if len(vals) not in ncols or (width is not None and len(vals) != width):
            want = width if width is not None else " or ".join(map(str, ncols))
            raise DataError(f"{path}:{lineno}: {len(vals)} fields, expected {want} ({what})")
        if not all(math.isfinite(v) for v in vals):
            raise DataError(f"{path}:{lineno}: NaN or infinite field (expected {what})")
        width = len(vals)
        rows.append(vals)
        lines.append(lineno)
    if not rows:
        raise DataError(f"{path}: empty file (expected rows of {what})")
    return np.asarray(rows, dtype=np.float64), np.asarray(lines, dtype=np.int64)


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def parse_files(files: list[Path], explicit: bool, parse, progress: bool = False, desc: str = "files"):
    """Apply ``parse(path)`` to each file: a single explicit file raises its
    :class:`DataError`; in a directory, bad files are skipped.

    Returns:
        ``(parsed, skipped)``: list of ``(path, parse(path))`` and list of
        ``(str(path), reason)``.

    Raises:
        DataError: an explicit file is bad, or no file of a directory is good.
    """
    from ..utils.progress import progress_bar

    parsed, skipped = [], []
    for f in progress_bar(files, desc=desc, disable=not progress):
        try:
            parsed.append((f, parse(f)))
        except DataError as exc:
            if explicit:
                raise
            skipped.append((str(f), str(exc)))
    if not parsed:
        reasons = "; ".join(r for _, r in skipped)
        raise DataError(f"no readable data file among {len(files)}: {reasons}")
    return parsed, skipped
