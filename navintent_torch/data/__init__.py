"""Real data: SFU-Store-Nav and ETH/UCY trajectories as Dubins-car tracks.

* :mod:`.tracks`: the :class:`Track` container (states, controls, times on a
  fixed step ``h``), :func:`pad_tracks` for batching, :func:`split_tracks_by_time`,
  :func:`save_tracks`/:func:`load_tracks`, :class:`DataError`, :class:`LoadResult`.
* :mod:`.kalman`: the Kalman front end: batched Kalman/RTS smoother (constant
  acceleration) and its one causal step with the ghost gate (:func:`kalman_gate_step`).
* :mod:`.smoothing`: samples to tracks on the Kalman estimates: standing-still
  heading handling, bounded controls consistent with
  :func:`navintent_torch.model.dynamics.step`.
* :mod:`.sfu_store_nav`, :mod:`.eth_ucy`: the file readers and loaders.

Loaders take one file (bad: :class:`DataError`) or a directory (bad files are
skipped and listed in ``LoadResult.skipped``).

Smoothed vs causal: by default (``causal=False``) the states are smoothed with
every sample of a track, future ones included: the ground truth. With
``causal=True`` the state at time ``t`` is estimated from the samples up to
``t`` only: what an online predictor evaluated at ``t`` may see. Both loads of a
file have the same track names, times and lengths; :func:`load_paired` makes
both and checks that (:func:`check_paired`).
"""

from __future__ import annotations

import math
import os

from .eth_ucy import load_eth_ucy, read_eth_ucy_file
from .kalman import kalman_rts_smooth
from .sfu_store_nav import load_sfu_store_nav, read_sfu_file
from .smoothing import (
    UNRELIABLE_HEADING_STD,
    TrackConfig,
    controls_from_states,
    heading_from_velocity,
    tracks_from_samples,
)
from .tracks import (
    DATASETS,
    DataError,
    LoadResult,
    Track,
    common_step,
    load_tracks,
    pad_measured,
    pad_tracks,
    resolve_files,
    save_tracks,
    split_tracks_by_time,
)

__all__ = [
    "Track",
    "LoadResult",
    "DataError",
    "DATASETS",
    "pad_tracks",
    "pad_measured",
    "common_step",
    "split_tracks_by_time",
    "save_tracks",
    "load_tracks",
    "resolve_files",
    "kalman_rts_smooth",
    "heading_from_velocity",
    "controls_from_states",
    "TrackConfig",
    "tracks_from_samples",
    "UNRELIABLE_HEADING_STD",
    "load_sfu_store_nav",
    "read_sfu_file",
    "load_eth_ucy",
    "read_eth_ucy_file",
    "load_dataset",
    "load_paired",
    "check_paired",
]

_LOADERS = {"sfu-store-nav": load_sfu_store_nav, "eth-ucy": load_eth_ucy}


def load_dataset(name: str, path: str | os.PathLike, **kw) -> LoadResult:
    """Load data set ``name`` (``"sfu-store-nav"`` or ``"eth-ucy"``; ``_`` for
    ``-`` and any case accepted) from ``path``; ``kw`` go to
    :func:`load_sfu_store_nav` or :func:`load_eth_ucy`.

    Raises:
        DataError: unknown name, or the loader's errors.
    """
    key = str(name).strip().lower().replace("_", "-")
    if key not in _LOADERS:
        raise DataError(f"unknown data set {name!r}; known: {', '.join(DATASETS)}")
    return _LOADERS[key](path, **kw)


_PAIR_TIME_TOL = 1e-9
"""Largest difference (s) between the times of paired tracks."""


def check_paired(observed: LoadResult, truth: LoadResult) -> None:
    """Check that two loads of the same data pair track by track: the same
    number of tracks, and track ``i`` of both has the same ``name``, ``source``,
    ``recording``, ``h``, length and ``times`` (within 1 ns). Tracks that say how
    they were estimated (``meta["estimate"]``) must be ``"causal"`` in
    ``observed`` and ``"smoothed"`` in ``truth``.

    Raises:
        DataError: naming the first mismatch.
    """
    a, b = observed.tracks, truth.tracks
    if len(a) != len(b):
        raise DataError(f"unpaired loads: {len(a)} observed tracks, {len(b)} ground-truth tracks")
    for i, (x, y) in enumerate(zip(a, b)):
        if x.name != y.name:
            raise DataError(f"unpaired loads: track {i} is {x.name!r} (observed) but {y.name!r} (ground truth)")
        for key in ("source", "recording"):
            if getattr(x, key) != getattr(y, key):
                raise DataError(
                    f"unpaired loads: track {x.name!r} has {key} {getattr(x, key)!r} (observed) but "
                    f"{getattr(y, key)!r} (ground truth)"
                )
        if not math.isclose(x.h, y.h, rel_tol=0.0, abs_tol=1e-12):
            raise DataError(f"unpaired loads: track {x.name!r} has h={x.h} (observed) but h={y.h} (ground truth)")
        if len(x) != len(y):
            raise DataError(
                f"unpaired loads: track {x.name!r} has {len(x)} states (observed) but {len(y)} (ground truth)"
            )
        dt = float((x.times.double() - y.times.double().to(x.times.device)).abs().max())
        if not dt <= _PAIR_TIME_TOL:
            raise DataError(f"unpaired loads: track {x.name!r} times differ by up to {dt:.3g} s")
        for t, want, role in ((x, "causal", "observed"), (y, "smoothed", "ground-truth")):
            got = t.meta.get("estimate", want)
            if got != want:
                raise DataError(f"unpaired loads: {role} track {t.name!r} holds {got!r} estimates, expected {want!r}")


def load_paired(name: str, path: str | os.PathLike, **kw) -> tuple[LoadResult, LoadResult]:
    """Load data set ``name`` from ``path`` twice: causal and smoothed.

    ``observed`` (``causal=True``) is the input of an online predictor: each
    state uses the samples up to its time only. ``truth`` (``causal=False``) is
    the ground truth to score it against. Track ``i`` of both is the same
    person over the same times (checked by :func:`check_paired`).

    Args:
        name, path: as for :func:`load_dataset`.
        kw: the loader's other arguments (not ``causal``), used for both loads.

    Returns:
        ``(observed, truth)``: two :class:`LoadResult` with the same track names,
        times and lengths.

    Raises:
        TypeError: ``causal`` given in ``kw``.
        DataError: the loaders' errors, or loads that do not pair.
    """
    if "causal" in kw:
        raise TypeError("load_paired makes both the causal and the smoothed load; do not pass causal")
    truth = load_dataset(name, path, causal=False, **kw)
    observed = load_dataset(name, path, causal=True, **kw)
    check_paired(observed, truth)
    return observed, truth
