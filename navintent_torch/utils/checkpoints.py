"""Writing and reading the package's own versioned files (TTR tables, synthetic data, tracks, residuals).

Every such file is a ``torch.save``'d dict with ``format`` and ``version`` keys; this is the one
place that opens them safely (``weights_only``) and turns every way a file can be wrong into the
caller's own error type, naming the file.

Checksums (:func:`payload_checksum`): a SHA-256 over *everything* in the payload (every key,
every piece of metadata, every tensor's dtype, shape and bytes), stored under ``"sha256"``, so a
single flipped bit anywhere in what is loaded is found; :func:`write_versioned` adds it and writes
atomically (a temporary file beside the target, renamed over it, removed if anything fails), and
:func:`read_versioned` with ``checksum=True`` checks it and, with ``finite=True``, refuses NaN or
infinite values in any floating-point tensor.
"""

from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path

import torch

__all__ = [
    "CheckpointError",
    "CheckpointVersionError",
    "read_versioned",
    "write_versioned",
    "payload_checksum",
    "check_finite_tensors",
    "atomic_save",
]


class CheckpointError(RuntimeError):
    """A table or model file is corrupt, of another version, or built with other settings."""


class CheckpointVersionError(CheckpointError):
    """A readable file of the right kind written by another version of the code (a stale cache
    entry can be rebuilt; a corrupt one is an error)."""


def _feed(h, x) -> None:
    """Feed a canonical encoding of ``x`` (dicts with sorted keys, lists, tensors, scalars) to ``h``."""
    if isinstance(x, dict):
        h.update(b"d%d;" % len(x))
        for k in sorted(x, key=lambda k: (type(k).__name__, str(k))):
            _feed(h, k)
            _feed(h, x[k])
    elif isinstance(x, (list, tuple)):
        h.update(b"l%d;" % len(x))
        for v in x:
            _feed(h, v)
    elif isinstance(x, torch.Tensor):
        t = x.detach().to("cpu").contiguous()
        h.update(f"t{str(t.dtype)};{tuple(t.shape)};".encode())
        if t.dtype == torch.bfloat16:
            t = t.view(torch.int16)
        h.update(t.reshape(-1).numpy().tobytes())
    elif isinstance(x, bool) or x is None:
        h.update(f"b{x!r};".encode())
    elif isinstance(x, int):
        h.update(f"i{x};".encode())
    elif isinstance(x, float):
        h.update(f"f{x.hex()};".encode())
    elif isinstance(x, str):
        b = x.encode("utf-8")
        h.update(b"s%d;" % len(b) + b)
    elif isinstance(x, bytes):
        h.update(b"y%d;" % len(x) + x)
    else:
        raise TypeError(f"cannot checksum a {type(x).__name__}; payloads hold dicts, lists, tensors and scalars")


def payload_checksum(payload: dict) -> str:
    """SHA-256 (hex) of everything in ``payload`` except its own ``"sha256"`` entry."""
    if not isinstance(payload, dict):
        raise TypeError(f"payload must be a dict, got {type(payload).__name__}")
    h = hashlib.sha256()
    _feed(h, {k: v for k, v in payload.items() if k != "sha256"})
    return h.hexdigest()


def _non_finite(x, where: str = "") -> str | None:
    """The key path of the first floating-point tensor (or float) with NaN or inf in ``x``, or None."""
    if isinstance(x, dict):
        for k, v in x.items():
            bad = _non_finite(v, f"{where}/{k}")
            if bad:
                return bad
    elif isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            bad = _non_finite(v, f"{where}[{i}]")
            if bad:
                return bad
    elif isinstance(x, torch.Tensor):
        if x.is_floating_point() and not bool(torch.isfinite(x).all()):
            return where or "/"
    elif isinstance(x, float) and not math.isfinite(x):
        return where or "/"
    return None


def check_finite_tensors(payload, path, error: type[Exception], keys: tuple[str, ...] | None = None) -> None:
    """Raise ``error`` naming ``path`` and the entry if a floating-point tensor (or float) of
    ``payload`` (or of its ``keys`` only) holds NaN or inf."""
    part = payload if keys is None else {k: payload.get(k) for k in keys}
    bad = _non_finite(part)
    if bad:
        raise error(f"{path} holds NaN or infinite values (in {bad}); refusing it")


def atomic_save(obj, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` through a temporary file beside it, renamed over ``path``
    (so an interrupted write never leaves a half-written file), the temporary file removed if
    anything fails. Creates the parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_versioned(path: str | os.PathLike, payload: dict) -> Path:
    """Write ``payload`` (with ``format`` and ``version``) with its :func:`payload_checksum` under
    ``"sha256"``, atomically (:func:`atomic_save`). Returns the path."""
    if not isinstance(payload, dict) or "format" not in payload or "version" not in payload:
        raise ValueError("a versioned payload is a dict with 'format' and 'version'")
    payload = dict(payload)
    payload["sha256"] = payload_checksum(payload)
    return atomic_save(payload, path)


def read_versioned(
    path: str | os.PathLike,
    fmt: str,
    version: int,
    error: type[Exception],
    what: str,
    remedy: str = "",
    missing: type[Exception] = FileNotFoundError,
    checksum: bool = False,
    finite: bool = False,
    version_error: type[Exception] | None = None,
) -> dict:
    """The payload dict of a versioned file, after checking that it is one.

    Args:
        path: the file.
        fmt: the expected ``format`` value.
        version: the expected ``version`` value.
        error: exception raised for an unreadable file, another format or another version.
        what: what the file is, for the messages (e.g. ``"track file"``).
        remedy: how to get a file of the right version (appended to that message).
        missing: exception raised when the file does not exist.
        checksum: check the whole-payload checksum written by :func:`write_versioned`.
        finite: refuse NaN or infinite values in any floating-point tensor (after the checksum).
        version_error: exception raised for another version (default ``error``).
    """
    path = Path(path)
    if not path.is_file():
        raise missing(f"{what} {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a bad file
        raise error(f"cannot read {what} {path}: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != fmt:
        raise error(f"{path} is not a navintent {what} (format {fmt!r} expected)")
    if payload.get("version") != version:
        msg = f"{path} has {what} version {payload.get('version')}, this code reads version {version}"
        raise (version_error or error)(msg + (f": {remedy}" if remedy else ""))
    if checksum:
        try:
            ok = payload.get("sha256") == payload_checksum(payload)
        except TypeError:
            ok = False
        if not ok:
            raise error(f"{path} is corrupt: its contents do not match their checksum")
    if finite:
        check_finite_tensors(payload, path, error)
    return payload
