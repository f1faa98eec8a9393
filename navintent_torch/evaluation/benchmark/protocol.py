"""The standard ETH/UCY protocol: scenes, their files, and the windows cut from the raw annotations.

Scenes and files (the Social-GAN / Trajectron++ splits, leave one scene out):

===========  =====================================  ==========================================
scene        scored (test) files, whole              fitted on
===========  =====================================  ==========================================
``eth``      ``biwi_eth.txt``                        ``train/*_train.txt`` and ``val/*_val.txt``
``hotel``    ``biwi_hotel.txt``                      of every *other* file, including the
``univ``     ``students001.txt``, ``students003.txt``  training-only ``uni_examples`` and
``zara1``    ``crowds_zara01.txt``                   ``crowds_zara03``
``zara2``    ``crowds_zara02.txt``
===========  =====================================  ==========================================

Windows (:func:`make_windows`): every pedestrian present in ``n_obs + n_pred = 20`` consecutive
annotated frames (0.4 s apart), one window per start frame (stride one frame), the first 8
positions observed and the next 12 predicted; positions are the raw annotations (metres), never
a smoothed track. A pedestrian's annotations are cut where a frame is missing (or the step is not
the annotation step), so no window spans a gap. This is Trajectron++'s evaluation set (every
node with 7 past and 12 future time steps) and Social-GAN's loader rule (a pedestrian present
from the first to the last frame of the 20-frame sequence) without that loader's further
requirement of at least two such pedestrians per sequence.

Every window has a 64-bit seed derived from the benchmark seed, its file name, its pedestrian's
track name and its start frame (:func:`window_seeds`), from which all its random streams are
drawn: a window's numbers do not depend on which other windows are scored with it.
"""

from __future__ import annotations

import math
import os
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ...data.eth_ucy import ETH_UCY_SCENES, TRAINING_ONLY, read_eth_ucy_file
from ...data.tracks import DataError

__all__ = [
    "SCENES",
    "TRAINING_ONLY",
    "BenchmarkProtocol",
    "ScenePlan",
    "Windows",
    "plan_scenes",
    "make_windows",
    "window_seeds",
    "concat_windows",
]

SCENES: dict[str, tuple[str, ...]] = ETH_UCY_SCENES
"""The benchmark's scenes and the stems of their scored files (``<stem>.txt``)."""


@dataclass(frozen=True)
class BenchmarkProtocol:
    """The window protocol.

    Attributes:
        n_obs: observed positions per window (8: 3.2 s).
        n_pred: predicted positions per window (12: 4.8 s).
        annotation_step: time between annotated frames (s).
        frame_step: frame numbers between annotated frames.
        stride: annotated frames between the starts of a pedestrian's windows (1 = every frame).
    """

    n_obs: int = 8
    n_pred: int = 12
    annotation_step: float = 0.4
    frame_step: float = 10.0
    stride: int = 1

    def __post_init__(self):
        for k in ("n_obs", "n_pred", "stride"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{k} must be a positive int, got {v!r}")
        if self.n_obs < 2:
            raise ValueError(f"n_obs must be at least 2 (the velocity needs two positions), got {self.n_obs}")
        for k in ("annotation_step", "frame_step"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be a positive number, got {v!r}")

    @property
    def window_len(self) -> int:
        """``n_obs + n_pred`` annotated frames."""
        return self.n_obs + self.n_pred

    def describe(self) -> dict:
        """The protocol as a JSON-serialisable dict."""
        d = asdict(self)
        d.update(
            window_len=self.window_len,
            observed_s=round(self.n_obs * self.annotation_step, 9),
            predicted_s=round(self.n_pred * self.annotation_step, 9),
            windows="every pedestrian present in window_len consecutive annotated frames, one window per "
            "start frame (stride frames apart); errors against the raw annotated positions",
            scenes={k: [f"{s}.txt" for s in v] for k, v in SCENES.items()},
            training="train/<stem>_train.txt and val/<stem>_val.txt of every stem not in the scored scene "
            f"(training-only stems: {', '.join(TRAINING_ONLY)})",
        )
        return d


@dataclass(frozen=True)
class ScenePlan:
    """One scene of the benchmark: what is scored and what is fitted on.

    Attributes:
        scene: the scene's name (``"eth"``, ...).
        test_files: the scored files (whole scenes).
        train_files: the other scenes' train and val splits that exist.
        missing_train: the expected training files that are absent (names relative to the data folder).
    """

    scene: str
    test_files: tuple[Path, ...]
    train_files: tuple[Path, ...]
    missing_train: tuple[str, ...] = ()


def plan_scenes(data_dir: str | os.PathLike, scenes=None) -> tuple[list[ScenePlan], list[tuple[str, str]]]:
    """The scenes to score in ``data_dir`` (the ETH/UCY folder: ``<stem>.txt``, ``train/``, ``val/``).

    Args:
        data_dir: the data folder.
        scenes: scene names (default: all of :data:`SCENES`, in that order).

    Returns:
        ``(plans, skipped)``: a :class:`ScenePlan` per scene whose scored files are all present,
        and ``(scene, reason)`` for each scene skipped because a scored file is absent.

    Raises:
        DataError: ``data_dir`` is not a folder, an unknown scene name, or a scene with no
            training file at all.
    """
    root = Path(data_dir)
    if not root.is_dir():
        raise DataError(f"{root}: not a folder (expected the ETH/UCY folder with <scene>.txt, train/ and val/)")
    names = list(SCENES) if scenes is None else [str(s).strip().lower() for s in scenes]
    unknown = [s for s in names if s not in SCENES]
    if unknown:
        raise DataError(f"unknown scene(s) {', '.join(unknown)}; known: {', '.join(SCENES)}")
    if len(set(names)) != len(names):
        raise DataError(f"scene listed twice in {names}")
    all_stems = [s for v in SCENES.values() for s in v] + list(TRAINING_ONLY)
    plans, skipped = [], []
    for scene in names:
        tests = [root / f"{stem}.txt" for stem in SCENES[scene]]
        absent = [p.name for p in tests if not p.is_file()]
        if absent:
            skipped.append((scene, f"{', '.join(absent)} not found in {root}"))
            continue
        train, missing = [], []
        for stem in all_stems:
            if stem in SCENES[scene]:
                continue
            for rel in (f"train/{stem}_train.txt", f"val/{stem}_val.txt"):
                (train if (root / rel).is_file() else missing).append(rel)
        if not train:
            raise DataError(f"scene {scene}: no training file (train/<stem>_train.txt, val/<stem>_val.txt) in {root}")
        plans.append(ScenePlan(scene, tuple(tests), tuple(root / r for r in train), tuple(missing)))
    return plans, skipped


# -- windows ------------------------------------------------------------------------------------

_M64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15


def _mix64_np(x: np.ndarray) -> np.ndarray:
    """SplitMix64's finalizer on uint64 arrays (wrapping arithmetic)."""
    x = x.astype(np.uint64, copy=True)
    with np.errstate(over="ignore"):
        x ^= x >> np.uint64(30)
        x *= np.uint64(0xBF58476D1CE4E5B9)
        x ^= x >> np.uint64(27)
        x *= np.uint64(0x94D049BB133111EB)
        x ^= x >> np.uint64(31)
    return x


def _crc(s: str) -> int:
    return zlib.crc32(s.encode("utf-8")) & 0xFFFFFFFF


def window_seeds(
    seed: int, file_name: str, track_names: list[str], track_of_window: np.ndarray, start_frames: np.ndarray
) -> np.ndarray:
    """64-bit seeds (as int64) of windows identified by ``(file name, track name, start frame)``.

    ``mix(mix(mix(mix(seed) ^ crc(file)) ^ crc(track)) ^ frame)`` with SplitMix64's finalizer
    ``mix``: a pure function of the window's identity and the benchmark seed.

    Args:
        seed: the benchmark seed.
        file_name: the scored file's name (e.g. ``"biwi_eth.txt"``).
        track_names: the file's pedestrian tracks (``"<file>:ped<id>[.<part>]"``).
        track_of_window: ``(W,)`` int index into ``track_names``.
        start_frames: ``(W,)`` the windows' first frame numbers.

    Returns:
        ``(W,)`` int64 seeds.
    """
    base = _mix64_np(np.array([int(seed) & _M64], dtype=np.uint64)) ^ np.uint64(_crc(file_name))
    base = _mix64_np(base * np.uint64(1) + np.uint64(_GOLDEN))
    tr = np.array([_crc(n) for n in track_names], dtype=np.uint64)  # one per track: set-up only
    k = _mix64_np(base ^ tr[np.asarray(track_of_window, dtype=np.int64)])
    fr = np.round(np.asarray(start_frames, dtype=np.float64)).astype(np.int64).astype(np.uint64)
    return _mix64_np(k ^ fr).view(np.int64)


@dataclass
class Windows:
    """Windows of raw annotated positions.

    Attributes:
        xy: ``(W, L, 2)`` float64 raw positions (m), ``L = n_obs + n_pred``; the first ``n_obs``
            are observed, the rest are the truth the forecasts are scored against.
        start_frame: ``(W,)`` float64 frame number of each window's first position.
        file_index: ``(W,)`` int64 index into ``files``.
        track_index: ``(W,)`` int64 index into ``tracks``.
        seeds: ``(W,)`` int64 seeds of the windows' random streams (:func:`window_seeds`).
        files: the files' names.
        tracks: the pedestrian tracks' names (``"<file>:ped<id>[.<part>]"``).
        n_obs: observed positions per window.
        scene: the scene's name.
        stats: counts (``rows``, ``pedestrians``, ``tracks``, ``gaps_split``, ``irregular_split``,
            ``windows_per_file``).
    """

    xy: torch.Tensor
    start_frame: torch.Tensor
    file_index: torch.Tensor
    track_index: torch.Tensor
    seeds: torch.Tensor
    files: tuple
    tracks: tuple
    n_obs: int
    scene: str = ""
    stats: dict | None = None

    def __post_init__(self):
        W = self.xy.shape[0]
        if self.xy.dim() != 3 or self.xy.shape[-1] != 2 or self.xy.shape[1] <= self.n_obs:
            raise ValueError(f"xy must be (W, L, 2) with L > n_obs = {self.n_obs}, got {tuple(self.xy.shape)}")
        for k in ("start_frame", "file_index", "track_index", "seeds"):
            if tuple(getattr(self, k).shape) != (W,):
                raise ValueError(f"{k} must have shape ({W},), got {tuple(getattr(self, k).shape)}")

    def __len__(self) -> int:
        return self.xy.shape[0]

    @property
    def observed(self) -> torch.Tensor:
        """``(W, n_obs, 2)`` the observed positions (m)."""
        return self.xy[:, : self.n_obs]

    @property
    def future(self) -> torch.Tensor:
        """``(W, n_pred, 2)`` the true future positions (m)."""
        return self.xy[:, self.n_obs :]

    def index(self, idx) -> Windows:
        """The windows ``idx`` (a slice, index tensor or bool mask), same files and tracks."""
        return Windows(
            self.xy[idx],
            self.start_frame[idx],
            self.file_index[idx],
            self.track_index[idx],
            self.seeds[idx],
            self.files,
            self.tracks,
            self.n_obs,
            self.scene,
            None,
        )

    def names(self) -> list[str]:
        """``"<track>@<start frame>"`` per window."""
        return [f"{self.tracks[int(t)]}@{float(f):g}" for t, f in zip(self.track_index, self.start_frame)]


def make_windows(paths, scene: str = "", protocol: BenchmarkProtocol = BenchmarkProtocol(), seed: int = 0) -> Windows:
    """All windows of the files ``paths`` under ``protocol`` (module docstring).

    Args:
        paths: one path or a list of paths of ETH/UCY ``.txt`` files.
        scene: a name for the result.
        protocol: the :class:`BenchmarkProtocol`.
        seed: the benchmark seed (see :func:`window_seeds`).

    Returns:
        :class:`Windows`, ordered by file, then track (pedestrian id, part), then start frame.

    Raises:
        DataError: a malformed file (see :func:`~navintent_torch.data.read_eth_ucy_file`), or no
            window at all in ``paths``.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    L, step = protocol.window_len, protocol.annotation_step
    xys, frames, fidx, tidx, seeds = [], [], [], [], []
    files, tracks = [], []
    stats = dict(rows=0, pedestrians=0, tracks=0, gaps_split=0, irregular_split=0, windows_per_file={})
    for fi, path in enumerate(paths):
        path = Path(path)
        d = read_eth_ucy_file(path, protocol.annotation_step, protocol.frame_step)
        times, xy, seg = d["times"], d["xy"], d["seg"]
        # also cut where consecutive annotations of a track are not one annotation step apart
        same = seg[1:] == seg[:-1]
        irregular = same & (np.abs(np.diff(times) - step) > 1e-6 * step)
        cut = np.r_[True, ~same | irregular]
        run = np.cumsum(cut) - 1  # run index of each row
        first = np.nonzero(cut)[0]
        counts = np.diff(np.r_[first, len(times)])
        n_win = np.where(counts >= L, (counts - L) // protocol.stride + 1, 0)
        starts = np.repeat(first, n_win) + protocol.stride * (
            np.arange(n_win.sum()) - np.repeat(np.cumsum(n_win) - n_win, n_win)
        )
        rows = starts[:, None] + np.arange(L)[None, :]
        run_seg = seg[first]  # the loader's track of each run
        t_of_w = run_seg[run[starts]] if starts.size else np.zeros(0, dtype=np.int64)
        start_frame = np.round(times[starts] * protocol.frame_step / step, 6) if starts.size else np.zeros(0)
        xys.append(xy[rows] if starts.size else np.zeros((0, L, 2)))
        frames.append(start_frame)
        fidx.append(np.full(starts.size, fi, dtype=np.int64))
        tidx.append(t_of_w + len(tracks))
        seeds.append(window_seeds(seed, path.name, d["names"], t_of_w, start_frame))
        files.append(path.name)
        tracks.extend(d["names"])
        stats["rows"] += d["rows"]
        stats["pedestrians"] += d["pedestrians"]
        stats["tracks"] += len(d["names"])
        stats["gaps_split"] += d["gaps_split"]
        stats["irregular_split"] += int(irregular.sum())
        stats["windows_per_file"][path.name] = int(starts.size)
    W = sum(int(a.shape[0]) for a in xys)
    if W == 0:
        raise DataError(
            f"{', '.join(str(p) for p in paths)}: no pedestrian is present in {L} consecutive "
            f"annotated frames, so there is no window"
        )
    return Windows(
        xy=torch.from_numpy(np.concatenate(xys)).double(),
        start_frame=torch.from_numpy(np.concatenate(frames)).double(),
        file_index=torch.from_numpy(np.concatenate(fidx)),
        track_index=torch.from_numpy(np.concatenate(tidx)),
        seeds=torch.from_numpy(np.concatenate(seeds)),
        files=tuple(files),
        tracks=tuple(tracks),
        n_obs=protocol.n_obs,
        scene=scene,
        stats=stats,
    )


def concat_windows(parts: list[Windows]) -> Windows:
    """The windows of several :class:`Windows` (files and tracks renumbered), in order."""
    if not parts:
        raise ValueError("no windows to concatenate")
    n_obs = parts[0].n_obs
    if any(p.n_obs != n_obs or p.xy.shape[1] != parts[0].xy.shape[1] for p in parts):
        raise ValueError("windows of different protocols")
    files, tracks, fi, ti = [], [], [], []
    for p in parts:
        fi.append(p.file_index + len(files))
        ti.append(p.track_index + len(tracks))
        files.extend(p.files)
        tracks.extend(p.tracks)
    return Windows(
        torch.cat([p.xy for p in parts]),
        torch.cat([p.start_frame for p in parts]),
        torch.cat(fi),
        torch.cat(ti),
        torch.cat([p.seeds for p in parts]),
        tuple(files),
        tuple(tracks),
        n_obs,
        parts[0].scene,
        None,
    )
